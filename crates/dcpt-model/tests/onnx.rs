//! The exported ONNX graph run in tract (an independent ONNX runtime) against the authors' reference outputs and
//! against our own forward.

mod common;

use std::collections::HashSet;
use std::path::Path;

use candle_core::{Device, Tensor};
use common::{config, max_abs, max_abs_diff, randn};
use dcpt_model::checkpoint::{expected_tensors, fresh_varmap_model_seeded, save_varmap};
use dcpt_model::onnx::{export_onnx, OPSET};
use dcpt_model::{load_model_with_kernels, reference_or_skip, Kernels, ModelConfig};
use tract_onnx::prelude::*;

/// The outputs of an ONNX file run in tract on the given inputs, as candle tensors, in graph output order.
fn run_in_tract(path: &Path, template: &Tensor, search: &Tensor) -> Vec<Tensor> {
    let model = tract_onnx::onnx()
        .model_for_path(path)
        .unwrap()
        .into_optimized()
        .unwrap()
        .into_runnable()
        .unwrap();
    let input = |t: &Tensor| -> TValue {
        let values = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        tract_onnx::prelude::Tensor::from_shape(t.dims(), &values)
            .unwrap()
            .into()
    };
    let outputs = model.run(tvec![input(template), input(search)]).unwrap();
    outputs
        .iter()
        .map(|o| {
            let view = o.to_array_view::<f32>().unwrap();
            let values: Vec<f32> = view.iter().copied().collect();
            Tensor::from_vec(values, view.shape(), &Device::Cpu).unwrap()
        })
        .collect()
}

fn check(name: &str, ours: &Tensor, theirs: &Tensor, abs_tol: f32, rel_tol: f32) {
    assert_eq!(ours.dims(), theirs.dims(), "{name}: shapes differ");
    let diff = max_abs_diff(ours, theirs);
    let scale = max_abs(theirs);
    println!("{name}: max |diff| = {diff:.3e} (max |ref| = {scale:.3e})");
    assert!(
        diff <= abs_tol.max(rel_tol * scale),
        "{name}: max abs diff {diff} exceeds tolerance (abs {abs_tol}, rel {rel_tol} of {scale})"
    );
}

#[test]
fn exported_reference_model_in_tract_matches_the_authors_outputs() {
    let Some(dir) = reference_or_skip!("") else {
        return;
    };
    let cfg = config("reference-depth2.toml");
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("depth2.onnx");
    let export = export_onnx(&cfg.model, &dir.join("dcpt_depth2_official.pth.tar"), &out).unwrap();
    assert_eq!(export.bytes(), std::fs::read(&out).unwrap());
    let io = candle_core::safetensors::load(dir.join("dcpt_depth2_io.safetensors"), &Device::Cpu)
        .unwrap();
    let got = run_in_tract(&out, &io["input.template"], &io["input.search"]);
    check("pred_boxes", &got[0], &io["output.pred_boxes"], 1e-4, 0.0);
    check(
        "score_map_tl",
        &got[1],
        &io["output.score_map_tl"],
        2e-3,
        0.0,
    );
    check(
        "score_map_br",
        &got[2],
        &io["output.score_map_br"],
        2e-3,
        0.0,
    );
}

/// A checkpoint of `cfg` with random weights in which every branch matters: besides the seeded initial values,
/// the gate logits, PReLU slopes and BatchNorm parameters and statistics drawn at random too (a fresh model's
/// gates sit at ±10, where a wrong mix or a missing gate would not show), the prompts' output convolutions
/// and the score convolutions larger than their initialisation (a fresh tiny head scores nearly uniformly, and a
/// soft-argmax of uniform scores hides any error before it).
fn random_checkpoint(cfg: &ModelConfig, path: &Path, seed: u64) {
    let (varmap, _) = fresh_varmap_model_seeded(cfg, &Device::Cpu, seed).unwrap();
    let data = varmap.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for (k, name) in names.into_iter().enumerate() {
        let var = &data[name];
        let shape = var.dims().to_vec();
        let draw = || randn(&shape, seed * 1000 + k as u64);
        let batch_norm = name.starts_with("box_head.") && name.contains(".1.");
        let value = if name.ends_with("gate_logit") || name.ends_with(".act.weight") {
            draw()
        } else if name.starts_with("box_head.conv5_") && name.ends_with(".weight") {
            (draw() * 2.0).unwrap()
        } else if name.starts_with("box_head.") && name.ends_with(".0.weight") {
            (draw() * 0.1).unwrap()
        } else if name.contains(".conv4.") && name.ends_with(".weight") {
            (draw() * 0.3).unwrap()
        } else if batch_norm && name.ends_with(".running_var") {
            (draw().abs().unwrap() + 0.5).unwrap()
        } else if batch_norm && (name.ends_with(".weight") || name.ends_with(".running_mean")) {
            (draw() * 0.5).unwrap()
        } else if batch_norm && name.ends_with(".bias") {
            (draw() * 0.1).unwrap()
        } else {
            continue;
        };
        var.set(&value).unwrap();
    }
    drop(data);
    save_varmap(&varmap, path).unwrap();
}

