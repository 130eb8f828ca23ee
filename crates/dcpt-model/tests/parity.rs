//! Parity with the authors' PyTorch outputs on the depth-2, paper-width reference model.

mod common;

use candle_core::{Device, Tensor};
use common::{config, max_abs, max_abs_diff};
use dcpt_model::reference_or_skip;
use dcpt_model::{load_model_with_kernels, ForwardOptions, Kernels};

fn check(name: &str, ours: &Tensor, theirs: &Tensor, abs_tol: f32, rel_tol: f32) {
    let diff = max_abs_diff(ours, theirs);
    let scale = max_abs(theirs);
    println!("{name}: max |diff| = {diff:.3e} (max |ref| = {scale:.3e})");
    assert!(
        diff <= abs_tol.max(rel_tol * scale),
        "{name}: max abs diff {diff} exceeds tolerance (abs {abs_tol}, rel {rel_tol} of {scale})"
    );
}

fn run_parity(weights: &str, kernels: Kernels) {
    let Some(dir) = reference_or_skip!("") else {
        return;
    };
    let cfg = config("reference-depth2.toml");
    let device = Device::Cpu;
    let model = load_model_with_kernels(&cfg.model, &dir.join(weights), &device, kernels).unwrap();
    let io =
        candle_core::safetensors::load(dir.join("dcpt_depth2_io.safetensors"), &device).unwrap();
    let options = ForwardOptions {
        record_blocks: true,
        ..Default::default()
    };
    let out = model
        .forward_with(&io["input.template"], &io["input.search"], &options)
        .unwrap();
    for i in 0..cfg.model.depth {
        check(
            &format!("block_in.{i}"),
            &out.blocks.inputs[i],
            &io[&format!("output.block_in.{i}")],
            1e-3,
            1e-4,
        );
        check(
            &format!("block_out.{i}"),
            &out.blocks.outputs[i],
            &io[&format!("output.block_out.{i}")],
            1e-3,
            1e-4,
        );
    }
    check(
        "backbone_out",
        &out.backbone_out,
        &io["output.backbone_out"],
        1e-3,
        1e-4,
    );
    check(
        "score_map_tl",
        &out.score_map_tl,
        &io["output.score_map_tl"],
        1e-3,
        1e-4,
    );
    check(
        "score_map_br",
        &out.score_map_br,
        &io["output.score_map_br"],
        1e-3,
        1e-4,
    );
    check(
        "pred_boxes",
        &out.pred_boxes,
        &io["output.pred_boxes"],
        1e-4,
        0.0,
    );
}

#[test]
fn depth2_safetensors_matches_reference() {
    run_parity("dcpt_depth2_weights.safetensors", Kernels::Fused);
}

#[test]
fn depth2_safetensors_matches_reference_on_candle_kernels() {
    run_parity("dcpt_depth2_weights.safetensors", Kernels::Candle);
}

#[test]
fn depth2_official_pth_tar_matches_reference() {
    run_parity("dcpt_depth2_official.pth.tar", Kernels::Fused);
}

#[test]
fn pth_tar_and_safetensors_hold_identical_tensors() {
    let Some(dir) = reference_or_skip!("") else {
        return;
    };
    let cfg = config("reference-depth2.toml");
    let a = dcpt_model::checkpoint::read_checked(
        &cfg.model,
        &dir.join("dcpt_depth2_weights.safetensors"),
        dcpt_model::MissingKeys::Error,
        &Device::Cpu,
    )
    .unwrap();
    let b = dcpt_model::checkpoint::read_checked(
        &cfg.model,
        &dir.join("dcpt_depth2_official.pth.tar"),
        dcpt_model::MissingKeys::Error,
        &Device::Cpu,
    )
    .unwrap();
    assert_eq!(a.len(), b.len());
    for (name, t) in &a {
        let u = &b[name];
        assert_eq!(t.dtype(), u.dtype(), "{name}");
        let same = t
            .flatten_all()
            .unwrap()
            .to_dtype(candle_core::DType::F64)
            .unwrap()
            .to_vec1::<f64>()
            .unwrap()
            == u.flatten_all()
                .unwrap()
                .to_dtype(candle_core::DType::F64)
                .unwrap()
                .to_vec1::<f64>()
                .unwrap();
        assert!(
            same,
            "{name} differs between the .pth.tar and the safetensors file"
        );
    }
}
