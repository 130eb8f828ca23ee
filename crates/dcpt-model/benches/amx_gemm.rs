//! GFLOP/s of the block linears' GEMMs (M = 320 tokens), AMX bf16 against today's fp32 path (the `gemm`
//! crate as `kernels::sgemm` calls it, through the fp32 backend of the same API), on 1 and 2 threads:
//!
//! ```text
//! cargo bench -p dcpt-model --bench amx_gemm [-- [--runs N] [--epilogue none|bias|gelu|residual]]
//! ```
//!
//! Times include packing A (f32 → bf16 tiles) and the epilogue; the weights are packed once, outside the
//! timing, as a model does when it is built. The two backends run in alternating rounds so that both see the
//! same machine load. Each line gives best and median over the runs.

use std::time::Instant;

use dcpt_model::cpu::amx::{self, Backend, Epilogue, PackedB};
use rand::{Rng, SeedableRng};

/// (M, N, K) of the ViT-B block linears at 320 tokens: qkv, fc1, fc2, proj.
const SHAPES: [(usize, usize, usize); 4] = [
    (320, 2304, 768),
    (320, 3072, 768),
    (320, 768, 3072),
    (320, 768, 768),
];

struct Args {
    runs: usize,
    epilogue: String,
}

fn parse_args() -> Args {
    let mut args = Args {
        runs: 30,
        epilogue: "none".into(),
    };
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--runs" => {
                args.runs = it
                    .next()
                    .and_then(|v| v.parse().ok())
                    .unwrap_or_else(|| fail("--runs needs a positive number"))
            }
            "--epilogue" => {
                args.epilogue = it
                    .next()
                    .unwrap_or_else(|| fail("--epilogue needs a value"))
            }
            // cargo bench passes --bench to every bench binary.
            "--bench" => {}
            other => fail(&format!(
                "unknown argument `{other}` (expected --runs N, --epilogue none|bias|gelu|residual)"
            )),
        }
    }
    if args.runs == 0 {
        fail("--runs needs a positive number");
    }
    args
}

fn fail(msg: &str) -> ! {
    eprintln!("amx_gemm: {msg}");
    std::process::exit(2)
}

fn stats(mut secs: Vec<f64>, flop: f64) -> (f64, f64) {
    secs.sort_by(f64::total_cmp);
    (flop / secs[0] / 1e9, flop / secs[secs.len() / 2] / 1e9)
}

fn main() {
    let args = parse_args();
    if !amx::available() {
        println!(
            "AMX bf16 not available ({}): nothing to compare",
            amx::unavailable_reason().unwrap_or("unknown")
        );
        return;
    }
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "amx_gemm: {} runs per point, epilogue {}, load average {}",
        args.runs,
        args.epilogue,
        load.split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" ")
    );
    println!(
        "{:>16} {:>3} | {:>9} {:>9} | {:>9} {:>9} | {:>7} {:>7}",
        "M×N×K", "thr", "amx best", "amx med", "f32 best", "f32 med", "x best", "x med"
    );
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(14);
    for (m, n, k) in SHAPES {
        let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
        let w: Vec<f32> = (0..n * k).map(|_| rng.random_range(-0.05..0.05)).collect();
        let bias: Vec<f32> = (0..n).map(|_| rng.random_range(-0.1..0.1)).collect();
        let residual: Vec<f32> = (0..m * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let epilogue = match args.epilogue.as_str() {
            "none" => Epilogue::None,
            "bias" => Epilogue::Bias(&bias),
            "gelu" => Epilogue::BiasGelu(&bias),
            "residual" => Epilogue::BiasResidual {
                bias: &bias,
                residual: &residual,
                ld: n,
            },
            other => fail(&format!(
                "unknown epilogue `{other}` (none, bias, gelu, residual)"
            )),
        };
        let amx_w = PackedB::new(Backend::AmxBf16, n, k, &w).expect("pack bf16");
        let f32_w = PackedB::new(Backend::Fp32, n, k, &w).expect("pack fp32");
        let flop = 2.0 * (m * n * k) as f64;
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("thread pool");
            let (amx_t, f32_t) = pool.install(|| {
                let mut c = vec![0f32; m * n];
                let mut time = |b: &PackedB| {
                    let t = Instant::now();
                    amx::gemm(m, &a, k, b, &mut c, n, epilogue).expect("gemm");
                    t.elapsed().as_secs_f64()
                };
                for _ in 0..3 {
                    time(&amx_w);
                    time(&f32_w);
                }
                let (mut amx_t, mut f32_t) = (Vec::new(), Vec::new());
                for _ in 0..args.runs {
                    amx_t.push(time(&amx_w));
                    f32_t.push(time(&f32_w));
                }
                (amx_t, f32_t)
            });
            let (ab, am) = stats(amx_t, flop);
            let (fb, fm) = stats(f32_t, flop);
            println!(
                "{:>16} {threads:>3} | {ab:>9.1} {am:>9.1} | {fb:>9.1} {fm:>9.1} | {:>7.2} {:>7.2}",
                format!("{m}×{n}×{k}"),
                ab / fb,
                am / fm
            );
        }
    }
}
