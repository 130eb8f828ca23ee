//! The AMX bf16 GEMM (and its fp32 fallback) against f64 references.
//!
//! Tolerances. bf16 keeps 8 significant bits, so rounding an input costs a relative error |δ| ≤ u = 2⁻⁸.
//! A product of two rounded inputs is exact in f32, so each term of C = Σ a·w is off by at most
//! (2u + u²)·|a·w|, and f32 accumulation of K terms adds at most about K·2⁻²⁴·Σ|a·w|. That gives a bound
//! per element in terms of S = Σ|a·w|, which every element must meet. In aggregate, rounding errors are
//! zero-mean with E[δ²] ≤ u²/3 per input (uniform absolute error over half an ulp, worst at the bottom of a
//! binade), so for independent random inputs the relative Frobenius error is at most √(2/3)·u ≈ 3.2e-3
//! (uniformly distributed inputs give about √(1/3)·u ≈ 2.3e-3).
//!
//! Tests that need AMX print why they skip on CPUs without it; the fp32 ones run everywhere.

use dcpt_kernels::cpu::amx::{self, AmxError, Backend, Epilogue, PackedA, PackedB};
use dcpt_kernels::cpu::bf16::{bf16_bits, bf16_to_f32, to_bf16};
use dcpt_kernels::cpu::detect;
use dcpt_kernels::{Kernels, Precision, PrecisionRequest, Workload};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

const U_BF16: f64 = 1.0 / 256.0;
const U_F32: f64 = 1.0 / 16_777_216.0;

fn amx_or_skip(test: &str) -> bool {
    if detect::available() {
        return true;
    }
    println!(
        "{test}: skipped, the bf16 GEMMs cannot run here ({})",
        detect::unavailable_reason().unwrap_or("unknown")
    );
    false
}

fn uniform(rng: &mut ChaCha8Rng, len: usize, scale: f32) -> Vec<f32> {
    (0..len).map(|_| rng.random_range(-scale..scale)).collect()
}

/// One problem: A (M × K at stride lda), W (N × K), bias, residual (M × N at stride ld_res).
struct Problem {
    m: usize,
    n: usize,
    k: usize,
    lda: usize,
    a: Vec<f32>,
    w: Vec<f32>,
    bias: Vec<f32>,
    ld_res: usize,
    residual: Vec<f32>,
}

impl Problem {
    fn random(m: usize, n: usize, k: usize, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (lda, ld_res) = (k + 3, n + 5);
        Problem {
            m,
            n,
            k,
            lda,
            a: uniform(&mut rng, m * lda, 1.0),
            w: uniform(&mut rng, n * k, 1.0 / (k as f32).sqrt()),
            bias: uniform(&mut rng, n, 0.5),
            ld_res,
            residual: uniform(&mut rng, m * ld_res, 1.0),
        }
    }

