//! bf16 mixed-precision training ops (`Precision::Bf16` while gradients flow) against the f32 fused ops: the
//! forward values and the gradients of `Σ out·R` (R random, so the upstream gradient R itself is exact).
//!
//! Tolerances. bf16 keeps 8 significant bits: rounding an input costs a relative error |δ| ≤ u = 2⁻⁸ (2⁻⁹
//! for round-to-nearest; the bound keeps a factor 2 of slack, as `tests/amx.rs` does). A product of two
//! rounded inputs is exact in f32, so each element of a GEMM C = Σ a·b is within (2u + u²)·S of the f32
//! result, S = Σ|a|·|b| the same sum over absolute values; f32 accumulation adds about K·2⁻²⁴·S on both
//! sides. The linear layer's forward, dX = R·W and dW = Rᵀ·X are single GEMMs of exact inputs, so every
//! element is held to that bound, computed from |R|·|W| and |R|ᵀ·|X|.
//!
//! Attention chains GEMMs (scores → softmax → p·v; dp → ds → ds·k), so an element bound would have to follow
//! the softmax; instead the relative Frobenius error is held to 2u·√L for a chain of L rounded GEMM levels
//! (independent zero-mean rounding errors add in quadrature; per level the relative Frobenius error of a
//! GEMM of random inputs is at most √(2/3)·u, see `tests/amx.rs`, so 2u per level leaves a factor ~2.4).
//! The longest chain is L = 3 (dq, dk: scores, dp, ds·k), so 2u·√3 ≈ 1.35e-2.

mod common;

use candle_core::{Tensor, Var};
use common::randn;
use dcpt_kernels::cpu::amx::{self, Backend, Epilogue, PackedA, PackedB};
use dcpt_kernels::cpu::detect;
use dcpt_kernels::ops::{self, Activation, LinearWeight, PackedWeight};
use dcpt_kernels::Precision;

const U: f64 = 1.0 / 256.0;

fn amx_or_skip(test: &str) -> bool {
    if detect::available() {
        return true;
    }
    eprintln!(
        "{test}: skipped, the bf16 GEMMs cannot run here ({})",
        detect::unavailable_reason().unwrap_or("unknown")
    );
    false
}

fn var(shape: &[usize], seed: u64) -> Var {
    Var::from_tensor(&randn(shape, seed)).unwrap()
}

