//! A few training steps of each stage on both kernel sets, from the same seeded weights and batch: the
//! losses agree step after step (the fused ops' hand-written backward against candle's autograd). And the
//! same in bf16 mixed precision against f32, and the precision resolution that keeps training in f32 where AMX
//! cannot run.

use candle_core::{Device, Tensor};
use dcpt_kernels::cpu::detect::Isa;
use dcpt_model::checkpoint::fresh_varmap_model_seeded;
use dcpt_model::{
    DcptConfig, Kernels, Machine, ModelOptions, Precision, PrecisionRequest, Stage, Workload,
};
use dcpt_train::actor::apply_running_stats;
use dcpt_train::optim::{clip_grad_norm, AdamW, AdamWConfig};
use dcpt_train::{build_stage_model, Actor, LossWeights, TrainBatch};

const TINY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/tiny.toml");

fn uniform(shape: &[usize], seed: u64, lo: f32, hi: f32) -> Tensor {
    let n: usize = shape.iter().product();
    let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
    let v: Vec<f32> = (0..n)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            lo + (hi - lo) * ((state >> 40) as f32 / (1u64 << 24) as f32)
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// Losses of `steps` optimiser steps of `stage` on `options` (kernels, or kernels and precision).
fn losses(stage: Stage, options: impl Into<ModelOptions>, steps: usize) -> Vec<f64> {
    let device = Device::Cpu;
    let mut cfg = DcptConfig::from_toml_file(std::path::Path::new(TINY))
        .unwrap()
        .model;
    cfg.prompt.dcp = stage == Stage::Prompt;
    let (varmap, _) = fresh_varmap_model_seeded(&cfg, &device, 11).unwrap();
    let (model, trainable) =
        build_stage_model(&cfg, &varmap, stage, 0.1, &device, options).unwrap();
    let actor = Actor::new(model, stage, LossWeights::default());
    let mut optimiser = AdamW::new(trainable, AdamWConfig::default()).unwrap();
    let b = 3;
    let batch = TrainBatch {
        template: uniform(&[b, 3, cfg.template_size, cfg.template_size], 1, -2.0, 2.0),
        search: uniform(&[b, 3, cfg.search_size, cfg.search_size], 2, -2.0, 2.0),
        search_boxes: uniform(&[b, 4], 3, 0.2, 0.4),
    };
    (0..steps)
        .map(|_| {
            let out = actor.forward(&batch, None).unwrap();
            let total = out.loss.values().unwrap().total;
            let grads = out.loss.total.backward().unwrap();
            let mut grads = optimiser.gradients(&grads);
            clip_grad_norm(&mut grads, 0.1).unwrap();
            optimiser.step(&grads, 1e-3).unwrap();
            apply_running_stats(&varmap, &out.running_stats).unwrap();
            total
        })
        .collect()
}

#[test]
fn both_stages_train_alike_on_both_kernel_sets() {
    for stage in [Stage::Foundation, Stage::Prompt] {
        let fused = losses(stage, Kernels::Fused, 4);
        let candle = losses(stage, Kernels::Candle, 4);
        eprintln!("{stage}: fused {fused:?}\n{stage}: candle {candle:?}");
        assert!(
            fused.windows(2).any(|w| w[0] != w[1]),
            "{stage}: the loss never moved, so the steps trained nothing"
        );
        for (step, (a, b)) in fused.iter().zip(&candle).enumerate() {
            assert!(
                (a - b).abs() <= 1e-4 * b.abs().max(1.0),
                "{stage} step {step}: loss {a} on fused kernels, {b} on candle's"
            );
        }
    }
}

#[test]
fn both_stages_train_alike_in_bf16_and_fp32() {
    if let Some(reason) = dcpt_kernels::cpu::detect::unavailable_reason() {
        eprintln!(
            "both_stages_train_alike_in_bf16_and_fp32: skipped, the bf16 GEMMs cannot run here ({reason})"
        );
        return;
    }
    let bf16 = ModelOptions {
        kernels: Kernels::Fused,
        precision: Precision::Bf16,
    };
    for stage in [Stage::Foundation, Stage::Prompt] {
        let mixed = losses(stage, bf16, 4);
        let full = losses(stage, Kernels::Fused, 4);
        eprintln!("{stage}: bf16 {mixed:?}\n{stage}: fp32 {full:?}");
        assert!(
            mixed.windows(2).any(|w| w[0] != w[1]),
            "{stage}: the bf16 loss never moved"
        );
        // The first loss is a forward only: the tiny model's boxes within the forward criterion of issue 14
        // (2e-3), through L1 (weight 5) and GIoU (weight 2, ~1/0.3 per unit of box) ≲ 2.5e-2 of a loss ~2.5,
        // so 1e-2 relative. Later steps add the bf16 gradients' effect on the updates: 3e-2.
        for (step, (a, b)) in mixed.iter().zip(&full).enumerate() {
            let bound = if step == 0 { 1e-2 } else { 3e-2 };
            assert!(
                (a - b).abs() <= bound * b.abs().max(1.0),
                "{stage} step {step}: loss {a} in bf16, {b} in fp32"
            );
        }
        assert_ne!(mixed, full, "{stage}: bf16 gave f32's losses bit for bit");
    }
}

/// The fallback, forced: where AMX cannot run (`resolve` is given the reason), `auto` trains in f32 — exactly
/// the f32 run — and an explicit bf16 is refused with the reason instead of running anything else.
#[test]
fn without_amx_training_falls_back_to_fp32() {
    // An AVX2 machine without AMX, where inference's `auto` is int8: training's is fp32.
    let no_amx = Machine {
        bf16: Err("forced for this test: no AMX"),
        tier: Isa::Avx2,
    };
    let auto = PrecisionRequest::Auto
        .resolve(Workload::Training, Kernels::Fused, no_amx)
        .unwrap();
    assert_eq!(auto, Precision::Fp32);
    let options = ModelOptions {
        kernels: Kernels::Fused,
        precision: auto,
    };
    for stage in [Stage::Foundation, Stage::Prompt] {
        assert_eq!(
            losses(stage, options, 2),
            losses(stage, Kernels::Fused, 2),
            "{stage}"
        );
    }
    let err = PrecisionRequest::Bf16
        .resolve(Workload::Training, Kernels::Fused, no_amx)
        .unwrap_err()
        .to_string();
    assert!(err.contains("forced for this test"), "{err}");
    let amx = Machine {
        bf16: Ok(dcpt_kernels::cpu::detect::Bf16Unit::AmxTiles),
        tier: Isa::Amx,
    };
    let err = PrecisionRequest::Bf16
        .resolve(Workload::Training, Kernels::Candle, amx)
        .unwrap_err()
        .to_string();
    assert!(err.contains("--kernels candle"), "{err}");
}