    fn epilogue(&self, kind: Kind) -> Epilogue<'_> {
        match kind {
            Kind::None => Epilogue::None,
            Kind::Bias => Epilogue::Bias(&self.bias),
            Kind::BiasGelu => Epilogue::BiasGelu(&self.bias),
            Kind::BiasResidual => Epilogue::BiasResidual {
                bias: &self.bias,
                residual: &self.residual,
                ld: self.ld_res,
            },
        }
    }

    /// (A·Wᵀ in f64, Σ|a·w|), M × N row-major.
    fn reference(&self) -> (Vec<f64>, Vec<f64>) {
        let (n, k) = (self.n, self.k);
        let rows: Vec<(Vec<f64>, Vec<f64>)> = (0..self.m)
            .into_par_iter()
            .map(|i| {
                let a = &self.a[i * self.lda..i * self.lda + k];
                let mut dot = vec![0f64; n];
                let mut abs = vec![0f64; n];
                for j in 0..n {
                    let w = &self.w[j * k..(j + 1) * k];
                    let (mut s, mut t) = (0f64, 0f64);
                    for (&x, &y) in a.iter().zip(w) {
                        let p = x as f64 * y as f64;
                        s += p;
                        t += p.abs();
                    }
                    dot[j] = s;
                    abs[j] = t;
                }
                (dot, abs)
            })
            .collect();
        let (dot, abs): (Vec<_>, Vec<_>) = rows.into_iter().unzip();
        (dot.concat(), abs.concat())
    }

    /// The epilogue applied to the f64 product.
    fn finish(&self, kind: Kind, i: usize, j: usize, x: f64) -> f64 {
        let b = self.bias[j] as f64;
        match kind {
            Kind::None => x,
            Kind::Bias => x + b,
            Kind::BiasGelu => gelu_f64(x + b),
            Kind::BiasResidual => x + b + self.residual[i * self.ld_res + j] as f64,
        }
    }

    /// C (M × N at stride n + 2), its padding filled with a sentinel the GEMM must leave alone.
    fn run(&self, weights: &PackedB, kind: Kind) -> Vec<f32> {
        let ldc = self.n + 2;
        let mut c = vec![SENTINEL; self.m * ldc];
        amx::gemm(
            self.m,
            &self.a,
            self.lda,
            weights,
            &mut c,
            ldc,
            self.epilogue(kind),
        )
        .unwrap();
        for (i, row) in c.chunks_exact(ldc).enumerate() {
            assert!(
                row[self.n..].iter().all(|&v| v == SENTINEL),
                "row {i}: gemm wrote past column {}",
                self.n
            );
        }
        c
    }

    /// Checks C against the reference with the per-element bound for a backend whose inputs carry relative
    /// error `u_in`; returns the relative Frobenius error.
    fn check(&self, c: &[f32], kind: Kind, reference: &(Vec<f64>, Vec<f64>), u_in: f64) -> f64 {
        let ldc = self.n + 2;
        let (dot, abs) = reference;
        let factor = 2.0 * u_in + u_in * u_in + (self.k as f64 + 4.0) * U_F32;
        let (mut err2, mut ref2) = (0f64, 0f64);
        for i in 0..self.m {
            for j in 0..self.n {
                let x = dot[i * self.n + j];
                let expect = self.finish(kind, i, j, x);
                let got = c[i * ldc + j] as f64;
                // GELU's slope is below 1.13; the f32 epilogue adds a few roundings and GELU's own 2e-6.
                let slope = if kind == Kind::BiasGelu { 1.13 } else { 1.0 };
                let tol = slope * factor * abs[i * self.n + j]
                    + 4.0 * U_F32 * (expect.abs() + x.abs() + 1.0)
                    + if kind == Kind::BiasGelu {
                        2e-6 * (1.0 + expect.abs())
                    } else {
                        0.0
                    };
                assert!(
                    (got - expect).abs() <= tol,
                    "{}×{}×{} {kind:?}: C[{i}][{j}] = {got}, expected {expect} ± {tol}",
                    self.m,
                    self.n,
                    self.k
                );
                err2 += (got - expect).powi(2);
                ref2 += expect * expect;
            }
        }
        (err2 / ref2.max(f64::MIN_POSITIVE)).sqrt()
    }
}

const SENTINEL: f32 = -7.25;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    None,
    Bias,
    BiasGelu,
    BiasResidual,
}

/// GELU `x·Φ(x)` with erf by composite Simpson quadrature of e^{−t²} (error far below 1e-9 here).
fn gelu_f64(x: f64) -> f64 {
    let z = x / std::f64::consts::SQRT_2;
    let steps = 400;
    let h = z / steps as f64;
    let f = |t: f64| (-t * t).exp();
    let mut sum = f(0.0) + f(z);
    for s in 1..steps {
        sum += f(s as f64 * h) * if s % 2 == 1 { 4.0 } else { 2.0 };
    }
    let erf = sum * h / 3.0 * 2.0 / std::f64::consts::PI.sqrt();
    0.5 * x * (1.0 + erf)
}

/// The block linears of ViT-B at 320 tokens (qkv, fc1, fc2, proj).
const PAPER_SHAPES: [(usize, usize, usize); 4] = [
    (320, 2304, 768),
    (320, 3072, 768),
    (320, 768, 3072),
    (320, 768, 768),
];

