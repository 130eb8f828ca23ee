//! The packed MLP branch (`fused::layer_norm_mlp_residual`: the LayerNorm written straight into fc1's bf16 tiles,
//! fc1's GELU output straight into fc2's) against the composition of the LayerNorm and the two packed
//! linears, which rounds the same f32 values to bf16 when each GEMM packs its input: the two must agree
//! exactly. Against the f32 composition it must stay within bf16's
//! rounding: two GEMMs of relative Frobenius error at most √(2/3)·2⁻⁸ each on random inputs (see
//! `tests/amx.rs`), so twice that bound.

use candle_core::{Device, Tensor};
use dcpt_kernels::ops::{self as fused, Activation};
use dcpt_model::ops::Linear;
use dcpt_model::{Kernels, ModelOptions, Precision};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn uniform(rng: &mut ChaCha8Rng, shape: &[usize], scale: f32) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-scale..scale)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

#[test]
fn packed_mlp_equals_the_composed_packed_linears() {
    if let Some(reason) = dcpt_kernels::cpu::detect::unavailable_reason() {
        println!("packed_mlp_equals_the_composed_packed_linears: skipped, {reason}");
        return;
    }
    let bf16 = ModelOptions {
        kernels: Kernels::Fused,
        precision: Precision::Bf16,
    };
    // The paper's block (320 tokens, 768 → 3072 → 768) and awkward sizes (K and M off the tile grid).
    for (seed, (b, m, d, h)) in [(1u64, (1, 320, 768, 3072)), (2, (2, 37, 80, 200))] {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let x = uniform(&mut rng, &[b, m, d], 2.0);
        let (ln_w, ln_b) = (
            (uniform(&mut rng, &[d], 0.5) + 1.0).unwrap(),
            uniform(&mut rng, &[d], 0.2),
        );
        let eps = 1e-6;
        let normed = fused::layer_norm(&x, &ln_w, &ln_b, eps).unwrap();
        let (w1, b1) = (
            uniform(&mut rng, &[h, d], 1.0 / (d as f32).sqrt()),
            uniform(&mut rng, &[h], 0.5),
        );
        let (w2, b2) = (
            uniform(&mut rng, &[d, h], 1.0 / (h as f32).sqrt()),
            uniform(&mut rng, &[d], 0.5),
        );
        let fc1 = Linear::with_options(w1.clone(), b1.clone(), bf16)
            .unwrap()
            .freeze()
            .unwrap();
        let fc2 = Linear::with_options(w2.clone(), b2.clone(), bf16)
            .unwrap()
            .freeze()
            .unwrap();
        let fused_out = fused::layer_norm_mlp_residual(
            &x,
            (&ln_w, &ln_b, eps),
            fc1.packed().expect("fc1 packed"),
            fc2.packed().expect("fc2 packed"),
        )
        .unwrap();
        let composed = fc2
            .forward_residual(&fc1.forward_act(&normed, Activation::Gelu).unwrap(), &x)
            .unwrap();
        assert_eq!(fused_out.dims(), composed.dims());
        let (ours, theirs) = (values(&fused_out), values(&composed));
        let differ = ours.iter().zip(&theirs).filter(|(a, b)| a != b).count();
        assert_eq!(
            differ,
            0,
            "{differ} of {} values differ ({m} × {d} × {h})",
            ours.len()
        );

        // Against f32: the branch (output minus residual) within twice one GEMM's bf16 bound.
        let f32_opts = ModelOptions::fp32(Kernels::Fused);
        let fc1 = Linear::with_options(w1, b1, f32_opts)
            .unwrap()
            .freeze()
            .unwrap();
        let fc2 = Linear::with_options(w2, b2, f32_opts)
            .unwrap()
            .freeze()
            .unwrap();
        let branch = fc2
            .forward(&fc1.forward_act(&normed, Activation::Gelu).unwrap())
            .unwrap();
        let (branch, res) = (values(&branch), values(&x));
        let (mut err, mut norm) = (0f64, 0f64);
        for ((o, r), e) in ours.iter().zip(&res).zip(&branch) {
            let d = (o - r) as f64 - *e as f64;
            err += d * d;
            norm += (*e as f64) * (*e as f64);
        }
        let rel = (err / norm).sqrt();
        let bound = 2.0 * (2.0f64 / 3.0).sqrt() / 256.0;
        println!(
            "packed MLP vs f32 ({m} × {d} × {h}): relative Frobenius {rel:.2e} (bound {bound:.2e})"
        );
        assert!(rel < bound && rel > 0.0, "relative error {rel:.2e}");
    }
}

