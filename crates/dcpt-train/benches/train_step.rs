//! Time of one training step of each stage, fp32 against bf16 mixed precision, on the paper's model:
//!
//! ```text
//! cargo bench -p dcpt-train --bench train_step [-- [CONFIG.toml] [--batch B] [--rounds R]
//!                                                [--stage foundation|prompt|both|none] [--parts]
//!                                                [--parts-attention] [--only fp32|bf16]]
//! ```
//!
//! * CONFIG: the model (default `configs/dcpt-vitb-256.toml`, DCPT-B/256), seeded random weights;
//! * one step is what `dcpt train` does per optimiser step at `grad_accum_steps = 1`: forward with stochastic
//!   depth and the loss, backward, gradient clipping, AdamW, BN running statistics;
//! * fp32 and bf16 models are built over the same variables and timed in alternating rounds (after one warm-up
//!   step each), so that both see the same machine load; each prints the median of its forward, backward,
//!   optimiser and whole step, and the bf16 speed-up of each, then the median of the rounds' paired
//!   fp32/bf16 ratios (the summary least moved by other processes' load);
//! * `--parts`: the ViT block's pieces with a gradient flowing (each block linear and attention, forward +
//!   backward), fp32 against bf16 alternating, to see what the speed-up is made of; `--parts-attention`:
//!   only attention;
//! * `--only fp32|bf16`: one precision alone, no comparison (to run under a profiler; `--only fp32` also on CPUs
//!   without bf16 GEMMs, such as AVX2-only ones).
//!
//! Besides wall time, each step's CPU time (all threads of the process) is printed: on a shared machine it
//! does not count the time other processes hold the cores.
//!
//! Candle's element-wise ops run on the calling thread, as in `dcpt` (`CANDLE_NUM_THREADS=1`).

use std::path::PathBuf;
use std::time::Instant;

use candle_core::{Device, Tensor, Var};
use dcpt_kernels::ops::{self as fused, Activation, LinearWeight, PackedWeight};
use dcpt_kernels::Backend;
use dcpt_model::checkpoint::fresh_varmap_model_seeded;
use dcpt_model::{DcptConfig, Kernels, ModelConfig, ModelOptions, Precision, Stage};
use dcpt_train::actor::{apply_running_stats, draw_drop_path, drop_path_rates};
use dcpt_train::optim::{clip_coefficient, AdamW, AdamWConfig};
use dcpt_train::{build_stage_model, Actor, LossWeights, TrainBatch};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// CPU time of this process (all its threads), in seconds: unlike wall time, it does not grow while the
/// shared machine's other processes hold the cores (it still does with their cache and memory traffic).
fn cpu_seconds() -> f64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes the timespec it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut t) };
    t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
}

fn seconds<F: FnOnce() -> R, R>(f: F) -> (f64, R) {
    let t = Instant::now();
    let r = f();
    (t.elapsed().as_secs_f64(), r)
}

struct Args {
    config: PathBuf,
    batch: usize,
    rounds: usize,
    stages: Vec<Stage>,
    parts: bool,
    /// Only attention in `--parts` (for profiling it).
    attention_only: bool,
    /// `--only fp32|bf16`: time one precision alone (for a profiler).
    only: Option<Precision>,
}

fn args() -> Args {
    let mut a = Args {
        config: PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../configs/dcpt-vitb-256.toml"
        )),
        batch: 2,
        rounds: 3,
        stages: vec![Stage::Foundation, Stage::Prompt],
        parts: false,
        attention_only: false,
        only: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(arg) = it.next() {
        let mut value = |name: &str| it.next().unwrap_or_else(|| panic!("{name} needs a value"));
        match arg.as_str() {
            "--batch" => a.batch = value("--batch").parse().expect("--batch N"),
            "--rounds" => a.rounds = value("--rounds").parse().expect("--rounds N"),
            "--stage" => {
                a.stages = match value("--stage").as_str() {
                    "foundation" => vec![Stage::Foundation],
                    "prompt" => vec![Stage::Prompt],
                    "both" => vec![Stage::Foundation, Stage::Prompt],
                    "none" => vec![],
                    other => panic!("--stage foundation|prompt|both, not {other}"),
                }
            }
            "--parts" => a.parts = true,
            "--only" => {
                a.only = Some(match value("--only").as_str() {
                    "fp32" => Precision::Fp32,
                    "bf16" => Precision::Bf16,
                    other => panic!("--only fp32|bf16, not {other}"),
                })
            }
            "--parts-attention" => {
                a.parts = true;
                a.attention_only = true;
            }
            // cargo bench passes --bench to harness=false targets.
            "--bench" => {}
            other if other.starts_with("--") => panic!("unknown option {other}"),
            path => a.config = PathBuf::from(path),
        }
    }
    a
}