/// Edge rows, columns and depths: M not a multiple of 16 or 32, N not of 16 or 32, K not of 32, tiny K.
const AWKWARD_SHAPES: [(usize, usize, usize); 10] = [
    (1, 768, 768),
    (17, 40, 48),
    (17, 2304, 768),
    (320, 40, 8),
    (5, 3, 7),
    (33, 47, 97),
    (64, 64, 64),
    (300, 200, 72),
    (1, 1, 1),
    (48, 16, 33),
];

#[test]
fn amx_matches_f64_on_paper_and_awkward_shapes() {
    if !amx_or_skip("amx_matches_f64_on_paper_and_awkward_shapes") {
        return;
    }
    for (idx, &(m, n, k)) in PAPER_SHAPES.iter().chain(&AWKWARD_SHAPES).enumerate() {
        let p = Problem::random(m, n, k, idx as u64);
        let reference = p.reference();
        let w = PackedB::new(Backend::Bf16, n, k, &p.w).unwrap();
        let c = p.run(&w, Kind::None);
        let frob = p.check(&c, Kind::None, &reference, U_BF16);
        println!("amx bf16 {m}×{n}×{k}: relative Frobenius error {frob:.3e}");
        // The aggregate bound holds in expectation; small problems are too few samples to average.
        if m * n >= 4096 {
            assert!(
                frob <= (2.0f64 / 3.0).sqrt() * U_BF16,
                "{m}×{n}×{k}: relative Frobenius error {frob:.3e} above √(2/3)·2⁻⁸"
            );
        }
    }
}

#[test]
fn fp32_fallback_matches_f64() {
    let shapes = [(320, 768, 3072)].iter().chain(&AWKWARD_SHAPES);
    for (idx, &(m, n, k)) in shapes.enumerate() {
        let p = Problem::random(m, n, k, 100 + idx as u64);
        let reference = p.reference();
        let w = PackedB::new(Backend::Fp32, n, k, &p.w).unwrap();
        let c = p.run(&w, Kind::None);
        let frob = p.check(&c, Kind::None, &reference, U_F32);
        println!("fp32 {m}×{n}×{k}: relative Frobenius error {frob:.3e}");
    }
}

#[test]
fn every_epilogue_on_both_backends() {
    let backends: Vec<Backend> = if detect::available() {
        vec![Backend::Bf16, Backend::Fp32]
    } else {
        amx_or_skip("every_epilogue_on_both_backends (AMX part)");
        vec![Backend::Fp32]
    };
    for &(m, n, k) in &[(37, 80, 96), (320, 50, 768), (1, 17, 8)] {
        let p = Problem::random(m, n, k, (m * n * k) as u64);
        let reference = p.reference();
        for &backend in &backends {
            let w = PackedB::new(backend, n, k, &p.w).unwrap();
            let u_in = if backend == Backend::Bf16 {
                U_BF16
            } else {
                U_F32
            };
            for kind in [Kind::None, Kind::Bias, Kind::BiasGelu, Kind::BiasResidual] {
                let c = p.run(&w, kind);
                let frob = p.check(&c, kind, &reference, u_in);
                println!(
                    "{} {m}×{n}×{k} {kind:?}: relative Frobenius error {frob:.3e}",
                    backend.name()
                );
            }
        }
    }
}

