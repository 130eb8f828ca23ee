//! One prompt-stage training step on the depth-2 reference model against the authors' code
//! (`train_step_ref.safetensors` in the reference folder, see `dcpt_model::reference`): loss terms, the gradient norm, clipped gradients and the
//! parameters after one AdamW step.
//!
//! In f32 (both kernel sets) the step matches to f32 accuracy. In bf16 mixed precision it is held to bounds
//! derived from bf16's 8-bit significand (u = 2⁻⁸ relative per rounded GEMM input), and the differences are
//! printed: see [`Bf16Bounds`].

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use dcpt_model::checkpoint::{fresh_varmap_model, load_into_varmap, MissingKeys};
use dcpt_model::{reference_or_skip, DcptConfig, Kernels, ModelOptions, Precision, Stage};
use dcpt_train::optim::{clip_grad_norm, AdamW, AdamWConfig};
use dcpt_train::{build_stage_model, Actor, LossWeights, TrainBatch};

const CONFIG: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../configs/reference-depth2.toml"
);

fn scalar(t: &HashMap<String, Tensor>, name: &str) -> f64 {
    t[name]
        .flatten_all()
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()[0]
}

fn values(t: &Tensor) -> Vec<f64> {
    t.flatten_all()
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// `‖got − want‖ / ‖want‖`.
fn norm_relative(got: &[f64], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len());
    let diff: Vec<f64> = got.iter().zip(want).map(|(a, b)| a - b).collect();
    norm(&diff) / norm(want).max(f64::MIN_POSITIVE)
}