#[test]
fn packed_mlp_says_which_shapes_disagree() {
    if dcpt_kernels::cpu::detect::unavailable_reason().is_some() {
        return;
    }
    let bf16 = ModelOptions {
        kernels: Kernels::Fused,
        precision: Precision::Bf16,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let fc1 = Linear::with_options(
        uniform(&mut rng, &[64, 32], 0.1),
        uniform(&mut rng, &[64], 0.1),
        bf16,
    )
    .unwrap()
    .freeze()
    .unwrap();
    let fc2 = Linear::with_options(
        uniform(&mut rng, &[32, 64], 0.1),
        uniform(&mut rng, &[32], 0.1),
        bf16,
    )
    .unwrap()
    .freeze()
    .unwrap();
    let x = uniform(&mut rng, &[1, 5, 32], 1.0);
    let (w, b) = (uniform(&mut rng, &[31], 1.0), uniform(&mut rng, &[32], 1.0));
    let e = fused::layer_norm_mlp_residual(
        &x,
        (&w, &b, 1e-6),
        fc1.packed().unwrap(),
        fc2.packed().unwrap(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("norm [31] and [32]"), "{e}");
    // An f32 layer offers its weight packed for the f32 GEMM once frozen, and none before; nor has a bf16
    // layer before its freeze.
    let plain = Linear::new(
        uniform(&mut rng, &[4, 4], 0.1),
        uniform(&mut rng, &[4], 0.1),
        Kernels::Fused,
    )
    .unwrap();
    assert!(plain.packed().is_none());
    let frozen = plain.freeze().unwrap();
    assert_eq!(
        frozen.packed().map(|(w, _)| w.packed.backend()),
        Some(dcpt_kernels::cpu::detect::Backend::Fp32)
    );
    let unfrozen = Linear::with_options(
        uniform(&mut rng, &[4, 4], 0.1),
        uniform(&mut rng, &[4], 0.1),
        bf16,
    )
    .unwrap();
    assert!(unfrozen.packed().is_none());
}

/// The LayerNorm-fed projection (`fused::layer_norm_linear`, the block's `qkv`) against LayerNorm then the
/// packed linear: exactly equal, for the paper's shape and an awkward one.
#[test]
fn packed_norm_linear_equals_layer_norm_then_the_packed_linear() {
    if let Some(reason) = dcpt_kernels::cpu::detect::unavailable_reason() {
        println!("packed_norm_linear_equals_layer_norm_then_the_packed_linear: skipped, {reason}");
        return;
    }
    let bf16 = ModelOptions {
        kernels: Kernels::Fused,
        precision: Precision::Bf16,
    };
    for (seed, (b, m, d, n)) in [(4u64, (1, 320, 768, 2304)), (5, (3, 21, 72, 50))] {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let x = uniform(&mut rng, &[b, m, d], 2.0);
        let (ln_w, ln_b) = (
            (uniform(&mut rng, &[d], 0.5) + 1.0).unwrap(),
            uniform(&mut rng, &[d], 0.2),
        );
        let lin = Linear::with_options(
            uniform(&mut rng, &[n, d], 1.0 / (d as f32).sqrt()),
            uniform(&mut rng, &[n], 0.5),
            bf16,
        )
        .unwrap()
        .freeze()
        .unwrap();
        let ours =
            fused::layer_norm_linear(&x, (&ln_w, &ln_b, 1e-6), lin.packed().unwrap()).unwrap();
        let normed = fused::layer_norm(&x, &ln_w, &ln_b, 1e-6).unwrap();
        let theirs = lin.forward(&normed).unwrap();
        assert_eq!(ours.dims(), &[b, m, n]);
        let (ours, theirs) = (values(&ours), values(&theirs));
        let differ = ours.iter().zip(&theirs).filter(|(a, b)| a != b).count();
        assert_eq!(
            differ,
            0,
            "{differ} of {} values differ ({m} × {d} × {n})",
            ours.len()
        );
    }
}
