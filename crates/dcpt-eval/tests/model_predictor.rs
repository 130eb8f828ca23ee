//! The DCPT adapter gives the reference network's box for the reference crops.

use candle_core::Device;
use dcpt_eval::{BoxPredictor, DcptPredictor};

#[test]
fn adapter_matches_reference_pred_boxes() {
    let (Some(weights), Some(io_file)) = (
        dcpt_model::reference_or_skip!("dcpt_depth2_weights.safetensors"),
        dcpt_model::reference_or_skip!("dcpt_depth2_io.safetensors"),
    ) else {
        return;
    };
    let mut cfg = dcpt_model::DcptConfig::paper();
    cfg.model.depth = 2;
    let device = Device::Cpu;
    let mut predictor = DcptPredictor::load(
        &cfg,
        &weights,
        &device,
        dcpt_model::ModelOptions::fp32(dcpt_model::Kernels::Fused),
    )
    .expect("load model");
    let io = candle_core::safetensors::load(io_file, &device).expect("io");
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