/// One model of a stage with its optimiser.
struct Runner {
    name: &'static str,
    actor: Actor,
    optimiser: AdamW,
    /// forward, backward, optimiser (clip, AdamW, BN statistics), whole step: seconds per timed step.
    times: [Vec<f64>; 4],
    /// CPU seconds of each timed step.
    cpu: Vec<f64>,
}

fn uniform(shape: &[usize], rng: &mut ChaCha8Rng, lo: f32, hi: f32) -> Tensor {
    use rand::Rng;
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(lo..hi)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn stage_bench(cfg: &ModelConfig, stage: Stage, a: &Args) {
    let device = Device::Cpu;
    let mut cfg = cfg.clone();
    cfg.prompt.dcp = stage == Stage::Prompt;
    let (varmap, _) = fresh_varmap_model_seeded(&cfg, &device, 7).unwrap();
    let mut runners: Vec<Runner> = [("fp32", Precision::Fp32), ("bf16", Precision::Bf16)]
        .into_iter()
        .filter(|(_, p)| a.only.is_none_or(|only| only == *p))
        .map(|(name, precision)| {
            let options = ModelOptions {
                kernels: Kernels::Fused,
                precision,
            };
            let (model, trainable) =
                build_stage_model(&cfg, &varmap, stage, 0.1, &device, options).unwrap();
            Runner {
                name,
                actor: Actor::new(model, stage, LossWeights::default()),
                optimiser: AdamW::new(trainable, AdamWConfig::default()).unwrap(),
                times: Default::default(),
                cpu: Vec::new(),
            }
        })
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let b = a.batch;
    let batch = TrainBatch {
        template: uniform(
            &[b, 3, cfg.template_size, cfg.template_size],
            &mut rng,
            -2.0,
            2.0,
        ),
        search: uniform(
            &[b, 3, cfg.search_size, cfg.search_size],
            &mut rng,
            -2.0,
            2.0,
        ),
        search_boxes: uniform(&[b, 4], &mut rng, 0.2, 0.4),
    };
    let rates = drop_path_rates(cfg.depth, cfg.drop_path_rate);
    println!(
        "{stage} stage, batch {b}, {} trainable tensors, {} rounds (fp32 and bf16 alternating):",
        runners[0].optimiser.len(),
        a.rounds
    );
    for round in 0..=a.rounds {
        for r in runners.iter_mut() {
            let masks = draw_drop_path(&rates, b, &mut rng, &device).unwrap();
            let cpu_start = cpu_seconds();
            let (t_all, (t_f, t_b, t_o, loss)) = seconds(|| {
                dcpt_kernels::run_on_device(&device, || {
                    let (t_f, out) = seconds(|| r.actor.forward(&batch, Some(masks)).unwrap());
                    let loss = out.loss.values().unwrap().total;
                    let (t_b, grads) = seconds(|| out.loss.total.backward().unwrap());
                    let (t_o, ()) = seconds(|| {
                        // As `dcpt train` does it: the clip coefficient applied inside AdamW's update.
                        let grads = r.optimiser.gradients(&grads);
                        let (_, clip) = clip_coefficient(&grads, 0.1).unwrap();
                        r.optimiser
                            .step_with_grad_scale(&grads, 1e-4, clip)
                            .unwrap();
                        apply_running_stats(&varmap, &out.running_stats).unwrap();
                    });
                    (t_f, t_b, t_o, loss)
                })
            });
            let cpu = cpu_seconds() - cpu_start;
            assert!(loss.is_finite(), "{} loss {loss}", r.name);
            if round == 0 {
                continue; // warm-up: first-touch allocations, the frozen weights' transposed packs
            }
            for (v, t) in r.times.iter_mut().zip([t_f, t_b, t_o, t_all]) {
                v.push(t);
            }
            r.cpu.push(cpu);
            println!(
                "  round {round} {}: step {:8.1} ms, cpu {:8.1} ms (forward {:7.1}, backward {:7.1}, optimiser {:6.1}), \
                 loss {loss:.4}",
                r.name,
                t_all * 1e3,
                cpu * 1e3,
                t_f * 1e3,
                t_b * 1e3,
                t_o * 1e3
            );
        }
    }
    if runners.len() < 2 {
        return;
    }
    let med: Vec<[f64; 4]> = runners
        .iter()
        .map(|r| r.times.clone().map(median))
        .collect();
    for (r, m) in runners.iter().zip(&med) {
        println!(
            "  {stage} {}: median step {:8.1} ms  (forward {:7.1}, backward {:7.1}, optimiser {:6.1})",
            r.name,
            m[3] * 1e3,
            m[0] * 1e3,
            m[1] * 1e3,
            m[2] * 1e3
        );
    }
    let ratio = |i: usize| med[0][i] / med[1][i];
    println!(
        "  {stage} bf16 speed-up of the medians: step {:.2}× (forward {:.2}×, backward {:.2}×, optimiser {:.2}×)",
        ratio(3),
        ratio(0),
        ratio(1),
        ratio(2)
    );
    // On a shared machine other processes only ever add time, so the fastest step is the least disturbed.
    let fastest: Vec<f64> = runners
        .iter()
        .map(|r| r.times[3].iter().copied().fold(f64::INFINITY, f64::min))
        .collect();
    println!(
        "  {stage} fastest step: fp32 {:.1} ms, bf16 {:.1} ms, speed-up {:.2}×",
        fastest[0] * 1e3,
        fastest[1] * 1e3,
        fastest[0] / fastest[1]
    );
    let cpu: Vec<f64> = runners.iter().map(|r| median(r.cpu.clone())).collect();
    println!(
        "  {stage} median CPU time per step: fp32 {:.1} ms, bf16 {:.1} ms, ratio {:.2}×",
        cpu[0] * 1e3,
        cpu[1] * 1e3,
        cpu[0] / cpu[1]
    );
    // Each round's fp32 and bf16 steps ran back to back, so their ratio sees nearly the same machine load:
    // the median of those paired ratios is the least load-sensitive of these summaries.
    let mut paired: Vec<f64> = runners[0].times[3]
        .iter()
        .zip(&runners[1].times[3])
        .map(|(f, b)| f / b)
        .collect();
    paired.sort_by(|a, b| a.total_cmp(b));
    println!(
        "  {stage} paired speed-up per round: median {:.2}× (range {:.2}–{:.2}×; sorted: {})",
        median(paired.clone()),
        paired[0],
        paired[paired.len() - 1],
        paired
            .iter()
            .map(|r| format!("{r:.2}"))
            .collect::<Vec<_>>()
            .join(" ")
    );
}

/// Forward + backward of each ViT-block piece with a gradient flowing, fp32 vs bf16, at the model's token
/// count and `batch`.
fn parts(cfg: &ModelConfig, a: &Args) {
    let (d, hidden) = (cfg.embed_dim, cfg.mlp_hidden());
    let m = a.batch * (cfg.template_tokens() + cfg.search_tokens());
    let runs = (2 * a.rounds).max(3);
    println!(
        "ViT block pieces, forward + backward, {m} token rows (batch {}), median of {runs}:",
        a.batch
    );
    let randn = |shape: &[usize], seed: u64| {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        uniform(shape, &mut rng, -1.0, 1.0)
    };
    let time_pair = |name: &str, mut f32_run: Box<dyn FnMut()>, mut bf16_run: Box<dyn FnMut()>| {
        f32_run();
        bf16_run();
        let (mut a_t, mut b_t) = (Vec::new(), Vec::new());
        for _ in 0..runs {
            a_t.push(seconds(&mut f32_run).0);
            b_t.push(seconds(&mut bf16_run).0);
        }
        let (x, y) = (median(a_t), median(b_t));
        println!(
            "  {name:44} fp32 {:8.2} ms  bf16 {:8.2} ms  {:.2}×",
            x * 1e3,
            y * 1e3,
            x / y
        );
    };
    let linears = if a.attention_only {
        Vec::new()
    } else {
        vec![
            ("qkv", 3 * d, d),
            ("attn.proj", d, d),
            ("fc1", hidden, d),
            ("fc2", d, hidden),
        ]
    };
    for (name, n, k) in linears {
        let x = Var::from_tensor(&randn(&[m, k], 1)).unwrap();
        let w = Var::from_tensor(&(randn(&[n, k], 2) * 0.03).unwrap()).unwrap();
        let bias = Var::from_tensor(&randn(&[n], 3)).unwrap();
        let r = randn(&[m, n], 4);
        let step = |weight: LinearWeight, bias: &Tensor, x: &Tensor, r: &Tensor| {
            let y = fused::linear(x, weight, bias, Activation::None).unwrap();
            (y * r).unwrap().sum_all().unwrap().backward().unwrap();
        };
        // Foundation stage: x, W and b train (dX and dW).
        let (x1, w1, b1, r1) = (x.clone(), w.clone(), bias.clone(), r.clone());
        let (x2, w2, b2, r2) = (x.clone(), w.clone(), bias.clone(), r.clone());
        time_pair(
            &format!("linear {name} ({m}×{k}·{k}×{n}), W trains"),
            Box::new(move || step(LinearWeight::Stored(&w1), &b1, &x1, &r1)),
            Box::new(move || step(LinearWeight::Repacked(&w2, Backend::Bf16), &b2, &x2, &r2)),
        );
        // Prompt stage: W frozen, only dX (each precision reads the weight as the freeze step packs it, and
        // the transpose it packs on the first backward).
        let frozen = w.as_tensor().detach();
        let bias_f = bias.as_tensor().detach();
        let packed_f32 = PackedWeight::new(Backend::Fp32, &frozen).unwrap();
        packed_f32.transposed().unwrap();
        let packed = PackedWeight::new(Backend::Bf16, &frozen).unwrap();
        packed.transposed().unwrap();
        let (x1, b1, r1) = (x.clone(), bias_f.clone(), r.clone());
        let (x2, b2, r2) = (x.clone(), bias_f, r.clone());
        time_pair(
            &format!("linear {name}, W frozen (dX only)"),
            Box::new(move || step(LinearWeight::Packed(&packed_f32), &b1, &x1, &r1)),
            Box::new(move || step(LinearWeight::Packed(&packed), &b2, &x2, &r2)),
        );
    }
    let n = cfg.template_tokens() + cfg.search_tokens();
    let qkv = Var::from_tensor(&randn(&[a.batch, n, 3 * d], 5)).unwrap();
    let r = randn(&[a.batch, n, d], 6);
    let scale = ((d / cfg.num_heads) as f32).powf(-0.5);
    let heads = cfg.num_heads;
    let attention = move |precision: Precision| {
        let (qkv, r) = (qkv.clone(), r.clone());
        Box::new(move || {
            let y = fused::attention_with(&qkv, heads, scale, precision).unwrap();
            (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        }) as Box<dyn FnMut()>
    };
    time_pair(
        &format!("attention ({} × {n} tokens, {heads} heads)", a.batch),
        attention(Precision::Fp32),
        attention(Precision::Bf16),
    );
}

fn main() {
    // As `dcpt train` does (`dcpt_train::memory`); `MALLOC_*` variables set by the caller win.
    let kept = dcpt_train::memory::keep_freed_memory();
    // As `dcpt` does (see its `inline_candle_elementwise`): before any tensor op sizes candle's pool.
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
    let a = args();
    // fp32 alone runs anywhere; anything with bf16 needs its GEMMs.
    if a.only != Some(Precision::Fp32) || a.parts {
        if let Some(reason) = dcpt_kernels::cpu::detect::unavailable_reason() {
            println!(
                "train_step: the bf16 GEMMs cannot run here ({reason}); nothing to compare \
                 (`--only fp32` times the fp32 step alone)"
            );
            return;
        }
    }
    let cfg = DcptConfig::from_toml_file(&a.config)
        .unwrap_or_else(|e| panic!("{}: {e}", a.config.display()))
        .model;
    println!(
        "config {}, {} cores, freed memory {}",
        a.config.display(),
        std::thread::available_parallelism().map_or(1, |n| n.get()),
        if kept {
            "kept mapped (as dcpt train)"
        } else {
            "managed by malloc as configured"
        }
    );
    if a.parts {
        parts(&cfg, &a);
    }
    for &stage in &a.stages {
        stage_bench(&cfg, stage, &a);
    }
}
