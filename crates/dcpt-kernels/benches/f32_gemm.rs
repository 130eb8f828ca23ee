//! The fp32 backend's GEMM on packed weights (`amx::gemm` on a `PackedB` for `Backend::Fp32`: the panel
//! kernel on the AVX2 and AVX-512 tiers, the `gemm` crate on the portable one) against the `gemm` crate on the transposed
//! weight, on the ViT-B block linears (M = 320 tokens) and the DCP and corner-head convolutions as im2row
//! products (M = 256 positions); and those convolutions as the frozen model runs them (`nhwc::Conv`: on the
//! panel tiers each tap's rows read from the padded map, no patch matrix):
//!
//! ```text
//! cargo bench -p dcpt-kernels --bench f32_gemm [-- --runs N]
//! DCPT_CPU=avx2 cargo bench -p dcpt-kernels --bench f32_gemm     # the AVX2 kernel on an AVX-512 machine
//! ```
//!
//! Each line gives GMAC per thread CPU-second on one thread (best of the runs; other work on the machine
//! changes it little) and the wall time on every thread (best of the runs), both with the bias epilogue.

use dcpt_kernels::cpu::amx::{self, Backend, Epilogue, PackedB};
use dcpt_kernels::cpu::detect;
use dcpt_kernels::cpu::gemm::{gemm, Mat, MatMut, Store, Threads};
use rand::{Rng, SeedableRng};

mod common;
use common::{best, thread_cpu_seconds, wall_seconds};

/// (name, M, N, K).
const SHAPES: [(&str, usize, usize, usize); 7] = [
    ("qkv", 320, 2304, 768),
    ("attn.proj", 320, 768, 768),
    ("fc1", 320, 3072, 768),
    ("fc2", 320, 768, 3072),
    ("dcp 3x3 32", 256, 32, 288),
    ("dcp 1x1 out", 256, 768, 32),
    ("head 3x3 256", 256, 128, 2304),
];

/// One attention head's two products on (N, 3·D) qkv rows (N = 320, D = 768, 64 per head), one thread: the
/// `gemm` crate reading the operands in place by strides, as the fp32 attention op runs them, against a
/// panel form that packs each right-hand side per call (k as the "weight" of q·kᵀ, v as the transposed one
/// of p·v). The panel form loses on q·kᵀ (K = 64: the tile goes through memory every 64 multiply-adds) and
/// ties on p·v (AMD EPYC Zen 3), so attention stays on the crate.
fn attention_head(runs: usize) {
    let (n, d, hd) = (320usize, 768usize, 64usize);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let qkv: Vec<f32> = (0..n * 3 * d)
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect();
    let mut p = vec![0f32; n * n];
    let mut o = vec![0f32; n * hd];
    let ld = 3 * d;
    let (q, k, v) = (&qkv[..], &qkv[d..], &qkv[2 * d..]);
    let packed_qk = |p: &mut [f32]| {
        // q copied out contiguous (its rows 3·D apart read 30% slower in the panel kernel).
        let mut rows = vec![0f32; n * hd];
        for (i, row) in rows.chunks_exact_mut(hd).enumerate() {
            row.copy_from_slice(&q[i * ld..i * ld + hd]);
        }
        let keys = PackedB::from_rows(Backend::Fp32, n, hd, k, ld).unwrap();
        amx::gemm(n, &rows, hd, &keys, p, n, Epilogue::None).unwrap();
    };
    let packed_pv = |p: &[f32], o: &mut [f32]| {
        let values = PackedB::from_transposed(Backend::Fp32, hd, n, v, ld).unwrap();
        amx::gemm(n, p, n, &values, o, hd, Epilogue::None).unwrap();
    };
    let crate_qk = |p: &mut [f32]| {
        gemm(
            MatMut::row_major(p, n, n),
            Mat::strided(q, n, hd, ld, 1),
            Mat::strided(k, n, hd, ld, 1).t(),
            1.0,
            Store::Overwrite,
            Threads::One,
        )
    };
    let crate_pv = |p: &[f32], o: &mut [f32]| {
        gemm(
            MatMut::row_major(o, n, hd),
            Mat::row_major(p, n, n),
            Mat::strided(v, n, hd, ld, 1),
            1.0,
            Store::Overwrite,
            Threads::One,
        )
    };
    let macs = (n * n * hd) as f64 / 1e9;
    let t = [
        best(runs, thread_cpu_seconds, || packed_qk(&mut p)),
        best(runs, thread_cpu_seconds, || crate_qk(&mut p)),
        best(runs, thread_cpu_seconds, || packed_pv(&p, &mut o)),
        best(runs, thread_cpu_seconds, || crate_pv(&p, &mut o)),
    ];
    println!(
        "attention head q·kᵀ {n}×{hd}·{hd}×{n}: packed {:5.1} vs crate {:5.1} GMAC/s; p·v {n}×{n}·{n}×{hd}: packed {:5.1} vs crate {:5.1} GMAC/s (one thread)",
        macs / t[0],
        macs / t[1],
        macs / t[2],
        macs / t[3]
    );
}