/// Inputs that bf16 holds exactly (small integers and quarters) make every product and partial sum exact in
/// f32, so the AMX result must equal the f64 one bit for bit: any layout or edge mistake shows.
#[test]
fn amx_is_exact_on_bf16_representable_inputs() {
    if !amx_or_skip("amx_is_exact_on_bf16_representable_inputs") {
        return;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for &(m, n, k) in AWKWARD_SHAPES
        .iter()
        .chain(&[(320, 768, 3072), (31, 33, 65)])
    {
        let a: Vec<f32> = (0..m * k)
            .map(|_| rng.random_range(-3i32..=3) as f32)
            .collect();
        let w: Vec<f32> = (0..n * k)
            .map(|_| rng.random_range(-3i32..=3) as f32 * 0.25)
            .collect();
        let packed = PackedB::new(Backend::Bf16, n, k, &w).unwrap();
        let mut c = vec![0f32; m * n];
        amx::gemm(m, &a, k, &packed, &mut c, n, Epilogue::None).unwrap();
        for i in 0..m {
            for j in 0..n {
                let expect: f64 = (0..k)
                    .map(|p| a[i * k + p] as f64 * w[j * k + p] as f64)
                    .sum();
                assert_eq!(c[i * n + j] as f64, expect, "{m}×{n}×{k}: C[{i}][{j}]");
            }
        }
    }
}

/// Blocks are independent, so splitting the work over threads (by columns, or by rows when there are few
/// column blocks) must give the single-threaded result bit for bit.
#[test]
fn threaded_amx_equals_single_threaded() {
    if !amx_or_skip("threaded_amx_equals_single_threaded") {
        return;
    }
    for &(m, n, k) in &[(320, 3072, 768), (4096, 32, 64), (2000, 24, 200)] {
        let p = Problem::random(m, n, k, 3);
        let w = PackedB::new(Backend::Bf16, n, k, &p.w).unwrap();
        let run_on = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| p.run(&w, Kind::BiasGelu))
        };
        let (one, three) = (run_on(1), run_on(3));
        assert!(
            one.iter()
                .zip(&three)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{m}×{n}×{k}: threaded result differs"
        );
    }
}

/// A GEMM writing its output as the next GEMM's packed input gives the bf16 rounding of what it would have
/// written as f32 (the fp32 backend: the f32 values themselves), with zero padding the next GEMM relies on.
#[test]
fn gemm_into_packed_input_equals_rounded_f32_output() {
    let mut backends = vec![Backend::Fp32];
    if amx_or_skip("gemm_into_packed_input_equals_rounded_f32_output (AMX part)") {
        backends.push(Backend::Bf16);
    }
    for backend in backends {
        for &(m, n, k) in &[(37, 50, 96), (320, 3072, 768), (16, 32, 32)] {
            let p = Problem::random(m, n, k, 11);
            let w = PackedB::new(backend, n, k, &p.w).unwrap();
            let c = p.run(&w, Kind::BiasGelu);
            let a = PackedA::from_f32(backend, m, k, &p.a, p.lda).unwrap();
            let mut out = PackedA::new(backend, m, n).unwrap();
            amx::gemm_packed_into(&a, &w, &mut out, p.epilogue(Kind::BiasGelu)).unwrap();
            for i in 0..m {
                let row = out.row(i).unwrap();
                for (j, &v) in row.iter().enumerate() {
                    let f = c[i * (n + 2) + j];
                    let expect = match backend {
                        Backend::Bf16 => bf16_to_f32(bf16_bits(f)),
                        Backend::Fp32 => f,
                    };
                    assert_eq!(v.to_bits(), expect.to_bits(), "{m}×{n}×{k} row {i} col {j}");
                }
            }
            // The packed output feeds the next GEMM like any packed input: same result as its rows in f32.
            let w2 = PackedB::new(
                backend,
                8,
                n,
                &uniform(&mut ChaCha8Rng::seed_from_u64(5), 8 * n, 0.2),
            )
            .unwrap();
            let mut chained = vec![0f32; m * 8];
            amx::gemm_packed(&out, &w2, &mut chained, 8, Epilogue::None).unwrap();
            let rows: Vec<f32> = (0..m).flat_map(|i| out.row(i).unwrap()).collect();
            let mut direct = vec![0f32; m * 8];
            amx::gemm(m, &rows, n, &w2, &mut direct, 8, Epilogue::None).unwrap();
            assert_eq!(
                chained, direct,
                "{m}×{n}×{k}: chained GEMM on packed output"
            );
        }
    }
}