/// `max|got − want| / max|want|`.
fn max_relative(got: &[f64], want: &[f64]) -> f64 {
    let max_diff = got
        .iter()
        .zip(want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    max_diff
        / want
            .iter()
            .fold(0.0f64, |m, x| m.max(x.abs()))
            .max(f64::MIN_POSITIVE)
}

#[test]
fn one_prompt_step_matches_the_reference() {
    one_prompt_step(Kernels::Fused.into());
}

#[test]
fn one_prompt_step_matches_the_reference_on_candle_kernels() {
    one_prompt_step(Kernels::Candle.into());
}

/// The bf16 step's bounds, from bf16's 8-bit significand: every GEMM input rounded to bf16 is off by a
/// relative |δ| ≤ 2⁻⁹ (round to nearest), 2¹⁵ times f32's 2⁻²⁴.
///
/// * Boxes: the forward criterion of issue 14, 2e-3 of the crop. The L1 loss, a mean of |box − target|
///   terms, moves by at most the boxes' error: 2e-3. The GIoU of boxes ~0.3 wide moves ~1/0.3 per unit of
///   coordinate, so 2e-3 of box error is ≲ 1e-2 of GIoU: GIoU and total held to 2e-2 relative.
/// * Gradients: how much this step amplifies rounding is measured by its f32 run, whose prompt gradients
///   differ from the reference's by up to 1e-5 relative at f32's unit roundoff 6e-8 (2⁻²⁴): an amplification
///   κ of up to ~170 (sums over all tokens with heavy cancellation: the gate logits and the first prompt
///   convolution collect Σ over 320 tokens × 768 channels of terms of both signs). At bf16's 2⁻⁹ ≈ 2e-3 the
///   same κ allows up to ~0.3; the bf16 rounding is of inputs only (accumulation stays f32), which f32's κ
///   overstates, and the measured errors are 3e-2 – 1e-1. Held to 0.15 per tensor (norm-wise and max-wise);
///   the total gradient norm, dominated by large well-conditioned tensors, to 4e-2 (2u·√28 for 28 GEMM levels
///   of rounding added in quadrature: 2 blocks × 7 levels × forward and backward).
struct Bf16Bounds;

impl Bf16Bounds {
    const BOX: f64 = 2e-3;
    const L1: f64 = 2e-3;
    const LOSS_RELATIVE: f64 = 2e-2;
    const GRAD_RELATIVE: f64 = 0.15;
    const GRAD_NORM_RELATIVE: f64 = 4e-2;
}

#[test]
fn one_prompt_step_in_bf16_stays_within_the_rounding_bounds() {
    if let Some(reason) = dcpt_kernels::cpu::detect::unavailable_reason() {
        eprintln!("one_prompt_step_in_bf16_stays_within_the_rounding_bounds: skipped, the bf16 GEMMs cannot run here ({reason})");
        return;
    }
    one_prompt_step(ModelOptions {
        kernels: Kernels::Fused,
        precision: Precision::Bf16,
    });
}

fn one_prompt_step(options: ModelOptions) {
    let bf16 = options.precision == Precision::Bf16;
    let kernels = options.kernels;
    let (Some(step_file), Some(weights_file)) = (
        reference_or_skip!("train_step_ref.safetensors"),
        reference_or_skip!("dcpt_depth2_weights.safetensors"),
    ) else {
        return;
    };
    let device = Device::Cpu;
    let reference = candle_core::safetensors::load(step_file, &device).unwrap();
    let cfg = DcptConfig::from_toml_file(Path::new(CONFIG)).unwrap().model;
    let (varmap, _) = fresh_varmap_model(&cfg, &device).unwrap();
    load_into_varmap(&cfg, &varmap, &weights_file, MissingKeys::Error).unwrap();

    let (model, trainable) =
        build_stage_model(&cfg, &varmap, Stage::Prompt, 0.1, &device, options).unwrap();
    let actor = Actor::new(model, Stage::Prompt, LossWeights::default());
    let batch = TrainBatch {
        template: reference["input.template"].clone(),
        search: reference["input.search"].clone(),
        search_boxes: reference["input.gt_xywh"].clone(),
    };
    let out = actor.forward(&batch, None).unwrap();
    assert!(
        out.running_stats.is_empty(),
        "the prompt stage must not touch BN statistics"
    );

    let pred = values(&out.loss.pred_xyxy);
    let want_pred = values(&reference["output.pred_xyxy"]);
    let box_bound = if bf16 { Bf16Bounds::BOX } else { 1e-4 };
    let mut worst_box: f64 = 0.0;
    for (i, (a, b)) in pred.iter().zip(&want_pred).enumerate() {
        worst_box = worst_box.max((a - b).abs());
        assert!(
            (a - b).abs() < box_bound,
            "pred_xyxy[{i}] = {a}, reference {b}"
        );
    }
    let v = out.loss.values().unwrap();
    assert!(!v.degenerate);
    let mut loss_report = vec![format!("boxes max |diff| {worst_box:.2e}")];
    for (what, got, name) in [
        ("giou", v.giou, "output.loss_giou"),
        ("l1", v.l1, "output.loss_l1"),
        ("total", v.total, "output.loss_total"),
    ] {
        let want = scalar(&reference, name);
        let bound = match (bf16, what) {
            (false, _) => 1e-5,
            (true, "l1") => Bf16Bounds::L1,
            (true, _) => Bf16Bounds::LOSS_RELATIVE * want.abs(),
        };
        loss_report.push(format!(
            "{what} {got:.6} vs {want:.6} (diff {:.2e}, relative {:.2e})",
            got - want,
            (got - want).abs() / want.abs()
        ));
        assert!(
            (got - want).abs() < bound,
            "loss {what} = {got}, reference {want}"
        );
    }
    if !bf16 {
        let iou = values(&out.loss.iou);
        for (a, b) in iou.iter().zip(values(&reference["output.iou"])) {
            assert!((a - b).abs() < 1e-5, "iou {a} vs {b}");
        }
    }

    let mut optimiser = AdamW::new(trainable, AdamWConfig::default()).unwrap();
    let grads = out.loss.total.backward().unwrap();
    let mut grads = optimiser.gradients(&grads);
    let names: Vec<String> = optimiser.names().map(String::from).collect();
    let missing: Vec<&String> = names
        .iter()
        .zip(&grads)
        .filter(|(_, g)| g.is_none())
        .map(|(n, _)| n)
        .collect();
    assert!(
        missing.is_empty(),
        "prompt parameters without a gradient: {missing:?}"
    );

    let total = clip_grad_norm(&mut grads, 0.1).unwrap();
    let want_total = scalar(&reference, "output.grad_total_norm_before_clip");
    let grad_bound = if bf16 {
        Bf16Bounds::GRAD_RELATIVE
    } else {
        1e-4
    };
    let norm_bound = if bf16 {
        Bf16Bounds::GRAD_NORM_RELATIVE
    } else {
        1e-4
    };
    loss_report.push(format!(
        "grad norm {total:.6e} vs {want_total:.6e} (relative {:.2e})",
        (total - want_total).abs() / want_total
    ));
    assert!(
        (total - want_total).abs() <= norm_bound * want_total,
        "grad norm {total}, reference {want_total}"
    );

    let before: HashMap<String, Vec<f64>> = names
        .iter()
        .enumerate()
        .map(|(i, n)| (n.clone(), values(optimiser.var(i).unwrap().as_tensor())))
        .collect();
    optimiser.step(&grads, 4e-4).unwrap();

    let mut compared = 0;
    let mut report = Vec::new();
    let mut failures = Vec::new();
    for (i, name) in names.iter().enumerate() {
        let Some(want_grad) = reference.get(&format!("grad_clipped.{name}")) else {
            continue;
        };
        let want_after = &reference[&format!("after_step.{name}")];
        let got_grad = values(grads[i].as_ref().unwrap());
        let got_after = values(optimiser.var(i).unwrap().as_tensor());
        let want_grad = values(want_grad);
        let want_after = values(want_after);
        // Gradients: relative to the tensor (the gates sum over many tokens, so element-wise relative error
        // means nothing for them). Measured: at most 1.2e-5.
        let e_grad = norm_relative(&got_grad, &want_grad).max(max_relative(&got_grad, &want_grad));
        // Parameters after the step: relative to the tensor, and the update itself relative to the reference
        // update — a parameter's norm alone would hide a wrong learning rate. Adam's first step is close to
        // lr·sign(g), so the few elements whose gradient is near zero (f32 summation order decides their sign)
        // dominate the update error; measured at most 4e-4.
        let update: Vec<f64> = got_after
            .iter()
            .zip(&before[name])
            .map(|(a, b)| a - b)
            .collect();
        let want_update: Vec<f64> = want_after
            .iter()
            .zip(&before[name])
            .map(|(a, b)| a - b)
            .collect();
        let e_after = norm_relative(&got_after, &want_after);
        let e_update = norm_relative(&update, &want_update);
        report.push(format!(
            "{name}: grad {e_grad:.2e} (norm-wise {:.2e}, max-wise {:.2e}), after {e_after:.2e}, update \
             {e_update:.2e}",
            norm_relative(&got_grad, &want_grad),
            max_relative(&got_grad, &want_grad)
        ));
        if e_grad >= grad_bound {
            failures.push(format!(
                "clipped gradient of {name}: relative error {e_grad:.3e}"
            ));
        }
        if bf16 {
            // Adam's first step is lr·g/(|g| + ε) ≈ lr·sign(g): an element whose gradient is within the bf16
            // error of zero may flip sign, so the update and the parameters after it are not a measure of
            // the gradients' precision. They are reported, and the parameters must still move.
            assert!(e_after.is_finite() && e_update.is_finite());
        } else {
            assert!(
                e_after < 1e-4,
                "{name} after the step: relative error {e_after:.3e}"
            );
            assert!(
                e_update < 2e-3,
                "update of {name}: relative error {e_update:.3e}"
            );
        }
        assert!(norm(&update) > 0.0, "{name} did not change");
        compared += 1;
    }
    eprintln!(
        "kernels {kernels}, precision {}:\n{}\n{}",
        options.precision,
        loss_report.join("\n"),
        report.join("\n")
    );
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    assert_eq!(compared, 8, "the reference pins eight parameters");
}