/// Exports the tiny model with random weights under `prompt` switches, runs it in tract and in our forward
/// (fused kernels, f32, as `dcpt forward` runs) on the same random inputs, and compares.
fn tiny_matches_our_forward(switches: (bool, bool, bool), seed: u64) {
    let mut cfg = config("tiny.toml").model;
    (cfg.prompt.dcp, cfg.prompt.gfa_pp, cfg.prompt.gfa_pb) = switches;
    let tmp = tempfile::tempdir().unwrap();
    let weights = tmp.path().join("tiny.safetensors");
    random_checkpoint(&cfg, &weights, seed);
    let out = tmp.path().join("tiny.onnx");
    export_onnx(&cfg, &weights, &out).unwrap();
    let (tz, tx) = (cfg.template_size, cfg.search_size);
    let template = randn(&[1, 3, tz, tz], seed + 1);
    let search = randn(&[1, 3, tx, tx], seed + 2);
    let got = run_in_tract(&out, &template, &search);
    let model = load_model_with_kernels(&cfg, &weights, &Device::Cpu, Kernels::Fused).unwrap();
    let ours = model.forward(&template, &search).unwrap();
    println!("switches (dcp, gfa_pp, gfa_pb) = {switches:?}");
    check("pred_boxes", &got[0], &ours.pred_boxes, 1e-4, 0.0);
    check("score_map_tl", &got[1], &ours.score_map_tl, 2e-3, 0.0);
    check("score_map_br", &got[2], &ours.score_map_br, 2e-3, 0.0);
}

#[test]
fn tiny_dcpt_in_tract_matches_our_forward() {
    tiny_matches_our_forward((true, true, true), 11);
}

#[test]
fn tiny_ablation_rows_and_base_in_tract_match_our_forward() {
    tiny_matches_our_forward((true, false, false), 21);
    tiny_matches_our_forward((true, true, false), 31);
    tiny_matches_our_forward((true, false, true), 41);
    tiny_matches_our_forward((false, false, false), 51);
}

/// Standard opset-17 operators, the configured input and output shapes, and every weight the forward reads
/// stored under its official name (the tensors it never reads left out).
#[test]
fn the_graph_is_standard_opset_17_under_official_names() {
    let cfg = config("tiny.toml").model;
    let tmp = tempfile::tempdir().unwrap();
    let weights = tmp.path().join("tiny.safetensors");
    random_checkpoint(&cfg, &weights, 3);
    let out = tmp.path().join("tiny.onnx");
    let export = export_onnx(&cfg, &weights, &out).unwrap();
    let bytes = std::fs::read(&out).unwrap();
    let model = onnx_rs::parse(&bytes).unwrap();
    assert_eq!(model.opset_import.len(), 1);
    assert_eq!(
        (model.opset_import[0].domain, model.opset_import[0].version),
        ("", OPSET)
    );
    let graph = model.graph.as_ref().unwrap();
    let shape = |v: &onnx_rs::ast::ValueInfo| -> (String, Vec<i64>) {
        let Some(onnx_rs::ast::TypeValue::Tensor(t)) = v.r#type.as_ref().unwrap().value.as_ref()
        else {
            panic!("{}: not a tensor", v.name)
        };
        let dims = t.shape.as_ref().unwrap().dim.iter().map(|d| match d.value {
            onnx_rs::ast::Dimension::Value(v) => v,
            onnx_rs::ast::Dimension::Param(_) => -1,
        });
        (v.name.to_string(), dims.collect())
    };
    let io: Vec<_> = graph.input.iter().chain(&graph.output).map(shape).collect();
    let expect = |n: &str, d: &[i64]| (n.to_string(), d.to_vec());
    assert_eq!(
        io,
        vec![
            expect("template", &[1, 3, 64, 64]),
            expect("search", &[1, 3, 128, 128]),
            expect("pred_boxes", &[1, 1, 4]),
            expect("score_map_tl", &[1, 1, 8, 8]),
            expect("score_map_br", &[1, 1, 8, 8]),
        ]
    );
    let standard = [
        "Add",
        "BatchNormalization",
        "Concat",
        "Conv",
        "Div",
        "Erf",
        "Gemm",
        "LayerNormalization",
        "MatMul",
        "Mul",
        "PRelu",
        "ReduceMean",
        "Relu",
        "Reshape",
        "Sigmoid",
        "Slice",
        "Softmax",
        "Split",
        "Sub",
        "Transpose",
    ];
    for node in &graph.node {
        assert!(
            standard.contains(&node.op_type.as_str()) && node.domain.is_empty(),
            "{}: operator {}",
            node.name,
            node.op_type
        );
    }
    let unused = |n: &str| {
        n == "backbone.cls_token"
            || n == "backbone.pos_embed"
            || n.starts_with("backbone.patch_embed_prompt.")
            || n.ends_with(".num_batches_tracked")
    };
    let official: HashSet<String> = expected_tensors(&cfg)
        .unwrap()
        .into_iter()
        .map(|s| s.name)
        .filter(|n| !unused(n))
        .collect();
    let stored: HashSet<String> = graph
        .initializer
        .iter()
        .map(|t| t.name().to_string())
        .filter(|n| !n.starts_with("const/"))
        .collect();
    assert_eq!(stored, official);
    assert_eq!(export.weights(), official.len());
}