/// Rows written by producers (one at a time, or by 16-row blocks in parallel) pack exactly as `from_f32`.
#[test]
fn packed_a_rows_written_by_producers_match_from_f32() {
    let mut backends = vec![Backend::Fp32];
    if amx_or_skip("packed_a_rows_written_by_producers_match_from_f32 (AMX part)") {
        backends.push(Backend::Bf16);
    }
    let (m, k) = (45, 70);
    let a = uniform(&mut ChaCha8Rng::seed_from_u64(9), m * k, 2.0);
    for backend in backends {
        let whole = PackedA::from_f32(backend, m, k, &a, k).unwrap();
        let mut by_row = PackedA::new(backend, m, k).unwrap();
        for i in 0..m {
            by_row.write_row(i, &a[i * k..(i + 1) * k]).unwrap();
        }
        let mut by_block = PackedA::new(backend, m, k).unwrap();
        by_block
            .row_blocks_mut()
            .into_par_iter()
            .for_each(|mut block| {
                for i in block.rows() {
                    block.write_row(i, &a[i * k..(i + 1) * k]).unwrap();
                }
            });
        for i in 0..m {
            let expect: Vec<f32> = a[i * k..(i + 1) * k]
                .iter()
                .map(|&v| match backend {
                    Backend::Bf16 => bf16_to_f32(bf16_bits(v)),
                    Backend::Fp32 => v,
                })
                .collect();
            assert_eq!(whole.row(i).unwrap(), expect, "{backend:?} row {i}");
            assert_eq!(by_row.row(i).unwrap(), expect, "{backend:?} row {i}");
            assert_eq!(by_block.row(i).unwrap(), expect, "{backend:?} row {i}");
        }
        // Repacking a smaller matrix into the same buffer leaves no trace of the larger one.
        let mut reused = PackedA::from_f32(backend, m, k, &a, k).unwrap();
        reused.repack(3, 5, &a, k).unwrap();
        let fresh = PackedA::from_f32(backend, 3, 5, &a, k).unwrap();
        for i in 0..3 {
            assert_eq!(reused.row(i).unwrap(), fresh.row(i).unwrap());
        }
    }
}

#[test]
fn bf16_conversion_rounds_to_nearest_even() {
    // Halfway between 1 and 1 + 2⁻⁷ goes to the even 1; halfway above 1 + 2⁻⁷ goes up to 1 + 2⁻⁶.
    assert_eq!(bf16_bits(1.0 + 1.0 / 256.0), 0x3f80);
    assert_eq!(bf16_bits(1.0 + 3.0 / 256.0), 0x3f82);
    assert_eq!(bf16_bits(-(1.0 + 3.0 / 256.0)), 0xbf82);
    assert_eq!(bf16_bits(f32::MAX), 0x7f80, "rounds up to infinity");
    assert_eq!(bf16_bits(f32::INFINITY), 0x7f80);
    assert_eq!(bf16_bits(f32::from_bits(1)), 0, "subnormals flush to zero");
    assert_eq!(bf16_bits(-f32::from_bits(1)), 0x8000);
    assert!(bf16_to_f32(bf16_bits(f32::from_bits(0x7f80_0001))).is_nan());
    assert!(bf16_to_f32(bf16_bits(f32::NAN)).is_nan());
    // Normal finite values round as the `half` crate does.
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for _ in 0..100_000 {
        let v = f32::from_bits(rng.random::<u32>());
        if v.is_normal() && v.abs() < 3.0e38 {
            assert_eq!(bf16_bits(v), half::bf16::from_f32(v).to_bits(), "{v:e}");
        }
    }
}

/// The vector converter (AVX-512 BF16 where the CPU has it) and the scalar one agree on every kind of value,
/// including the remainder after whole 32-value chunks.
#[test]
fn bf16_slice_conversion_matches_scalar() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut src: Vec<f32> = (0..4099)
        .map(|_| f32::from_bits(rng.random::<u32>()))
        .collect();
    src[..8].copy_from_slice(&[
        f32::NAN,
        f32::INFINITY,
        -0.0,
        f32::from_bits(3),
        f32::MAX,
        1.0 + 1.0 / 256.0,
        f32::MIN_POSITIVE,
        -f32::from_bits(0x007f_ffff),
    ]);
    let mut dst = vec![0u16; src.len()];
    to_bf16(&src, &mut dst);
    for (&s, &d) in src.iter().zip(&dst) {
        assert_eq!(d, bf16_bits(s), "{s:e} ({:#x})", s.to_bits());
    }
}

