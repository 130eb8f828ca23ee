//! The network as an ONNX graph (opset 17) for ONNX Runtime, OpenVINO and TensorRT (`dcpt export`).
//!
//! The graph is written from the configuration and the checkpoint's tensors under their official names, layer
//! by layer as the model computes (SPEC §2–§4; the composed forms of `dcpt-kernels/src/ops` give the order of
//! the arithmetic): standard operators only, every weight an initializer under its official name.
//!
//! * Inputs `template` (1, 3, Tz, Tz) and `search` (1, 3, Tx, Tx): normalised NCHW f32, as `dcpt forward` takes
//!   them. Outputs `pred_boxes` (1, 1, 4) normalised (cx, cy, w, h), `score_map_tl` and `score_map_br`
//!   (1, 1, s, s) before the softmax: the names `dcpt forward` writes, without its `output.` prefix.
//! * Tokens are kept as (N, D) matrices (batch 1), so every linear layer is one `Gemm` on the stored (out, in)
//!   weight (`transB`); the positional embeddings are reshaped to (L, D) by a `Reshape` the runtimes fold.
//! * GELU is the erf formula PyTorch exports (`x · 0.5 · (1 + erf(x / √2))`; opset 17 has no `Gelu`), which ONNX
//!   Runtime and TensorRT fuse back into one kernel. BatchNorm is `BatchNormalization` in inference form (running
//!   statistics, ε 1e-5). PReLU's one shared slope is the stored (1,) tensor, broadcast.
//! * The DCP blocks and both GFA gates are in the graph as the configuration switches them (`dcp`, `gfa_pp`,
//!   `gfa_pb`); the template is never prompted.
//! * Left out, because the forward never reads them: `cls_token`, `pos_embed`, `patch_embed_prompt.*` and the
//!   BatchNorms' `num_batches_tracked`.
//!
//! The encoding goes through `onnx-rs` (no build script, no dependencies: nothing like `protoc` is needed to
//! build); the tests run the graphs in tract, an independent ONNX runtime, against the reference outputs.

mod graph;

use std::collections::{HashMap, HashSet};
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use crate::checkpoint::{read_checked, MissingKeys};
use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::head::BATCH_NORM_EPS;
use crate::vit::LAYER_NORM_EPS;
pub use graph::{AttrValue, GraphBuilder, OnnxGraph, ValueSpec, IR_VERSION, OPSET};

use AttrValue::{Float, Int, Ints};

/// Names of the graph's inputs and outputs.
pub const TEMPLATE_INPUT: &str = "template";
pub const SEARCH_INPUT: &str = "search";
pub const PRED_BOXES_OUTPUT: &str = "pred_boxes";
pub const SCORE_MAP_TL_OUTPUT: &str = "score_map_tl";
pub const SCORE_MAP_BR_OUTPUT: &str = "score_map_br";

/// The encoded model and what it holds.
#[derive(Debug, Clone)]
pub struct OnnxExport {
    graph: OnnxGraph,
    bytes: Vec<u8>,
    weights: usize,
    weight_values: usize,
}

impl OnnxExport {
    /// Reads the checkpoint at `weights` for `cfg` through the loading path of every command (the same errors
    /// for missing and unexpected keys, shapes and non-finite values) and builds and encodes the graph.
    pub fn from_checkpoint(cfg: &ModelConfig, weights: &Path) -> Result<Self> {
        let tensors = read_checked(cfg, weights, MissingKeys::Error, &Device::Cpu)?;
        let source = weights.file_name().unwrap_or_default().to_string_lossy();
        Self::from_tensors(cfg, &tensors, &source)
    }

