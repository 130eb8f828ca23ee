//! The DCPT adapter gives the reference network's box for the reference crops.

use std::path::PathBuf;

use candle_core::Device;
use dcpt_eval::{BoxPredictor, DcptPredictor};

fn reference(name: &str) -> PathBuf {
    let p = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../shared/reference"
    ))
    .join(name);
    assert!(p.is_file(), "reference file missing: {}", p.display());
    p
}

#[test]
fn adapter_matches_reference_pred_boxes() {
    let mut cfg = dcpt_model::DcptConfig::paper();
    cfg.model.depth = 2;
    let device = Device::Cpu;
    let mut predictor = DcptPredictor::load(
        &cfg,
        &reference("dcpt_depth2_weights.safetensors"),
        &device,
        dcpt_model::Kernels::Fused,
    )
    .expect("load model");
    let io = candle_core::safetensors::load(reference("dcpt_depth2_io.safetensors"), &device)
        .expect("io");
    predictor
        .set_template(&io["input.template"])
        .expect("template");
    let got = predictor.predict(&io["input.search"]).expect("predict");
    let want: Vec<f32> = io["output.pred_boxes"]
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() < 1e-4, "got {got:?}, want {want:?}");
    }
    assert_eq!(
        dcpt_eval::tracker_params(&cfg),
        dcpt_eval::TrackerParams::default()
    );
}