fn values(t: &Tensor) -> Vec<f64> {
    t.flatten_all()
        .unwrap()
        .to_dtype(candle_core::DType::F64)
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// Every element of `ours` within (2u + u² + 2·K·2⁻²⁴)·S of `theirs`, S the matching element of `sums`
/// (Σ|a|·|b|), plus 1e-30 so that exact zeros compare. Prints the worst ratio to the bound.
fn within_gemm_bound(name: &str, ours: &Tensor, theirs: &Tensor, sums: &Tensor, k: usize) {
    let (a, b, s) = (values(ours), values(theirs), values(sums));
    assert_eq!(a.len(), b.len(), "{name}: sizes");
    let factor = 2.0 * U + U * U + 2.0 * k as f64 / 16_777_216.0;
    let mut worst: f64 = 0.0;
    let (mut err2, mut ref2) = (0.0, 0.0);
    for i in 0..a.len() {
        let bound = factor * s[i] + 1e-30;
        let diff = (a[i] - b[i]).abs();
        worst = worst.max(diff / bound);
        err2 += diff * diff;
        ref2 += b[i] * b[i];
        assert!(
            diff <= bound,
            "{name}: element {i}: bf16 {} vs f32 {} (diff {diff:.3e} > bound {bound:.3e})",
            a[i],
            b[i]
        );
    }
    let frobenius = (err2 / ref2.max(1e-300)).sqrt();
    eprintln!("{name}: worst diff / bound {worst:.3}, relative Frobenius error {frobenius:.3e}");
    // f32 would agree to ~1e-7: an error this small means the bf16 kernels did not run.
    assert!(
        frobenius > 1e-4,
        "{name}: {frobenius:.3e}, as if computed in f32"
    );
}

fn relative_frobenius(ours: &Tensor, theirs: &Tensor) -> f64 {
    let (a, b) = (values(ours), values(theirs));
    let err: f64 = a.iter().zip(&b).map(|(x, y)| (x - y) * (x - y)).sum();
    let reference: f64 = b.iter().map(|y| y * y).sum();
    (err / reference).sqrt()
}

/// The gradients of `Σ ys·r` with respect to `vars`, in order.
fn grads(ys: &Tensor, r: &Tensor, vars: &[&Var]) -> Vec<Option<Tensor>> {
    let g = (ys * r).unwrap().sum_all().unwrap().backward().unwrap();
    vars.iter().map(|v| g.get(v).cloned()).collect()
}

#[test]
fn trained_linear_in_bf16_is_within_the_rounding_bound() {
    if !amx_or_skip("trained_linear_in_bf16_is_within_the_rounding_bound") {
        return;
    }
    // Odd sizes: partial tiles on every axis, and M spread over two leading dimensions.
    let (m0, m1, k, n) = (3, 37, 70, 45);
    let (x, w, b) = (var(&[m0, m1, k], 1), var(&[n, k], 2), var(&[n], 3));
    let ours = ops::linear(
        &x,
        LinearWeight::Repacked(&w, Backend::Bf16),
        &b,
        Activation::None,
    )
    .unwrap();
    let theirs = ops::linear(&x, LinearWeight::Stored(&w), &b, Activation::None).unwrap();
    let (xa, wa, r) = (x.abs().unwrap(), w.abs().unwrap(), randn(&[m0, m1, n], 9));
    let ra = r.abs().unwrap();
    let fwd_sums = xa.broadcast_matmul(&wa.t().unwrap()).unwrap();
    within_gemm_bound(
        "linear forward",
        &(&ours - b.as_tensor().broadcast_as(ours.shape()).unwrap()).unwrap(),
        &(&theirs - b.as_tensor().broadcast_as(theirs.shape()).unwrap()).unwrap(),
        &fwd_sums,
        k,
    );
    let g_bf16 = grads(&ours, &r, &[&x, &w, &b]);
    let g_f32 = grads(&theirs, &r, &[&x, &w, &b]);
    let [gx, gw, gb] = [0, 1, 2].map(|i| g_bf16[i].clone().expect("bf16 gradient"));
    let [rx, rw, rb] = [0, 1, 2].map(|i| g_f32[i].clone().expect("f32 gradient"));
    // dX = R·W: S = |R|·|W|; dW = Rᵀ·X: S = |R|ᵀ·|X| over all m0·m1 rows.
    within_gemm_bound("linear dX", &gx, &rx, &ra.broadcast_matmul(&wa).unwrap(), n);
    let (ra2, xa2) = (
        ra.reshape((m0 * m1, n)).unwrap(),
        xa.reshape((m0 * m1, k)).unwrap(),
    );
    within_gemm_bound(
        "linear dW",
        &gw,
        &rw,
        &ra2.t().unwrap().matmul(&xa2).unwrap(),
        m0 * m1,
    );
    // db is an f32 column sum in both.
    let db = (gb - rb).unwrap().abs().unwrap().max_all().unwrap();
    assert!(db.to_scalar::<f32>().unwrap() <= 1e-4, "db differs: {db}");
}

#[test]
fn frozen_linear_in_bf16_passes_gradients_to_its_input_only() {
    if !amx_or_skip("frozen_linear_in_bf16_passes_gradients_to_its_input_only") {
        return;
    }
    let (m, k, n) = (50, 96, 40);
    let x = var(&[m, k], 4);
    let (w, b) = (randn(&[n, k], 5), randn(&[n], 6));
    let packed = PackedWeight::new(Backend::Bf16, &w).unwrap();
    let ours = ops::linear(&x, LinearWeight::Packed(&packed), &b, Activation::Gelu).unwrap();
    let theirs = ops::linear(&x, LinearWeight::Stored(&w), &b, Activation::Gelu).unwrap();
    // GELU is 1-Lipschitz within a factor 1.13, so the forward stays within 1.13× the pre-activation bound.
    let sums = (x
        .abs()
        .unwrap()
        .matmul(&w.abs().unwrap().t().unwrap())
        .unwrap()
        * 1.13)
        .unwrap();
    within_gemm_bound("frozen linear+gelu forward", &ours, &theirs, &sums, k);
    // Linear alone, so that the bound for dX is exact: dX = R·W.
    let r = randn(&[m, n], 7);
    let ours = ops::linear(&x, LinearWeight::Packed(&packed), &b, Activation::None).unwrap();
    let theirs = ops::linear(&x, LinearWeight::Stored(&w), &b, Activation::None).unwrap();
    let gx = grads(&ours, &r, &[&x])[0].clone().expect("input gradient");
    let rx = grads(&theirs, &r, &[&x])[0]
        .clone()
        .expect("input gradient");
    let sums = r.abs().unwrap().matmul(&w.abs().unwrap()).unwrap();
    within_gemm_bound("frozen linear dX", &gx, &rx, &sums, n);
    // The packed transpose is made once and reused.
    let again = packed.transposed().unwrap();
    assert!(std::sync::Arc::ptr_eq(
        &again,
        &packed.transposed().unwrap()
    ));
}

#[test]
fn trained_weight_is_repacked_after_an_update() {
    if !amx_or_skip("trained_weight_is_repacked_after_an_update") {
        return;
    }
    // An optimiser step writes the Var in place; the next bf16 forward must see the new values.
    let (x, w, b) = (randn(&[20, 32], 1), var(&[16, 32], 2), randn(&[16], 3));
    let before = ops::linear(
        &x,
        LinearWeight::Repacked(&w, Backend::Bf16),
        &b,
        Activation::None,
    )
    .unwrap();
    w.set(&(w.as_tensor() * 2.0).unwrap()).unwrap();
    let after = ops::linear(
        &x,
        LinearWeight::Repacked(&w, Backend::Bf16),
        &b,
        Activation::None,
    )
    .unwrap();
    // Doubling is exact in bf16, so the product part doubles exactly.
    let expect = ((&before - b.broadcast_as(before.shape()).unwrap()).unwrap() * 2.0)
        .unwrap()
        .broadcast_add(&b)
        .unwrap();
    let diff = (after - expect)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(diff <= 1e-5, "stale weight used after an update: {diff}");
}

fn attention_case(b: usize, n: usize, heads: usize, hd: usize, seed: u64) {
    let d = heads * hd;
    let qkv = Var::from_tensor(&(randn(&[b, n, 3 * d], seed) * 1.5).unwrap()).unwrap();
    let scale = (hd as f32).powf(-0.5);
    let ours = ops::attention_with(&qkv, heads, scale, Precision::Bf16).unwrap();
    let theirs = ops::attention_with(&qkv, heads, scale, Precision::Fp32).unwrap();
    let r = randn(&[b, n, d], seed + 1);
    let g = grads(&ours, &r, &[&qkv])[0].clone().expect("bf16 gradient");
    let rg = grads(&theirs, &r, &[&qkv])[0]
        .clone()
        .expect("f32 gradient");
    let bound = 2.0 * U * 3f64.sqrt();
    let fwd = relative_frobenius(&ours, &theirs);
    let mut parts = Vec::new();
    for (i, name) in ["dq", "dk", "dv"].iter().enumerate() {
        let ours = g.narrow(2, i * d, d).unwrap();
        let theirs = rg.narrow(2, i * d, d).unwrap();
        parts.push((*name, relative_frobenius(&ours, &theirs)));
    }
    eprintln!(
        "attention {b}×{n} tokens, {heads} heads × {hd}: relative Frobenius error forward {fwd:.3e}, {}; bound \
         {bound:.3e}",
        parts
            .iter()
            .map(|(n, e)| format!("{n} {e:.3e}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    assert!(fwd <= bound, "attention forward: {fwd:.3e} > {bound:.3e}");
    assert!(
        fwd > 1e-4,
        "attention forward {fwd:.3e}: as if computed in f32"
    );
    for (name, e) in parts {
        assert!(e <= bound, "attention {name}: {e:.3e} > {bound:.3e}");
        assert!(e > 1e-4, "attention {name} {e:.3e}: as if computed in f32");
    }
}

#[test]
fn attention_in_bf16_is_within_the_rounding_bound() {
    if !amx_or_skip("attention_in_bf16_is_within_the_rounding_bound") {
        return;
    }
    // Partial tiles (70 tokens, head width 24), and the paper's shape (320 tokens, head width 64).
    attention_case(2, 70, 3, 24, 11);
    attention_case(1, 320, 2, 64, 13);
}

/// The transposed packers multiply exactly what the row packers multiply after an explicit f32 transpose.
#[test]
fn transposed_packers_match_explicit_transposes() {
    let (m, n, k) = (37, 45, 70);
    let a = common::randn(&[m, k], 21);
    let w = common::randn(&[n, k], 22);
    let a_v: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
    let w_v: Vec<f32> = w.flatten_all().unwrap().to_vec1().unwrap();
    let at = dcpt_kernels::cpu::transpose(&a_v, m, k);
    let wt = dcpt_kernels::cpu::transpose(&w_v, n, k);
    let mut backends = vec![Backend::Fp32];
    if amx_or_skip("transposed_packers_match_explicit_transposes (AMX half)") {
        backends.push(Backend::Bf16);
    }
    for backend in backends {
        let reference = {
            let pa = PackedA::from_f32(backend, m, k, &a_v, k).unwrap();
            let pb = PackedB::new(backend, n, k, &w_v).unwrap();
            let mut c = vec![0f32; m * n];
            amx::gemm_packed(&pa, &pb, &mut c, n, Epilogue::None).unwrap();
            c
        };
        let pa = PackedA::from_transposed(backend, m, k, &at, m).unwrap();
        let pb = PackedB::from_transposed(backend, n, k, &wt, n).unwrap();
        let mut c = vec![0f32; m * n];
        amx::gemm_packed(&pa, &pb, &mut c, n, Epilogue::None).unwrap();
        assert_eq!(c, reference, "{backend:?}: transposed packers");
        // Rows at a stride: the same matrix inside a wider buffer.
        let ld = k + 5;
        let mut wide = vec![f32::NAN; n * ld];
        for j in 0..n {
            wide[j * ld..j * ld + k].copy_from_slice(&w_v[j * k..(j + 1) * k]);
        }
        let pb = PackedB::from_rows(backend, n, k, &wide, ld).unwrap();
        let pa = PackedA::from_rows(backend, m, k, &a_v, k).unwrap();
        amx::gemm_packed(&pa, &pb, &mut c, n, Epilogue::None).unwrap();
        assert_eq!(c, reference, "{backend:?}: strided rows");
    }
}

/// Without AMX the bf16 training ops are refused with the reason, never silently run in another format:
/// the choice of format is `PrecisionRequest::resolve`'s, before a model is built.
#[test]
fn bf16_training_kernels_refuse_to_run_without_amx() {
    if detect::available() {
        // The refusal path is the `Backend::check` of every AMX entry point; where AMX runs, check the
        // resolution that keeps training off it instead.
        let forced = dcpt_kernels::Machine {
            bf16: Err("forced: no AMX"),
            tier: detect::isa(),
        };
        let training = dcpt_kernels::Workload::Training;
        let auto = dcpt_kernels::PrecisionRequest::Auto
            .resolve(training, dcpt_kernels::Kernels::Fused, forced)
            .unwrap();
        assert_eq!(auto, Precision::Fp32);
        let err = dcpt_kernels::PrecisionRequest::Bf16
            .resolve(training, dcpt_kernels::Kernels::Fused, forced)
            .unwrap_err();
        assert!(err.to_string().contains("forced: no AMX"), "{err}");
        return;
    }
    let x = var(&[4, 8], 1);
    let (w, b) = (var(&[3, 8], 2), var(&[3], 3));
    let err = ops::linear(
        &x,
        LinearWeight::Repacked(&w, Backend::Bf16),
        &b,
        Activation::None,
    )
    .unwrap_err();
    assert!(err.to_string().contains("AMX"), "{err}");
}