    /// The graph of `cfg` with `tensors` (official names, as [`read_checked`] gives them), encoded; `source`
    /// names the weights in the model's doc string.
    pub fn from_tensors(
        cfg: &ModelConfig,
        tensors: &HashMap<String, Tensor>,
        source: &str,
    ) -> Result<Self> {
        let graph = build_graph(cfg, tensors)?;
        let doc = format!(
            "DCPT tracker network exported by dcpt {} from {source}",
            env!("CARGO_PKG_VERSION")
        );
        let bytes = graph.encode(env!("CARGO_PKG_VERSION"), &doc);
        let stored: Vec<&str> = graph
            .initializer_names()
            .filter(|n| tensors.contains_key(*n))
            .collect();
        let weight_values = stored.iter().map(|n| tensors[*n].elem_count()).sum();
        Ok(Self {
            weights: stored.len(),
            weight_values,
            graph,
            bytes,
        })
    }

    pub fn graph(&self) -> &OnnxGraph {
        &self.graph
    }

    /// The serialised `ModelProto`.
    pub fn bytes(&self) -> &[u8] {
        &self.bytes
    }

    /// Official tensors stored as initializers.
    pub fn weights(&self) -> usize {
        self.weights
    }

    /// Values in those tensors.
    pub fn weight_values(&self) -> usize {
        self.weight_values
    }

    /// Writes the model to `out` atomically: a failed write leaves no file at `out` (an existing one is
    /// untouched) and no temporary file beside it.
    pub fn write(&self, out: &Path) -> Result<()> {
        dcpt_io::write_atomic(out, &self.bytes).map_err(|source| ModelError::Io {
            path: out.to_path_buf(),
            source,
        })
    }
}

/// [`OnnxExport::from_checkpoint`], then [`OnnxExport::write`] to `out`.
pub fn export_onnx(cfg: &ModelConfig, weights: &Path, out: &Path) -> Result<OnnxExport> {
    let export = OnnxExport::from_checkpoint(cfg, weights)?;
    export.write(out)?;
    Ok(export)
}

/// The graph of the model `cfg` with the given tensors (official names, f32, as
/// [`crate::checkpoint::read_checked`] gives them).
pub fn build_graph(cfg: &ModelConfig, tensors: &HashMap<String, Tensor>) -> Result<OnnxGraph> {
    cfg.validate().map_err(|e| ModelError::Config {
        path: "<config>".into(),
        message: format!("[model] {e}"),
    })?;
    let mut e = Exporter {
        g: GraphBuilder::default(),
        tensors,
        added: HashSet::new(),
        cfg,
    };
    let template = e.g.input(TEMPLATE_INPUT);
    let search = e.g.input(SEARCH_INPUT);
    let (pred_boxes, tl, br) = e.network(&template, &search)?;
    let (tz, tx, s) = (cfg.template_size, cfg.search_size, cfg.search_grid());
    let value = |name: String, shape: Vec<usize>| ValueSpec { name, shape };
    Ok(e.g.finish(
        "dcpt",
        vec![
            value(template, vec![1, 3, tz, tz]),
            value(search, vec![1, 3, tx, tx]),
        ],
        vec![
            value(pred_boxes, vec![1, 1, 4]),
            value(tl, vec![1, 1, s, s]),
            value(br, vec![1, 1, s, s]),
        ],
    ))
}

struct Exporter<'a> {
    g: GraphBuilder,
    tensors: &'a HashMap<String, Tensor>,
    added: HashSet<String>,
    cfg: &'a ModelConfig,
}

