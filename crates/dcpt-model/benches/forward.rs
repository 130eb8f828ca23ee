//! Latency of the model for a config (the paper's by default):
//!
//! ```text
//! cargo bench -p dcpt-model --bench forward [-- [CONFIG.toml] [--runs N] [--train-batch B] [--no-train]
//!                                             [--compare] [--breakdown] [--breakdown-only]
//!                                             [--forward-only] [--kernels fused|candle]
//!                                             [--precision fp32|bf16|int8|int8-bf16|auto] [--compare-precision]]
//! ```
//!
//! * forward at batch 1 (full, and with the template tokens embedded once as the tracker does);
//! * `--kernels fused|candle`: which implementation every timing uses (fused, the CPU default);
//! * `--precision fp32|bf16|int8|int8-bf16|auto`: the model's matrix products on the fused kernels (auto by
//!   default, resolved for inference as `dcpt` resolves it: bf16 where this CPU has AMX, else int8-bf16 on the
//!   AVX-512 BF16 dot products, else int8 from AVX2 up, else fp32; int8: the ViT blocks' linears as int8 GEMMs;
//!   int8-bf16: those in int8, attention, the patch embedding and the head in bf16);
//! * `--compare-precision`: the forward in fp32 and in bf16 (in int8 or int8-bf16 when named; same weights,
//!   same input), timed in alternating rounds, with the largest differences of the boxes and score maps
//!   between the two;
//! * `--compare`: the forward on both kernel sets (a model on each, same weights), timed in alternating
//!   rounds so that both see the same machine load;
//! * `--breakdown`: median time of each piece (patch embedding, one ViT block and its GEMMs, one DCP block,
//!   the corner head), to see where the time goes; `--breakdown-only` skips the other timings;
//! * one training step (forward, loss on `pred_boxes`, backward) of each stage at `--train-batch` (2);
//! * `--forward-only`: only the batch-1 forward, one `forward run ms X` line per run;
//! * `--serve`: build the model once, then for each number N read from stdin run N forwards, print their
//!   `forward run ms X` lines and `ready` (how `scripts/bench_pytorch.py --ours` interleaves its runs with
//!   PyTorch's).
//!
//! Each line gives the median over the runs and the GFLOP/s implied by the model's forward FLOPs.

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use dcpt_model::checkpoint::fresh_varmap_model;
use dcpt_model::dcp::DcpBlock;
use dcpt_model::params::{forward_cost, is_trainable};
use dcpt_model::vit::Block;
use dcpt_model::{
    BatchNormMode, Dcpt, DcptConfig, ForwardOptions, Kernels, ModelConfig, ModelOptions, Precision,
    PrecisionRequest, Stage, Workload,
};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn samples<F: FnMut()>(warmup: usize, runs: usize, mut f: F) -> Vec<f64> {
    for _ in 0..warmup {
        f();
    }
    (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect()
}

fn time<F: FnMut()>(warmup: usize, runs: usize, f: F) -> f64 {
    median(samples(warmup, runs, f))
}

struct Args {
    config: PathBuf,
    runs: Option<usize>,
    train_batch: usize,
    train: bool,
    compare: bool,
    breakdown: bool,
    breakdown_only: bool,
    forward_only: bool,
    serve: bool,
    kernels: Kernels,
    precision: PrecisionRequest,
    compare_precision: bool,
}

fn parse_args() -> Result<Args, String> {
    let root = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."));
    let mut args = Args {
        config: root.join("configs/dcpt-vitb-256.toml"),
        runs: None,
        train_batch: 2,
        train: true,
        compare: false,
        breakdown: false,
        breakdown_only: false,
        forward_only: false,
        serve: false,
        kernels: Kernels::Fused,
        precision: PrecisionRequest::Auto,
        compare_precision: false,
    };
    let mut it = std::env::args().skip(1);
    let number = |flag: &str, v: Option<String>| -> Result<usize, String> {
        v.and_then(|v| v.parse().ok())
            .filter(|&n| n > 0)
            .ok_or_else(|| format!("{flag} needs a positive number"))
    };
    while let Some(a) = it.next() {
        match a.as_str() {
            "--runs" => args.runs = Some(number("--runs", it.next())?),
            "--train-batch" => args.train_batch = number("--train-batch", it.next())?,
            "--no-train" => args.train = false,
            "--compare" => args.compare = true,
            "--breakdown" => args.breakdown = true,
            "--breakdown-only" => args.breakdown_only = true,
            "--forward-only" => args.forward_only = true,
            "--serve" => args.serve = true,
            "--compare-precision" => args.compare_precision = true,
            "--precision" => {
                args.precision = it
                    .next()
                    .ok_or("--precision needs fp32, bf16, int8, int8-bf16 or auto")?
                    .parse()?
            }
            "--kernels" => {
                args.kernels = it
                    .next()
                    .ok_or("--kernels needs fused or candle")?
                    .parse()?
            }
            // Flags cargo passes to every bench binary.
            "--bench" | "--nocapture" => {}
            s if s.starts_with("--") => return Err(format!("unknown flag {s}")),
            path => args.config = PathBuf::from(path),
        }
    }
    Ok(args)
}

/// The tensors of a fresh model, none of them a variable (as at inference).
fn inference_tensors(varmap: &VarMap) -> HashMap<String, Tensor> {
    varmap
        .data()
        .lock()
        .expect("varmap lock")
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect()
}

/// A model whose trainable parameters for `stage` are the varmap's variables and the rest detached, as the
/// trainer builds it.
fn training_model(
    m: &ModelConfig,
    varmap: &VarMap,
    stage: Stage,
    kernels: Kernels,
    device: &Device,
) -> Dcpt {
    let tensors = varmap
        .data()
        .lock()
        .expect("varmap lock")
        .iter()
        .map(|(k, v)| {
            let t = if is_trainable(stage, k) {
                v.as_tensor().clone()
            } else {
                v.as_tensor().detach()
            };
            (k.clone(), t)
        })
        .collect();
    Dcpt::for_training(
        m,
        ModelOptions::fp32(kernels),
        VarBuilder::from_tensors(tensors, DType::F32, device),
    )
    .expect("model")
}

fn main() {
    let args = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    };
    let cfg = match DcptConfig::from_toml_file(&args.config) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    };
    let m = &cfg.model;
    let device = Device::Cpu;
    let (varmap, _) = fresh_varmap_model(m, &device).expect("model");
    let precision = match args
        .precision
        .resolve_here(Workload::Inference, args.kernels)
    {
        Ok(p) => p,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    };
    let options = ModelOptions {
        kernels: args.kernels,
        precision,
    };
    let build = |options| {
        let vb = VarBuilder::from_tensors(inference_tensors(&varmap), DType::F32, &device);
        Dcpt::with_options(m, options, vb)
            .and_then(|model| model.freeze())
            .expect("model")
    };
    let model = build(options);
    let template =
        Tensor::randn(0f32, 1.0, (1, 3, m.template_size, m.template_size), &device).unwrap();
    let search = Tensor::randn(0f32, 1.0, (1, 3, m.search_size, m.search_size), &device).unwrap();
    let gflop = forward_cost(m).flops() as f64 / 1e9;
    let runs = args
        .runs
        .unwrap_or(if m.embed_dim >= 512 { 10 } else { 50 });
    let forward = || {
        model.forward(&template, &search).unwrap();
    };

    if args.serve {
        use std::io::{BufRead, Write};
        samples(2, 1, forward);
        let mut out = std::io::stdout().lock();
        writeln!(out, "ready").unwrap();
        out.flush().unwrap();
        for line in std::io::stdin().lock().lines() {
            let Ok(n) = line.unwrap_or_default().trim().parse::<usize>() else {
                break;
            };
            for t in samples(0, n, forward) {
                writeln!(out, "forward run ms {:.3}", t * 1e3).unwrap();
            }
            writeln!(out, "ready").unwrap();
            out.flush().unwrap();
        }
        return;
    }
    if args.forward_only {
        for t in samples(2, runs, forward) {
            println!("forward run ms {:.3}", t * 1e3);
        }
        return;
    }

    println!("config {}", args.config.display());
    // Packed weights (frozen linears, the DCP blocks, the head) run on dcpt's panel kernel where the tier
    // has it; attention's products, and everything on the other tiers, on `cpu::gemm`.
    let gemm = if dcpt_kernels::cpu::amx::panels::runs_at(dcpt_kernels::cpu::detect::isa()) {
        format!(
            "dcpt panels ({}) on packed weights, {} for attention",
            dcpt_kernels::cpu::detect::isa(),
            dcpt_kernels::cpu::gemm::backend()
        )
    } else {
        dcpt_kernels::cpu::gemm::backend().to_string()
    };
    println!(
        "threads {}, GEMM {gemm}, kernels {}, precision {precision} (on {})",
        candle_core::utils::get_num_threads(),
        args.kernels,
        precision.runs_on()
    );
    if std::env::var_os("DCPT_AS_AMX_CPU").is_some() {
        println!("AMX emulated in software (scripts/as-amx-cpu): these times are not the CPU's");
    }
    let report = |name: &str, secs: f64, flop: f64| {
        println!(
            "{name:44} median {:8.2} ms  ({:6.1} GFLOP/s of {:.2} GFLOP)",
            secs * 1e3,
            flop / secs,
            flop
        );
    };

    if args.breakdown_only {
        breakdown(m, &varmap, runs, options, &device);
        return;
    }
    if args.compare {
        let (fused, candle) = (
            build(ModelOptions::fp32(Kernels::Fused)),
            build(ModelOptions::fp32(Kernels::Candle)),
        );
        let (mut fast, mut plain) = (Vec::new(), Vec::new());
        for _ in 0..3 {
            fast.extend(samples(1, runs.div_ceil(3), || {
                fused.forward(&template, &search).unwrap();
            }));
            plain.extend(samples(1, runs.div_ceil(3), || {
                candle.forward(&template, &search).unwrap();
            }));
        }
        let (fast, plain) = (median(fast), median(plain));
        report("forward batch 1, fused kernels", fast, gflop);
        report("forward batch 1, candle kernels", plain, gflop);
        println!("speed-up of the fused kernels: {:.2}x", plain / fast);
    } else if args.compare_precision {
        let other = match precision {
            Precision::Fp32 => Precision::Bf16,
            other => other,
        };
        compare_precision(&build, other, &template, &search, runs, gflop);
    } else {
        report("forward batch 1", time(2, runs, forward), gflop);
    }
    let tokens = model.backbone().embed_template(&template).unwrap();
    let cached = time(1, runs, || {
        model
            .forward_embedded(&tokens, &search, &ForwardOptions::default())
            .unwrap();
    });
    report("forward batch 1, template tokens cached", cached, gflop);

    if args.breakdown {
        breakdown(m, &varmap, runs, options, &device);
    }

    if args.train {
        let b = args.train_batch;
        let template =
            Tensor::randn(0f32, 1.0, (b, 3, m.template_size, m.template_size), &device).unwrap();
        let search =
            Tensor::randn(0f32, 1.0, (b, 3, m.search_size, m.search_size), &device).unwrap();
        let target =
            Tensor::from_vec([0.5f32, 0.5, 0.2, 0.2].repeat(b), (b, 1, 4), &device).unwrap();
        let train_runs = (runs / 2).max(3);
        for (stage, bn) in [
            (Stage::Foundation, BatchNormMode::Train),
            (Stage::Prompt, BatchNormMode::Eval),
        ] {
            if stage == Stage::Prompt && !m.prompt.dcp {
                continue;
            }
            let net = training_model(m, &varmap, stage, args.kernels, &device);
            let options = ForwardOptions {
                batch_norm: bn,
                ..Default::default()
            };
            let step = time(1, train_runs, || {
                let out = net.forward_with(&template, &search, &options).unwrap();
                let loss = (&out.pred_boxes - &target)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .mean_all()
                    .unwrap();
                loss.backward().unwrap();
            });
            // Forward plus backward: about three forward passes' worth of FLOPs per sample.
            report(
                &format!("train step {stage}, batch {b} (fwd+bwd)"),
                step,
                3.0 * gflop * b as f64,
            );
        }
    }
}

