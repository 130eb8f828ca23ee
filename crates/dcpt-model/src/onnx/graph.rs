//! An owned ONNX graph under construction, encoded once at the end through `onnx-rs`'s protobuf types.
//!
//! `onnx-rs` borrows every string and byte buffer it encodes, so the graph is built here in owned form
//! (value names, attributes, initializer bytes) and lent to its types only for [`OnnxGraph::encode`].

use std::collections::{HashMap, HashSet};

use onnx_rs::ast::{
    Attribute, AttributeType, DataType, Dimension, Graph, Model, Node, OpType, OperatorSetId,
    TensorProto, TensorShape, TensorShapeDimension, TensorTypeProto, TypeProto, TypeValue,
    ValueInfo,
};

/// The opset the graphs are written for: the first with `LayerNormalization`, loaded by ONNX Runtime,
/// OpenVINO and TensorRT 8.6+.
pub const OPSET: i64 = 17;
/// The IR version that goes with opset 17.
pub const IR_VERSION: i64 = 8;

/// A node attribute.
#[derive(Debug, Clone)]
pub enum AttrValue {
    Int(i64),
    Ints(Vec<i64>),
    Float(f32),
}

#[derive(Debug, Clone)]
struct NodeSpec {
    op: &'static str,
    name: String,
    inputs: Vec<String>,
    outputs: Vec<String>,
    attributes: Vec<(&'static str, AttrValue)>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum ElemType {
    F32,
    I64,
}

impl ElemType {
    fn onnx(self) -> DataType {
        match self {
            ElemType::F32 => DataType::Float,
            ElemType::I64 => DataType::Int64,
        }
    }
}

#[derive(Debug, Clone)]
struct Initializer {
    name: String,
    dims: Vec<i64>,
    elem: ElemType,
    /// Little-endian values (`raw_data`).
    bytes: Vec<u8>,
}

/// A graph input or output: f32, static shape.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ValueSpec {
    pub name: String,
    pub shape: Vec<usize>,
}

/// A graph being built: nodes in execution order, initializers, and the value names already taken.
#[derive(Debug, Default)]
pub struct GraphBuilder {
    nodes: Vec<NodeSpec>,
    initializers: Vec<Initializer>,
    taken: HashSet<String>,
    /// Constants by value, so that a shape or scalar used in every layer is stored once.
    constants: HashMap<(ElemType, Vec<i64>, Vec<u8>), String>,
}

impl GraphBuilder {
    /// `hint` itself if no value has that name yet, else `hint_1`, `hint_2`, ...
    fn fresh(&mut self, hint: &str) -> String {
        let mut name = hint.to_string();
        let mut n = 0;
        while self.taken.contains(&name) {
            n += 1;
            name = format!("{hint}_{n}");
        }
        self.taken.insert(name.clone());
        name
    }

    /// An f32 initializer under exactly `name` (an official parameter name); the caller adds each once.
    pub fn add_f32(&mut self, name: &str, dims: &[usize], values: &[f32]) -> String {
        let name = self.fresh(name);
        self.initializers.push(Initializer {
            name: name.clone(),
            dims: dims.iter().map(|&d| d as i64).collect(),
            elem: ElemType::F32,
            bytes: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        });
        name
    }

    fn constant(&mut self, hint: &str, dims: Vec<i64>, elem: ElemType, bytes: Vec<u8>) -> String {
        let key = (elem, dims, bytes);
        if let Some(name) = self.constants.get(&key) {
            return name.clone();
        }
        let name = self.fresh(&format!("const/{hint}"));
        self.initializers.push(Initializer {
            name: name.clone(),
            dims: key.1.clone(),
            elem,
            bytes: key.2.clone(),
        });
        self.constants.insert(key, name.clone());
        name
    }

    /// An f32 constant of shape `dims` (shared with any identical one).
    pub fn const_f32(&mut self, hint: &str, dims: &[usize], values: &[f32]) -> String {
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.constant(
            hint,
            dims.iter().map(|&d| d as i64).collect(),
            ElemType::F32,
            bytes,
        )
    }

    /// A one-element f32 constant of shape (1,), broadcast by the element-wise ops.
    pub fn scalar(&mut self, hint: &str, value: f32) -> String {
        self.const_f32(hint, &[1], &[value])
    }

    /// A 1-d int64 constant (a shape for `Reshape`, the bounds of `Slice`).
    pub fn int64s(&mut self, hint: &str, values: &[i64]) -> String {
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.constant(hint, vec![values.len() as i64], ElemType::I64, bytes)
    }

    /// The target shape of a `Reshape`.
    pub fn shape(&mut self, dims: &[usize]) -> String {
        let hint = dims
            .iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join("x");
        let values: Vec<i64> = dims.iter().map(|&d| d as i64).collect();
        self.int64s(&format!("shape_{hint}"), &values)
    }