/// The DCP blocks' and the corner head's 3×3 convolutions on a 16 × 16 map, as the frozen fp32 model runs
/// them (`nhwc::Conv`, bias epilogue): one thread (CPU time) and every thread (wall time).
fn convolutions(runs: usize, one: &rayon::ThreadPool) {
    use dcpt_kernels::cpu::activation::Activation;
    use dcpt_kernels::cpu::nhwc::{Conv, Map};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for (name, c, o) in [
        ("dcp encoder", 64, 32),
        ("dcp decoder", 32, 64),
        ("head first", 768, 512),
        ("head tower", 256, 128),
    ] {
        let (h, w) = (16, 16);
        let x: Vec<f32> = (0..h * w * c)
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect();
        let wt: Vec<f32> = (0..o * c * 9)
            .map(|_| rng.random_range(-0.1f32..0.1))
            .collect();
        let conv = Conv::new(Backend::Fp32, &wt, (o, c, 3, 3), &vec![0.1; o], 1, None).unwrap();
        let mut out = vec![0f32; h * w * o];
        let mut run = || {
            conv.forward(Map::new(&x, (1, h, w, c)), &mut out, Activation::None)
                .unwrap()
        };
        let macs = (h * w * o * c * 9) as f64 / 1e9;
        let t1 = one.install(|| best(runs, thread_cpu_seconds, &mut run));
        let tw = best(runs, wall_seconds, &mut run);
        println!(
            "conv {name:12} 16×16×{c}→{o} 3×3: one thread {:5.1} GMAC/s ({:.3} ms); all threads {:.3} ms",
            macs / t1,
            t1 * 1e3,
            tw * 1e3
        );
    }
}

fn main() {
    let runs = common::runs_arg(10);
    let one = common::one_thread_pool();
    let tier = detect::isa();
    println!(
        "tier {tier}, packed fp32 GEMM: {}; best of {runs}",
        if amx::panels::runs_at(tier) {
            "panel kernel"
        } else {
            "gemm crate"
        }
    );
    one.install(|| attention_head(runs));
    convolutions(runs, &one);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    for (name, m, n, k) in SHAPES {
        let (x, w, wt, bias) = common::linear_operands(&mut rng, (m, n, k));
        let packed = PackedB::new(Backend::Fp32, n, k, &w).unwrap();
        let mut out = vec![0f32; m * n];
        let packed_run =
            |out: &mut [f32]| amx::gemm(m, &x, k, &packed, out, n, Epilogue::Bias(&bias)).unwrap();
        let crate_run = |out: &mut [f32], threads: Threads| {
            for row in out.chunks_exact_mut(n) {
                row.copy_from_slice(&bias);
            }
            gemm(
                MatMut::row_major(out, m, n),
                Mat::row_major(&x, m, k),
                Mat::row_major(&wt, k, n),
                1.0,
                Store::Accumulate,
                threads,
            )
        };
        let macs = (m * n * k) as f64 / 1e9;
        let (p1, c1) = one.install(|| {
            (
                best(runs, thread_cpu_seconds, || packed_run(&mut out)),
                best(runs, thread_cpu_seconds, || {
                    crate_run(&mut out, Threads::One)
                }),
            )
        });
        let pw = best(runs, wall_seconds, || packed_run(&mut out));
        let cw = best(runs, wall_seconds, || crate_run(&mut out, Threads::All));
        println!(
            "{name:13} {m}×{k}·{k}×{n}: one thread packed {:5.1} vs crate {:5.1} GMAC/s; all threads packed {:6.3} vs crate {:6.3} ms ({:.2}×)",
            macs / p1,
            macs / c1,
            pw * 1e3,
            cw * 1e3,
            pw / cw
        );
    }
}
