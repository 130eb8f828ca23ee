//! GFLOP/s of the block linears' GEMMs (M = 320 tokens), AMX bf16 against today's fp32 path (the `gemm`
//! crate as `cpu::gemm` calls it, through the fp32 backend of the same API), on 1 and 2 threads:
//!
//! ```text
//! cargo bench -p dcpt-model --bench amx_gemm [-- [--runs N] [--epilogue none|bias|gelu|residual]
//!                                              [--only gemm|attention]]
//! ```
//!
//! Times include packing A (f32 → bf16 tiles) and the epilogue; the weights are packed once, outside the
//! timing, as a model does when it is built. The two backends run in alternating rounds so that both see the
//! same machine load. Each line gives best and median over the runs. Last, the attention core of one ViT-B
//! block (12 heads × 320 tokens × 64): `amx::attention` against the fp32 `ops::attention`.

use std::time::Instant;

use candle_core::{Device, Tensor};
use dcpt_kernels::cpu::amx::{self, Backend, Epilogue, PackedB};
use dcpt_kernels::cpu::detect;
use dcpt_kernels::ops;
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
    only: Option<String>,
}

fn parse_args() -> Args {
    let mut args = Args {
        runs: 30,
        epilogue: "none".into(),
        only: None,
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
            "--only" => match it.next().as_deref() {
                Some(part @ ("gemm" | "attention")) => args.only = Some(part.into()),
                _ => fail("--only needs gemm or attention"),
            },
            // cargo bench passes --bench to every bench binary.
            "--bench" => {}
            other => fail(&format!(
                "unknown argument `{other}` (expected --runs N, --epilogue none|bias|gelu|residual, --only gemm|attention)"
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

/// Times `amx` and `fp32` in alternating rounds (after 3 warm-up rounds) on a pool of `threads` threads.
fn race(
    threads: usize,
    runs: usize,
    mut amx: impl FnMut() + Send,
    mut fp32: impl FnMut() + Send,
) -> (Vec<f64>, Vec<f64>) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("thread pool");
    pool.install(|| {
        let time = |f: &mut dyn FnMut()| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        };
        for _ in 0..3 {
            time(&mut amx);
            time(&mut fp32);
        }
        let (mut amx_t, mut fp32_t) = (Vec::new(), Vec::new());
        for _ in 0..runs {
            amx_t.push(time(&mut amx));
            fp32_t.push(time(&mut fp32));
        }
        (amx_t, fp32_t)
    })
}

fn report(label: &str, threads: usize, amx_t: Vec<f64>, fp32_t: Vec<f64>, flop: f64) {
    let (ab, am) = stats(amx_t, flop);
    let (fb, fm) = stats(fp32_t, flop);
    println!(
        "{label:>16} {threads:>3} | {ab:>9.1} {am:>9.1} | {fb:>9.1} {fm:>9.1} | {:>7.2} {:>7.2}",
        ab / fb,
        am / fm
    );
}

fn main() {
    let args = parse_args();
    if !detect::available() {
        println!(
            "the bf16 GEMMs cannot run here ({}): nothing to compare",
            detect::unavailable_reason().unwrap_or("unknown")
        );
        return;
    }
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "amx_gemm: bf16 on {}, {} runs per point, epilogue {}, load average {}",
        detect::bf16_unit().map_or("none", |u| u.name()),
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
    let run = |part: &str| args.only.as_deref().is_none_or(|only| only == part);
    for (m, n, k) in SHAPES.into_iter().filter(|_| run("gemm")) {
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
        let amx_w = PackedB::new(Backend::Bf16, n, k, &w).expect("pack bf16");
        let f32_w = PackedB::new(Backend::Fp32, n, k, &w).expect("pack fp32");
        let flop = 2.0 * (m * n * k) as f64;
        for threads in [1, 2] {
            let (mut c_amx, mut c_f32) = (vec![0f32; m * n], vec![0f32; m * n]);
            let (amx_t, f32_t) = race(
                threads,
                args.runs,
                || amx::gemm(m, &a, k, &amx_w, &mut c_amx, n, epilogue).expect("gemm"),
                || amx::gemm(m, &a, k, &f32_w, &mut c_f32, n, epilogue).expect("gemm"),
            );
            report(&format!("{m}×{n}×{k}"), threads, amx_t, f32_t, flop);
        }
    }
    if !run("attention") {
        return;
    }
    let (tokens, heads, head_dim) = (320, 12, 64);
    let d = heads * head_dim;
    let qkv: Vec<f32> = (0..tokens * 3 * d)
        .map(|_| rng.random_range(-2.0..2.0))
        .collect();
    let qkv_tensor = Tensor::from_slice(&qkv, (1, tokens, 3 * d), &Device::Cpu).expect("tensor");
    let scale = 1.0 / (head_dim as f32).sqrt();
    let flop = 4.0 * (tokens * tokens * head_dim * heads) as f64;
    println!("attention, {heads} heads × {tokens} tokens × {head_dim} (fp32: ops::attention):");
    for threads in [1, 2] {
        let mut out = vec![0f32; tokens * d];
        let (amx_t, f32_t) = race(
            threads,
            args.runs,
            || {
                amx::attention(1, tokens, heads, head_dim, scale, &qkv, &mut out)
                    .expect("attention")
            },
            || {
                ops::attention(&qkv_tensor, heads, scale).expect("attention");
            },
        );
        report("attention", threads, amx_t, f32_t, flop);
    }
}