    /// Reserves the name of a graph input.
    pub fn input(&mut self, name: &str) -> String {
        self.fresh(name)
    }

    /// One node with one output named after `output` (made unique); returns the output's name.
    pub fn node(
        &mut self,
        op: &'static str,
        inputs: &[&str],
        attributes: Vec<(&'static str, AttrValue)>,
        output: &str,
    ) -> String {
        self.node_outputs(op, inputs, attributes, &[output])
            .pop()
            .unwrap_or_default()
    }

    /// One node with an output per entry of `outputs` (each made unique).
    pub fn node_outputs(
        &mut self,
        op: &'static str,
        inputs: &[&str],
        attributes: Vec<(&'static str, AttrValue)>,
        outputs: &[&str],
    ) -> Vec<String> {
        let outputs: Vec<String> = outputs.iter().map(|o| self.fresh(o)).collect();
        self.nodes.push(NodeSpec {
            op,
            name: format!("{}#{}", outputs[0], op),
            inputs: inputs.iter().map(|s| s.to_string()).collect(),
            outputs: outputs.clone(),
            attributes,
        });
        outputs
    }

    /// The finished graph with its inputs and outputs.
    pub fn finish(self, name: &str, inputs: Vec<ValueSpec>, outputs: Vec<ValueSpec>) -> OnnxGraph {
        OnnxGraph {
            name: name.to_string(),
            nodes: self.nodes,
            initializers: self.initializers,
            inputs,
            outputs,
        }
    }
}

/// A complete graph, ready to encode.
#[derive(Debug, Clone)]
pub struct OnnxGraph {
    name: String,
    nodes: Vec<NodeSpec>,
    initializers: Vec<Initializer>,
    inputs: Vec<ValueSpec>,
    outputs: Vec<ValueSpec>,
}

fn value_info(v: &ValueSpec) -> ValueInfo<'_> {
    ValueInfo {
        name: &v.name,
        r#type: Some(TypeProto {
            value: Some(TypeValue::Tensor(TensorTypeProto {
                elem_type: DataType::Float,
                shape: Some(TensorShape {
                    dim: v
                        .shape
                        .iter()
                        .map(|&d| TensorShapeDimension {
                            value: Dimension::Value(d as i64),
                            denotation: "",
                        })
                        .collect(),
                }),
            })),
            denotation: "",
        }),
        ..Default::default()
    }
}

fn attribute<'a>(name: &'a str, value: &AttrValue) -> Attribute<'a> {
    let mut a = Attribute {
        name,
        ..Default::default()
    };
    match value {
        AttrValue::Int(i) => {
            a.r#type = AttributeType::Int;
            a.i = *i;
        }
        AttrValue::Ints(v) => {
            a.r#type = AttributeType::Ints;
            a.ints = v.clone();
        }
        AttrValue::Float(f) => {
            a.r#type = AttributeType::Float;
            a.f = *f;
        }
    }
    a
}

impl OnnxGraph {
    pub fn inputs(&self) -> &[ValueSpec] {
        &self.inputs
    }

    pub fn outputs(&self) -> &[ValueSpec] {
        &self.outputs
    }

    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }

    /// The operator types used, sorted, each once.
    pub fn operators(&self) -> Vec<&'static str> {
        let mut ops: Vec<&'static str> = self.nodes.iter().map(|n| n.op).collect();
        ops.sort_unstable();
        ops.dedup();
        ops
    }

    /// Names of the initializers, in the order they were added.
    pub fn initializer_names(&self) -> impl Iterator<Item = &str> {
        self.initializers.iter().map(|i| i.name.as_str())
    }

    /// The serialised `ModelProto` (opset [`OPSET`], IR [`IR_VERSION`]).
    pub fn encode(&self, producer_version: &str, doc: &str) -> Vec<u8> {
        let nodes = self
            .nodes
            .iter()
            .map(|n| Node {
                input: n.inputs.iter().map(String::as_str).collect(),
                output: n.outputs.iter().map(String::as_str).collect(),
                name: &n.name,
                op_type: OpType::from(n.op),
                attribute: n
                    .attributes
                    .iter()
                    .map(|(name, v)| attribute(name, v))
                    .collect(),
                ..Default::default()
            })
            .collect();
        let initializer = self
            .initializers
            .iter()
            .map(|i| TensorProto::from_raw(&i.name, i.dims.clone(), i.elem.onnx(), &i.bytes))
            .collect();
        let model = Model {
            ir_version: IR_VERSION,
            opset_import: vec![OperatorSetId {
                domain: "",
                version: OPSET,
            }],
            producer_name: "dcpt",
            producer_version,
            doc_string: doc,
            graph: Some(Graph {
                node: nodes,
                name: &self.name,
                initializer,
                input: self.inputs.iter().map(value_info).collect(),
                output: self.outputs.iter().map(value_info).collect(),
                ..Default::default()
            }),
            ..Default::default()
        };
        onnx_rs::encode(&model)
    }
}