/// The forward in fp32 and in `other` (bf16, int8 or int8-bf16) on the fused kernels, alternating, and how far
/// the other's outputs are from fp32's.
fn compare_precision(
    build: &dyn Fn(ModelOptions) -> Dcpt,
    other: Precision,
    template: &Tensor,
    search: &Tensor,
    runs: usize,
    gflop: f64,
) {
    if other.backend() == dcpt_kernels::Backend::Bf16 {
        if let Some(reason) = dcpt_kernels::cpu::detect::unavailable_reason() {
            println!("no bf16 comparison: {reason}");
            return;
        }
    }
    let fp32 = build(ModelOptions::fp32(Kernels::Fused));
    let bf16 = build(ModelOptions {
        kernels: Kernels::Fused,
        precision: other,
    });
    let a = fp32.forward(template, search).unwrap();
    let b = bf16.forward(template, search).unwrap();
    let max_diff = |x: &Tensor, y: &Tensor| -> f32 {
        (x - y)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap()
    };
    println!(
        "{other} vs fp32, max |diff|: pred_boxes {:.2e} (of the [0, 1] crop), score_map_tl {:.2e}, score_map_br {:.2e}, \
         backbone_out {:.2e}",
        max_diff(&a.pred_boxes, &b.pred_boxes),
        max_diff(&a.score_map_tl, &b.score_map_tl),
        max_diff(&a.score_map_br, &b.score_map_br),
        max_diff(&a.backbone_out, &b.backbone_out)
    );
    let (mut t32, mut t16) = (Vec::new(), Vec::new());
    for _ in 0..3 {
        t32.extend(samples(1, runs.div_ceil(3), || {
            fp32.forward(template, search).unwrap();
        }));
        t16.extend(samples(1, runs.div_ceil(3), || {
            bf16.forward(template, search).unwrap();
        }));
    }
    let (t32, t16) = (median(t32), median(t16));
    for (name, t) in [
        ("forward batch 1, fp32".to_string(), t32),
        (format!("forward batch 1, {other}"), t16),
    ] {
        println!(
            "{name:44} median {:8.2} ms  ({:6.1} GFLOP/s of {gflop:.2} GFLOP)",
            t * 1e3,
            gflop / t
        );
    }
    println!("speed-up of {other}: {:.2}x", t32 / t16);
}