#[test]
fn backend_resolves_to_fp32_where_amx_is_absent_or_unwanted() {
    let resolve = |request: PrecisionRequest| {
        request
            .resolve_here(Workload::Inference, Kernels::Fused)
            .unwrap()
            .backend()
    };
    assert_eq!(resolve(PrecisionRequest::Fp32), Backend::Fp32);
    let preferred = resolve(PrecisionRequest::Auto);
    // `auto` takes bf16 on the AMX tiles and int8-bf16 (its non-int8 layers on the bf16 backend) on the
    // AVX-512 BF16 unit; without either it stays on the fp32 backend (int8 or fp32).
    assert_eq!(preferred == Backend::Bf16, detect::bf16_unit().is_ok());
    let auto = PrecisionRequest::Auto
        .resolve_here(Workload::Inference, Kernels::Fused)
        .unwrap();
    match detect::bf16_unit() {
        Ok(detect::Bf16Unit::AmxTiles) => assert_eq!(auto, Precision::Bf16),
        Ok(detect::Bf16Unit::Avx512Bf16) => assert_eq!(auto, Precision::Int8Bf16),
        Err(_) => assert!(matches!(auto, Precision::Int8 | Precision::Fp32), "{auto}"),
    }
    let w = vec![0.5f32; 4 * 8];
    match PackedB::new(Backend::Bf16, 4, 8, &w) {
        Ok(p) => {
            assert!(detect::available());
            assert_eq!(p.backend(), Backend::Bf16);
        }
        Err(e) => {
            assert!(!detect::available());
            assert!(matches!(e, AmxError::Unavailable(_)), "{e}");
            println!("AMX refused as expected: {e}");
        }
    }
}

#[test]
fn bad_shapes_are_errors_that_say_what_was_expected() {
    let backend = PrecisionRequest::Auto
        .resolve_here(Workload::Inference, Kernels::Fused)
        .unwrap()
        .backend();
    let err = PackedB::new(backend, 4, 8, &[0.0; 31])
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("31 values, expected 4 × 8"), "{err}");
    let w = PackedB::new(backend, 4, 8, &[0.1; 32]).unwrap();
    let a = vec![1.0f32; 3 * 8];
    let mut c = vec![0f32; 3 * 4];
    let err = amx::gemm(3, &a, 7, &w, &mut c, 4, Epilogue::None)
        .unwrap_err()
        .to_string();
    assert!(err.contains("gemm: A") && err.contains("stride 7"), "{err}");
    let err = amx::gemm(3, &a, 8, &w, &mut c[..11], 4, Epilogue::None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("gemm: C") && err.contains("11 values"),
        "{err}"
    );
    let err = amx::gemm(3, &a, 8, &w, &mut c, 4, Epilogue::Bias(&[0.0; 3]))
        .unwrap_err()
        .to_string();
    assert!(err.contains("bias has 3 values, expected 4"), "{err}");
    let residual = vec![0f32; 10];
    let ep = Epilogue::BiasResidual {
        bias: &[0.0; 4],
        residual: &residual,
        ld: 4,
    };
    let err = amx::gemm(3, &a, 8, &w, &mut c, 4, ep)
        .unwrap_err()
        .to_string();
    assert!(err.contains("residual"), "{err}");
    let a6 = PackedA::new(backend, 3, 6).unwrap();
    let err = amx::gemm_packed(&a6, &w, &mut c, 4, Epilogue::None)
        .unwrap_err()
        .to_string();
    assert!(err.contains("A is 3 × 6 but the weight is 4 × 8"), "{err}");
    let mut a8 = PackedA::new(backend, 3, 8).unwrap();
    let err = a8.write_row(3, &[0.0; 8]).unwrap_err().to_string();
    assert!(err.contains("row 3"), "{err}");
    if backend == Backend::Bf16 {
        let fp32 = PackedA::new(Backend::Fp32, 3, 8).unwrap();
        let err = amx::gemm_packed(&fp32, &w, &mut c, 4, Epilogue::None)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("packed for fp32 but the weight for bf16"),
            "{err}"
        );
    }
}

