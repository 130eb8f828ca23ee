//! The int8 GEMM against the f32 one on the ViT-B block linears (M = 320 tokens), on one thread, by thread
//! CPU time (so that other work on the machine changes the numbers little):
//!
//! ```text
//! cargo bench -p dcpt-kernels --bench int8_gemm [-- --runs N]
//! ```
//!
//! Each line gives the GMAC per CPU-second (best of the runs): the int8 GEMM with its bias epilogue (the
//! activations quantised outside the timing; the quantisation is its own line) and the f32 `cpu::gemm` (the
//! `gemm` crate) on the transposed weight, as the f32 model reads it; then the int8 GEMM's wall time on every
//! thread of the pool (best of the runs) and its speed-up over one thread. A MAC is one multiply-add.

use dcpt_kernels::cpu::detect;
use dcpt_kernels::cpu::gemm::{gemm, Mat, MatMut, Store, Threads};
use dcpt_kernels::cpu::int8::{self, PackedI8, QuantizedRows};
use rand::SeedableRng;

mod common;
use common::{best, thread_cpu_seconds, wall_seconds};

/// (M, N, K): qkv, attn.proj, fc1, fc2.
const SHAPES: [(&str, usize, usize, usize); 4] = [
    ("qkv", 320, 2304, 768),
    ("attn.proj", 320, 768, 768),
    ("fc1", 320, 3072, 768),
    ("fc2", 320, 768, 3072),
];

fn main() {
    let runs = common::runs_arg(10);
    let pool = common::one_thread_pool();
    println!(
        "tier {}, int8 kernel {}, one thread, best of {runs}, GMAC per thread CPU-second",
        detect::isa(),
        int8::Int8Kernel::for_tier(detect::isa())
    );
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    for (name, m, n, k) in SHAPES {
        let (x, w, wt, bias) = common::linear_operands(&mut rng, (m, n, k));
        let packed = PackedI8::new(n, k, &w).unwrap();
        let macs = (m * n * k) as f64 / 1e9;
        let (t8, tq, t32) = pool.install(|| {
            let a = QuantizedRows::quantize(&x, m, k);
            let mut out = vec![0f32; m * n];
            let t8 = best(runs, thread_cpu_seconds, || {
                int8::linear(&a, &packed, &mut out, int8::Epilogue::Bias(&bias))
            });
            let tq = best(runs, thread_cpu_seconds, || {
                std::hint::black_box(QuantizedRows::quantize(&x, m, k));
            });
            let t32 = best(runs, thread_cpu_seconds, || {
                gemm(
                    MatMut::row_major(&mut out, m, n),
                    Mat::row_major(&x, m, k),
                    Mat::row_major(&wt, k, n),
                    1.0,
                    Store::Overwrite,
                    Threads::One,
                )
            });
            (t8, tq, t32)
        });
        // Every thread, wall time: how the split of the rows over the pool scales against one thread.
        let a = QuantizedRows::quantize(&x, m, k);
        let mut out = vec![0f32; m * n];
        let tw = best(runs, wall_seconds, || {
            int8::linear(&a, &packed, &mut out, int8::Epilogue::Bias(&bias))
        });
        println!(
            "{name:10} {m}×{k}·{k}×{n}: int8 {:6.1} GMAC/s ({:6.2} ms), quantise {:5.2} ms, f32 {:6.1} GMAC/s ({:6.2} ms): int8 {:.2}× f32; all threads {:6.1} GMAC/s ({:.2}× one)",
            macs / t8,
            t8 * 1e3,
            tq * 1e3,
            macs / t32,
            t32 * 1e3,
            t32 / t8,
            macs / tw,
            t8 / tw
        );
    }
}