/// Median time of each piece of the forward at batch 1.
fn breakdown(
    m: &ModelConfig,
    varmap: &VarMap,
    runs: usize,
    options: ModelOptions,
    device: &Device,
) {
    let vb = VarBuilder::from_tensors(inference_tensors(varmap), DType::F32, device);
    let d = m.embed_dim;
    let n = m.template_tokens() + m.search_tokens();
    let lx = m.search_tokens();
    let s = m.search_grid();
    let hidden = m.mlp_hidden();
    let h = Tensor::randn(0f32, 1.0, (1, n, d), device).unwrap();
    // Frozen, as the model runs it (packed or int8 weights, LayerNorm-fed GEMMs).
    let block = Block::new(m, options, vb.pp("backbone.blocks.0"))
        .and_then(|block| block.freeze())
        .unwrap();
    let cost = forward_cost(m);
    let per_block = 2.0 * cost.blocks as f64 / m.depth as f64 / 1e9;
    let line = |name: &str, secs: f64, flop: Option<f64>| match flop {
        Some(f) => println!(
            "  {name:42} median {:8.3} ms  ({:6.1} GFLOP/s)",
            secs * 1e3,
            f / secs
        ),
        None => println!("  {name:42} median {:8.3} ms", secs * 1e3),
    };
    println!("breakdown (batch 1):");
    let t = time(1, runs, || {
        block.forward(&h, None).unwrap();
    });
    line(
        &format!("ViT block ×{}", m.depth),
        t * m.depth as f64,
        Some(per_block * m.depth as f64),
    );
    line("  one ViT block", t, Some(per_block));
    let w = |name: &str| vb.get_unchecked(name).unwrap();
    let pre = "backbone.blocks.0";
    for (name, out, inp, rows) in [
        ("qkv", 3 * d, d, n),
        ("attn.proj", d, d, n),
        ("fc1", hidden, d, n),
        ("fc2", d, hidden, n),
    ] {
        let key = match name {
            "qkv" => format!("{pre}.attn.qkv"),
            "attn.proj" => format!("{pre}.attn.proj"),
            other => format!("{pre}.mlp.{other}"),
        };
        let lin = dcpt_model::ops::Linear::with_options(
            w(&format!("{key}.weight")),
            w(&format!("{key}.bias")),
            options,
        )
        .and_then(|lin| lin.freeze())
        .unwrap();
        let x = Tensor::randn(0f32, 1.0, (1, rows, inp), device).unwrap();
        let t = time(1, runs, || {
            lin.forward(&x).unwrap();
        });
        line(
            &format!("  linear {name} ({rows}×{inp} · {inp}×{out})"),
            t,
            Some(2.0 * (rows * inp * out) as f64 / 1e9),
        );
    }
    // Attention on a block's qkv (softmax(q·kᵀ)·v per head), as the block runs it in this precision.
    let qkv = Tensor::randn(0f32, 1.0, (1, n, 3 * d), device).unwrap();
    let heads = m.num_heads;
    let scale = ((d / heads) as f32).powf(-0.5);
    let t = time(1, runs, || {
        dcpt_kernels::ops::attention_with(&qkv, heads, scale, options.precision).unwrap();
    });
    line(
        &format!("  attention ({heads} heads, {n} tokens)"),
        t,
        Some(4.0 * (n * n * d) as f64 / 1e9),
    );
    if m.prompt.dcp {
        let dcp = DcpBlock::with_options(
            d,
            m.dcp_channels,
            options,
            vb.pp("backbone.prompt_blocks.0"),
        )
        .and_then(|dcp| dcp.freeze())
        .unwrap();
        // On tokens, as the backbone runs it.
        let tokens = Tensor::randn(0f32, 1.0, (1, s * s, d), device).unwrap();
        let t = time(1, runs, || {
            dcp.forward_tokens(&tokens).unwrap();
        });
        line(
            &format!("DCP block ×{}", m.depth),
            t * m.depth as f64,
            Some(2.0 * cost.prompts as f64 / 1e9),
        );
    }
    let head = dcpt_model::head::CornerHead::with_options(
        d,
        m.head_channels,
        s,
        m.search_size,
        options,
        vb.pp("box_head"),
    )
    .and_then(|head| head.freeze())
    .unwrap();
    // On tokens, as the model runs it.
    let tokens = Tensor::randn(0f32, 1.0, (1, s * s, d), device).unwrap();
    let t = time(1, runs, || {
        head.forward_tokens(&tokens, BatchNormMode::Eval).unwrap();
    });
    line("corner head", t, Some(2.0 * cost.head as f64 / 1e9));
    let pe = dcpt_model::vit::PatchEmbed::with_options(m, options, vb.pp("backbone.patch_embed"))
        .and_then(|pe| pe.freeze(options.precision))
        .unwrap();
    let img = Tensor::randn(0f32, 1.0, (1, 3, m.search_size, m.search_size), device).unwrap();
    let t = time(1, runs, || {
        pe.forward(&img).unwrap();
    });
    line(
        "patch embedding (search)",
        t,
        Some(2.0 * (lx * d * 3 * m.patch_size * m.patch_size) as f64 / 1e9),
    );
}