/// AMX attention against f64. Per output element the bound follows the error chain: q and k in bf16 put each
/// score off by at most E = (2u + u² + (d+4)·2⁻²⁴)·scale·Σ|q·k| (plus the f32 scaling); a score error of at most
/// E changes each probability by a factor within e^{±2E}; rounding p and v to bf16 adds 2u + u²; so
/// |Δo_c| ≤ ((e^{2E} − 1)(1 + u)² + 2u + u² + (n+4)·2⁻²⁴ + 2e-6)·Σ_j p_j·|v_jc|, where 2e-6 covers the f32
/// softmax's own error.
#[test]
fn amx_attention_matches_f64() {
    if !amx_or_skip("amx_attention_matches_f64") {
        return;
    }
    for &(batch, tokens, heads, hd) in &[
        (1, 320, 2, 64),
        (2, 37, 3, 40),
        (1, 17, 1, 8),
        (1, 33, 2, 96),
    ] {
        let d = heads * hd;
        let mut rng = ChaCha8Rng::seed_from_u64((tokens * hd) as u64);
        let qkv = uniform(&mut rng, batch * tokens * 3 * d, 2.0);
        let scale = 1.0 / (hd as f32).sqrt();
        let mut out = vec![0f32; batch * tokens * d];
        amx::attention(batch, tokens, heads, hd, scale, &qkv, &mut out).unwrap();
        let (mut err2, mut ref2) = (0f64, 0f64);
        for b in 0..batch {
            let at = |i: usize, col: usize| qkv[(b * tokens + i) * 3 * d + col] as f64;
            for h in 0..heads {
                let (qc, kc, vc) = (h * hd, d + h * hd, 2 * d + h * hd);
                for i in 0..tokens {
                    let dot = |j: usize, abs: bool| -> f64 {
                        (0..hd)
                            .map(|c| {
                                let p = at(i, qc + c) * at(j, kc + c);
                                if abs {
                                    p.abs()
                                } else {
                                    p
                                }
                            })
                            .sum::<f64>()
                            * scale as f64
                    };
                    let scores: Vec<f64> = (0..tokens).map(|j| dot(j, false)).collect();
                    let max_abs = (0..tokens).map(|j| dot(j, true)).fold(0f64, f64::max);
                    let top = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let exps: Vec<f64> = scores.iter().map(|s| (s - top).exp()).collect();
                    let total: f64 = exps.iter().sum();
                    let score_err = (2.0 * U_BF16 + U_BF16 * U_BF16 + (hd as f64 + 4.0) * U_F32)
                        * max_abs
                        + 4.0 * U_F32 * scores.iter().fold(0f64, |m, s| m.max(s.abs()));
                    let factor = ((2.0 * score_err).exp() - 1.0) * (1.0 + U_BF16).powi(2)
                        + 2.0 * U_BF16
                        + U_BF16 * U_BF16
                        + (tokens as f64 + 4.0) * U_F32
                        + 2e-6;
                    for c in 0..hd {
                        let (mut expect, mut weight) = (0f64, 0f64);
                        for (j, e) in exps.iter().enumerate() {
                            let p = e / total;
                            expect += p * at(j, vc + c);
                            weight += p * at(j, vc + c).abs();
                        }
                        let got = out[(b * tokens + i) * d + h * hd + c] as f64;
                        let tol = factor * weight + 1e-7;
                        assert!(
                            (got - expect).abs() <= tol,
                            "{batch}×{tokens} tokens, {heads}×{hd}: out[{b}][{i}][head {h}][{c}] = {got}, \
                             expected {expect} ± {tol}"
                        );
                        err2 += (got - expect).powi(2);
                        ref2 += expect * expect;
                    }
                }
            }
        }
        println!(
            "amx attention {batch}×{tokens} tokens, {heads} heads × {hd}: relative Frobenius error {:.3e}",
            (err2 / ref2).sqrt()
        );
    }
    let err = amx::attention(1, 4, 2, 8, 1.0, &[0.0; 10], &mut [0.0; 64])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("need qkv of 192 and out of 64 values, got 10 and 64"),
        "{err}"
    );
}