impl Exporter<'_> {
    fn tensor(&self, name: &str) -> Result<&Tensor> {
        self.tensors
            .get(name)
            .ok_or_else(|| ModelError::MissingTensor { name: name.into() })
    }

    fn dims(&self, name: &str) -> Result<Vec<usize>> {
        Ok(self.tensor(name)?.dims().to_vec())
    }

    /// The official tensor `name` as an initializer (added on first use).
    fn param(&mut self, name: &str) -> Result<String> {
        if self.added.insert(name.to_string()) {
            let t = self.tensor(name)?;
            let values = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            let dims = t.dims().to_vec();
            let stored = self.g.add_f32(name, &dims, &values);
            debug_assert_eq!(stored, name, "an official name collided with a graph value");
        }
        Ok(name.to_string())
    }

    fn op(&mut self, op: &'static str, inputs: &[&str], out: &str) -> String {
        self.g.node(op, inputs, vec![], out)
    }

    fn reshape(&mut self, x: &str, dims: &[usize], out: &str) -> String {
        let shape = self.g.shape(dims);
        self.op("Reshape", &[x, &shape], out)
    }

    fn transpose(&mut self, x: &str, perm: &[i64], out: &str) -> String {
        self.g
            .node("Transpose", &[x], vec![("perm", Ints(perm.to_vec()))], out)
    }

    /// Rows `[start, end)` of a (N, D) token matrix.
    fn rows(&mut self, x: &str, start: usize, end: usize, out: &str) -> String {
        let starts = self.g.int64s("start", &[start as i64]);
        let ends = self.g.int64s("end", &[end as i64]);
        let axes = self.g.int64s("axis_0", &[0]);
        self.op("Slice", &[x, &starts, &ends, &axes], out)
    }

    /// `x·wᵀ + b` with the stored (out, in) weight `<prefix>.weight` and bias `<prefix>.bias`.
    fn linear(&mut self, x: &str, prefix: &str) -> Result<String> {
        let w = self.param(&format!("{prefix}.weight"))?;
        let b = self.param(&format!("{prefix}.bias"))?;
        Ok(self
            .g
            .node("Gemm", &[x, &w, &b], vec![("transB", Int(1))], prefix))
    }

    fn layer_norm(&mut self, x: &str, prefix: &str) -> Result<String> {
        let w = self.param(&format!("{prefix}.weight"))?;
        let b = self.param(&format!("{prefix}.bias"))?;
        Ok(self.g.node(
            "LayerNormalization",
            &[x, &w, &b],
            vec![("axis", Int(-1)), ("epsilon", Float(LAYER_NORM_EPS as f32))],
            prefix,
        ))
    }

    /// A stride-1 (or, for the patch embedding, stride-k) convolution with padding k/2 and its bias.
    fn conv(&mut self, x: &str, prefix: &str, stride: usize, padding: usize) -> Result<String> {
        let w = self.param(&format!("{prefix}.weight"))?;
        let b = self.param(&format!("{prefix}.bias"))?;
        let dims = self.dims(&w)?;
        let (kh, kw) = (dims[2] as i64, dims[3] as i64);
        let (s, p) = (stride as i64, padding as i64);
        Ok(self.g.node(
            "Conv",
            &[x, &w, &b],
            vec![
                ("kernel_shape", Ints(vec![kh, kw])),
                ("strides", Ints(vec![s, s])),
                ("pads", Ints(vec![p, p, p, p])),
            ],
            prefix,
        ))
    }

    /// (1, 3, H, W) → (H/p · W/p, D), patches row-major.
    fn patch_embed(&mut self, image: &str, grid: usize) -> Result<String> {
        let p = self.cfg.patch_size;
        let d = self.cfg.embed_dim;
        let map = self.conv(image, "backbone.patch_embed.proj", p, 0)?;
        let flat = self.reshape(&map, &[d, grid * grid], "patch_embed/flat");
        Ok(self.transpose(&flat, &[1, 0], "patch_embed/tokens"))
    }

    /// `t2f`: (s·s, D) tokens → (1, D, s, s) map.
    fn tokens_to_map(&mut self, tokens: &str, out: &str) -> String {
        let (d, s) = (self.cfg.embed_dim, self.cfg.search_grid());
        let t = self.transpose(tokens, &[1, 0], &format!("{out}/t"));
        self.reshape(&t, &[1, d, s, s], out)
    }

    /// `f2t`: (1, D, s, s) map → (s·s, D) tokens.
    fn map_to_tokens(&mut self, map: &str, out: &str) -> String {
        let (d, n) = (self.cfg.embed_dim, self.cfg.search_tokens());
        let flat = self.reshape(map, &[d, n], &format!("{out}/flat"));
        self.transpose(&flat, &[1, 0], out)
    }

    /// Conv (k×k, padding k/2) → PReLU with the one shared slope `<prefix>.act.weight`.
    fn conv_block(&mut self, x: &str, prefix: &str) -> Result<String> {
        let k = self.dims(&format!("{prefix}.conv.weight"))?[2];
        let y = self.conv(x, &format!("{prefix}.conv"), 1, k / 2)?;
        let slope = self.param(&format!("{prefix}.act.weight"))?;
        Ok(self.op("PRelu", &[&y, &slope], &format!("{prefix}.act")))
    }

    /// DCE (`emphasise`) / DCU: `Decoder(code ± Offset(code))`, `code = Encoder(x)`.
    fn darkness_clue(&mut self, x: &str, prefix: &str, emphasise: bool) -> Result<String> {
        let code = self.conv_block(x, &format!("{prefix}.conv_Encoder"))?;
        let offset = self.conv_block(&code, &format!("{prefix}.conv_Offset"))?;
        let op = if emphasise { "Add" } else { "Sub" };
        let shifted = self.op(op, &[&code, &offset], &format!("{prefix}/shifted"));
        self.conv_block(&shifted, &format!("{prefix}.conv_Decoder"))
    }

    /// Squeeze-excitation with a residual (`x·w + x`), then the 1×1 `outlayer`.
    fn fusion(&mut self, x: &str, prefix: &str) -> Result<String> {
        let c = self.cfg.dcp_channels;
        let pooled = self.g.node(
            "ReduceMean",
            &[x],
            vec![("axes", Ints(vec![2, 3])), ("keepdims", Int(0))],
            &format!("{prefix}/pooled"),
        );
        let squeeze = self.param(&format!("{prefix}.fc.0.weight"))?;
        let excite = self.param(&format!("{prefix}.fc.2.weight"))?;
        let hidden = self.g.node(
            "Gemm",
            &[&pooled, &squeeze],
            vec![("transB", Int(1))],
            &format!("{prefix}.fc.0"),
        );
        let hidden = self.op("Relu", &[&hidden], &format!("{prefix}.fc.1"));
        let logits = self.g.node(
            "Gemm",
            &[&hidden, &excite],
            vec![("transB", Int(1))],
            &format!("{prefix}.fc.2"),
        );
        let weights = self.op("Sigmoid", &[&logits], &format!("{prefix}/weights"));
        let weights = self.reshape(&weights, &[1, c, 1, 1], &format!("{prefix}/weights_map"));
        let weighted = self.op("Mul", &[x, &weights], &format!("{prefix}/weighted"));
        let ys = self.op("Add", &[&weighted, x], &format!("{prefix}/residual"));
        self.conv_block(&ys, &format!("{prefix}.outlayer"))
    }

    /// DCP block `i` on the layer's search tokens (Lx, D): `f2t(DCP(t2f(norm(tokens))))`.
    fn prompt(&mut self, i: usize, tokens: &str) -> Result<String> {
        let prefix = format!("backbone.prompt_blocks.{i}");
        let normed = self.layer_norm(tokens, &format!("backbone.prompt_norms.{i}"))?;
        let map = self.tokens_to_map(&normed, &format!("{prefix}/map"));
        let x = self.conv(&map, &format!("{prefix}.conv0"), 1, 0)?;
        let x = self.fusion(&x, &format!("{prefix}.fusion"))?;
        let emphasised = self.darkness_clue(&x, &format!("{prefix}.conv1_1"), true)?;
        let undermined = self.darkness_clue(&emphasised, &format!("{prefix}.conv2"), false)?;
        let alpha = self.conv_block(&x, &format!("{prefix}.local_weight1_1"))?;
        let residual = self.op("Sub", &[&alpha, &undermined], &format!("{prefix}/residual"));
        let beta = self.conv_block(&emphasised, &format!("{prefix}.local_weight2_1"))?;
        let back = self.darkness_clue(&residual, &format!("{prefix}.conv3"), true)?;
        let sum = self.op("Add", &[&beta, &back], &format!("{prefix}/sum"));
        let out = self.conv(&sum, &format!("{prefix}.conv4"), 1, 0)?;
        Ok(self.map_to_tokens(&out, &format!("{prefix}/tokens")))
    }

    /// GFA_pp: `(1 − g)·prompt + g·previous`, `g = σ(prompt_gates.{j})`.
    fn mix(&mut self, j: usize, prompt: &str, previous: &str) -> Result<String> {
        let prefix = format!("backbone.prompt_gates.{j}");
        let logit = self.param(&format!("{prefix}.gate_logit"))?;
        let g = self.op("Sigmoid", &[&logit], &format!("{prefix}/g"));
        let one = self.g.scalar("one", 1.0);
        let keep = self.op("Sub", &[&one, &g], &format!("{prefix}/one_minus_g"));
        let new = self.op("Mul", &[prompt, &keep], &format!("{prefix}/new"));
        let old = self.op("Mul", &[previous, &g], &format!("{prefix}/old"));
        Ok(self.op("Add", &[&new, &old], &format!("{prefix}/mixed")))
    }

    /// Search tokens plus the prompt, weighed per token by `σ(prompt_feature_gates.{i})` when GFA_pb is on.
    fn inject(&mut self, i: usize, search: &str, prompt: &str) -> Result<String> {
        let prefix = format!("backbone.prompt_feature_gates.{i}");
        let weighed = if self.cfg.prompt.gfa_pb {
            let logit = self.param(&format!("{prefix}.gate_logit"))?;
            let g = self.op("Sigmoid", &[&logit], &format!("{prefix}/g"));
            let g = self.reshape(
                &g,
                &[self.cfg.search_tokens(), 1],
                &format!("{prefix}/g_col"),
            );
            self.op("Mul", &[prompt, &g], &format!("{prefix}/weighed"))
        } else {
            prompt.to_string()
        };
        Ok(self.op("Add", &[search, &weighed], &format!("{prefix}/prompted")))
    }

    /// Pre-norm ViT block on (N, D) tokens.
    fn block(&mut self, h: &str, i: usize) -> Result<String> {
        let prefix = format!("backbone.blocks.{i}");
        let (d, heads) = (self.cfg.embed_dim, self.cfg.num_heads);
        let n = self.cfg.template_tokens() + self.cfg.search_tokens();
        let head_dim = d / heads;
        let normed = self.layer_norm(h, &format!("{prefix}.norm1"))?;
        let qkv = self.linear(&normed, &format!("{prefix}.attn.qkv"))?;
        // (N, 3D) → (N, 3, heads, hd) → (3, heads, N, hd), split into q, k, v of (1, heads, N, hd).
        let qkv = self.reshape(
            &qkv,
            &[n, 3, heads, head_dim],
            &format!("{prefix}.attn/qkv5"),
        );
        let qkv = self.transpose(&qkv, &[1, 2, 0, 3], &format!("{prefix}.attn/qkv_heads"));
        let split = self.g.int64s("split_1_1_1", &[1, 1, 1]);
        let qkv = self.g.node_outputs(
            "Split",
            &[&qkv, &split],
            vec![("axis", Int(0))],
            &[
                &format!("{prefix}.attn/q"),
                &format!("{prefix}.attn/k"),
                &format!("{prefix}.attn/v"),
            ],
        );
        let scale = self
            .g
            .scalar("attn_scale", (head_dim as f64).powf(-0.5) as f32);
        let q = self.op(
            "Mul",
            &[&qkv[0], &scale],
            &format!("{prefix}.attn/q_scaled"),
        );
        let kt = self.transpose(&qkv[1], &[0, 1, 3, 2], &format!("{prefix}.attn/k_t"));
        let scores = self.op("MatMul", &[&q, &kt], &format!("{prefix}.attn/scores"));
        let weights = self.g.node(
            "Softmax",
            &[&scores],
            vec![("axis", Int(-1))],
            &format!("{prefix}.attn/weights"),
        );
        let heads_out = self.op(
            "MatMul",
            &[&weights, &qkv[2]],
            &format!("{prefix}.attn/heads"),
        );
        let heads_out =
            self.transpose(&heads_out, &[0, 2, 1, 3], &format!("{prefix}.attn/heads_t"));
        let heads_out = self.reshape(&heads_out, &[n, d], &format!("{prefix}.attn/concat"));
        let attn = self.linear(&heads_out, &format!("{prefix}.attn.proj"))?;
        let h = self.op("Add", &[h, &attn], &format!("{prefix}/attn_residual"));
        let normed = self.layer_norm(&h, &format!("{prefix}.norm2"))?;
        let hidden = self.linear(&normed, &format!("{prefix}.mlp.fc1"))?;
        let hidden = self.gelu(&hidden, &format!("{prefix}.mlp.act"));
        let mlp = self.linear(&hidden, &format!("{prefix}.mlp.fc2"))?;
        Ok(self.op("Add", &[&h, &mlp], &format!("{prefix}/out")))
    }

    /// Exact GELU in the node pattern PyTorch exports (`Div √2, Erf, Add 1, Mul x, Mul 0.5`), which ONNX
    /// Runtime and TensorRT recognise and fuse.
    fn gelu(&mut self, x: &str, out: &str) -> String {
        let sqrt2 = self.g.scalar("sqrt2", std::f32::consts::SQRT_2);
        let one = self.g.scalar("one", 1.0);
        let half = self.g.scalar("half", 0.5);
        let scaled = self.op("Div", &[x, &sqrt2], &format!("{out}/div"));
        let erf = self.op("Erf", &[&scaled], &format!("{out}/erf"));
        let shifted = self.op("Add", &[&erf, &one], &format!("{out}/add"));
        let product = self.op("Mul", &[x, &shifted], &format!("{out}/mul"));
        self.op("Mul", &[&product, &half], out)
    }

    /// One corner tower on the (1, D, s, s) map: four conv3×3 → BN → ReLU, then the 1×1 score conv.
    fn tower(&mut self, map: &str, corner: &str, out: &str) -> Result<String> {
        let mut h = map.to_string();
        for layer in 1..=4 {
            let prefix = format!("box_head.conv{layer}_{corner}");
            let conv = self.conv(&h, &format!("{prefix}.0"), 1, 1)?;
            let bn = format!("{prefix}.1");
            let inputs = [
                self.param(&format!("{bn}.weight"))?,
                self.param(&format!("{bn}.bias"))?,
                self.param(&format!("{bn}.running_mean"))?,
                self.param(&format!("{bn}.running_var"))?,
            ];
            let normed = self.g.node(
                "BatchNormalization",
                &[&conv, &inputs[0], &inputs[1], &inputs[2], &inputs[3]],
                vec![("epsilon", Float(BATCH_NORM_EPS as f32))],
                &bn,
            );
            h = self.op("Relu", &[&normed], &format!("{prefix}.2"));
        }
        let prefix = format!("box_head.conv5_{corner}");
        let w = self.param(&format!("{prefix}.weight"))?;
        let b = self.param(&format!("{prefix}.bias"))?;
        Ok(self.g.node(
            "Conv",
            &[&h, &w, &b],
            vec![
                ("kernel_shape", Ints(vec![1, 1])),
                ("strides", Ints(vec![1, 1])),
                ("pads", Ints(vec![0, 0, 0, 0])),
            ],
            out,
        ))
    }

    /// Soft-argmax of a (1, 1, s, s) score map: the expected (x, y) cell corner, normalised by the crop size.
    fn soft_argmax(&mut self, scores: &str, corner: &str) -> String {
        let (s, size) = (self.cfg.search_grid(), self.cfg.search_size);
        // The corner head's own coordinates: column and row times the cell size, in crop pixels.
        let stride = size as f32 / s as f32;
        let coords: Vec<f32> = (0..s * s)
            .flat_map(|k| [(k % s) as f32 * stride, (k / s) as f32 * stride])
            .collect();
        let coords = self.g.const_f32("cell_xy", &[s * s, 2], &coords);
        let flat = self.reshape(scores, &[1, s * s], &format!("box_head/{corner}/flat"));
        let prob = self.g.node(
            "Softmax",
            &[&flat],
            vec![("axis", Int(-1))],
            &format!("box_head/{corner}/prob"),
        );
        let xy = self.op(
            "MatMul",
            &[&prob, &coords],
            &format!("box_head/{corner}/xy_px"),
        );
        let inv = self.g.scalar("inv_search_size", (1.0 / size as f64) as f32);
        self.op("Mul", &[&xy, &inv], &format!("box_head/{corner}/xy"))
    }

    /// The whole network; returns the names of `pred_boxes`, `score_map_tl`, `score_map_br`.
    fn network(&mut self, template: &str, search: &str) -> Result<(String, String, String)> {
        let cfg = self.cfg;
        let (lz, lx, d) = (cfg.template_tokens(), cfg.search_tokens(), cfg.embed_dim);
        let z = self.patch_embed(template, cfg.template_grid())?;
        let pos_z = self.param("backbone.pos_embed_z")?;
        let pos_z = self.reshape(&pos_z, &[lz, d], "backbone.pos_embed_z/2d");
        let z = self.op("Add", &[&z, &pos_z], "backbone/template_tokens");
        let patches = self.patch_embed(search, cfg.search_grid())?;
        let pos_x = self.param("backbone.pos_embed_x")?;
        let pos_x = self.reshape(&pos_x, &[lx, d], "backbone.pos_embed_x/2d");
        let mut x = self.op("Add", &[&patches, &pos_x], "backbone/search_tokens");
        // Layer 0's prompt comes from the patch tokens before their positional embedding, and is injected
        // before the template and search tokens are joined.
        let mut previous = None;
        if cfg.prompt.dcp {
            let prompt = self.prompt(0, &patches)?;
            x = self.inject(0, &x, &prompt)?;
            previous = Some(prompt);
        }
        let mut h = self.g.node(
            "Concat",
            &[&z, &x],
            vec![("axis", Int(0))],
            "backbone/tokens",
        );
        for i in 0..cfg.depth {
            if i >= 1 && cfg.prompt.dcp {
                let prefix = format!("backbone/layer{i}");
                let search_part = self.rows(&h, lz, lz + lx, &format!("{prefix}/search"));
                let mut prompt = self.prompt(i, &search_part)?;
                if let (Some(prev), true) = (previous.as_deref(), cfg.prompt.gfa_pp) {
                    prompt = self.mix(i - 1, &prompt, prev)?;
                }
                let template_part = self.rows(&h, 0, lz, &format!("{prefix}/template"));
                let prompted = self.inject(i, &search_part, &prompt)?;
                h = self.g.node(
                    "Concat",
                    &[&template_part, &prompted],
                    vec![("axis", Int(0))],
                    &format!("{prefix}/tokens"),
                );
                previous = Some(prompt);
            }
            h = self.block(&h, i)?;
        }
        let h = self.layer_norm(&h, "backbone.norm")?;
        let search_out = self.rows(&h, lz, lz + lx, "box_head/search_tokens");
        let map = self.tokens_to_map(&search_out, "box_head/search_map");
        let tl = self.tower(&map, "tl", SCORE_MAP_TL_OUTPUT)?;
        let br = self.tower(&map, "br", SCORE_MAP_BR_OUTPUT)?;
        let tl_xy = self.soft_argmax(&tl, "tl");
        let br_xy = self.soft_argmax(&br, "br");
        // (x1, y1, x2, y2) → (cx, cy, w, h), as `model::corners_to_cxcywh`.
        let sum = self.op("Add", &[&tl_xy, &br_xy], "box_head/corner_sum");
        let half = self.g.scalar("half", 0.5);
        let centre = self.op("Mul", &[&sum, &half], "box_head/centre");
        let size = self.op("Sub", &[&br_xy, &tl_xy], "box_head/size");
        let boxes = self.g.node(
            "Concat",
            &[&centre, &size],
            vec![("axis", Int(1))],
            "box_head/boxes",
        );
        let pred = self.reshape(&boxes, &[1, 1, 4], PRED_BOXES_OUTPUT);
        Ok((pred, tl, br))
    }
}
