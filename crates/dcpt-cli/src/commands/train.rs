//! `dcpt train`: the foundation stage (daytime data, all parameters) and the prompt stage (night data, the
//! foundation frozen), with resumable run directories.

use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use dcpt_model::init::{resolve_from_hub_cache, DEFAULT_MAE_FILE, DEFAULT_MAE_REPO};
use dcpt_model::Stage;
use dcpt_train::interrupt::install_stop_handler;
use dcpt_train::trainer::read_run_info;
use dcpt_train::{
    DataSpec, Initialisation, LoaderSource, ProgressMode, RunOutcome, TrainConfig, Trainer,
};

use super::common::load_config;
use super::Interrupted;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum StageArg {
    Foundation,
    Prompt,
}

impl From<StageArg> for Stage {
    fn from(s: StageArg) -> Self {
        match s {
            StageArg::Foundation => Stage::Foundation,
            StageArg::Prompt => Stage::Prompt,
        }
    }
}

#[derive(Args)]
pub struct TrainArgs {
    /// foundation: the base tracker, all parameters (backbone at the backbone lr multiplier);
    /// prompt: only the darkness clue prompts, the foundation frozen.
    #[arg(long, value_enum, required_unless_present = "resume")]
    stage: Option<StageArg>,
    /// Configuration file ([model], [tracker], optional [train], [train.foundation|prompt], [data]).
    /// Default: the paper's DCPT-B/256 and recipe.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Training data, repeatable: FORMAT[/SPLIT]=DIR[:RATIO], e.g. got10k/vottrain=/data/got10k:1.
    #[arg(long = "data", value_name = "FORMAT[/SPLIT]=DIR[:RATIO]")]
    data: Vec<String>,
    /// Run directory to create (config, log, checkpoints, final weights).
    #[arg(long, required_unless_present = "resume")]
    out: Option<PathBuf>,
    /// Foundation stage: MAE/timm ViT checkpoint for the backbone (default: timm/vit_base_patch16_224.mae from
    /// the local Hugging Face cache; nothing is downloaded).
    #[arg(long, conflicts_with = "from_scratch")]
    init_from: Option<PathBuf>,
    /// Foundation stage: start every weight from its fresh initialisation instead of MAE.
    #[arg(long)]
    from_scratch: bool,
    /// Prompt stage: the trained foundation (its run folder, RUN_DIR/weights.safetensors, a checkpoint's
    /// weights.safetensors, or an official .pth.tar).
    #[arg(long)]
    foundation: Option<PathBuf>,
    /// Continue the run in this directory exactly where its last checkpoint left it.
    #[arg(long, conflicts_with_all = ["stage", "config", "out", "init_from", "from_scratch", "foundation", "precision"])]
    resume: Option<PathBuf>,
    #[arg(long, value_parser = parse_positive)]
    epochs: Option<usize>,
    #[arg(long, value_parser = parse_positive)]
    samples_per_epoch: Option<usize>,
    /// Pairs per forward pass.
    #[arg(long, value_parser = parse_positive)]
    batch_size: Option<usize>,
    /// Forward passes per optimiser step (effective batch = batch size × this).
    #[arg(long, value_parser = parse_positive)]
    grad_accum: Option<usize>,
    #[arg(long, value_parser = parse_learning_rate)]
    lr: Option<f64>,
    #[arg(long)]
    seed: Option<u64>,
    /// Stop (with a checkpoint, as on Ctrl-C) after this many optimiser steps.
    #[arg(long, value_parser = parse_positive_u64)]
    max_steps: Option<u64>,
    #[command(flatten)]
    compute: super::common::DeviceArgs,
    /// Number format of the ViT blocks' GEMMs, forward and backward: fp32, bf16 (mixed precision: f32 master
    /// weights, optimiser state, loss and reductions; bf16 GEMM inputs with f32 accumulation, on AMX tiles or
    /// the AVX-512 BF16 dot products) or auto (bf16 where this CPU has either, else fp32: int8 does not train;
    /// the default). Recorded in run.json; --resume keeps the run's.
    #[arg(long, default_value = "auto", value_parser = super::common::parse_precision)]
    precision: dcpt_model::PrecisionRequest,
    /// Threads decoding and cropping data (default: all cores).
    #[arg(long)]
    workers: Option<usize>,
    /// No progress output.
    #[arg(long, short, conflicts_with = "log_plain")]
    quiet: bool,
    /// Plain log lines instead of progress bars (CI, clusters, log files).
    #[arg(long)]
    log_plain: bool,
}

pub fn run(a: TrainArgs) -> anyhow::Result<()> {
    // A resume without --kernels continues on the kernels its run.json records.
    let mut compute = a.compute.clone();
    if let (Some(run_dir), None) = (&a.resume, compute.kernels) {
        compute.kernels = read_run_info(run_dir)?.kernels;
    }
    let (device, kernels) = compute.resolve()?;
    let progress = if a.quiet {
        ProgressMode::Quiet
    } else if a.log_plain {
        ProgressMode::Plain
    } else {
        ProgressMode::Bar
    };
    let workers = a.workers.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(2)
    });

    // The step reallocates the same memory every time: keep it mapped (see `dcpt_train::memory`).
    dcpt_train::memory::keep_freed_memory();
    let (trainer, data) = match &a.resume {
        Some(run_dir) => {
            if a.samples_per_epoch.is_some()
                || a.batch_size.is_some()
                || a.grad_accum.is_some()
                || a.lr.is_some()
                || a.seed.is_some()
            {
                bail!(
                    "--resume continues a run exactly as configured; only --epochs (to extend it), --max-steps, \
                     --device, --workers and the output options may be given"
                );
            }
            let recorded = &read_run_info(run_dir)?.data;
            let data = if a.data.is_empty() {
                check_recorded_data_resolves(recorded, run_dir)?;
                recorded.clone()
            } else if !same_data(&a.data, recorded)? {
                bail!(
                    "--data differs from the run's ({}); an exact resume needs the same data (leave --data out)",
                    recorded.join(" ")
                );
            } else {
                a.data.clone()
            };
            let trainer = Trainer::resume(run_dir, (device, kernels), a.epochs)
                .with_context(|| format!("resuming {}", run_dir.display()))?;
            let origin = run_dir.join("config.toml").display().to_string();
            let source = open_data(
                &data,
                trainer.config(),
                trainer.train_config(),
                workers,
                &origin,
            )?;
            (trainer, source)
        }
        None => {
            let stage: Stage = a.stage.context("--stage is required")?.into();
            let out = a.out.clone().context("--out is required")?;
            let config = load_config(a.config.as_deref())?;
            let origin = a
                .config
                .as_ref()
                .map(|p| p.display().to_string())
                .unwrap_or_else(|| "paper defaults".into());
            let mut recipe = TrainConfig::from_config(&config, stage, &origin)?;
            if let Some(v) = a.epochs {
                recipe.epochs = v;
            }
            if let Some(v) = a.samples_per_epoch {
                recipe.samples_per_epoch = v;
            }
            if let Some(v) = a.batch_size {
                recipe.batch_size = v;
            }
            if let Some(v) = a.grad_accum {
                recipe.grad_accum_steps = v;
            }
            if let Some(v) = a.lr {
                recipe.lr = v;
            }
            if let Some(v) = a.seed {
                recipe.seed = v;
            }
            check_recipe_flags(&recipe, &a, &origin)?;
            let init = initialisation(&a, stage)?;
            if a.data.is_empty() {
                bail!("no training data: pass at least one --data FORMAT=DIR[:RATIO]");
            }
            // The data is opened before the run folder exists: a bad --data, a zero ratio or unreadable labels
            // leave nothing behind.
            let source = open_data(&a.data, &config, &recipe, workers, &origin)?;
            let options = dcpt_model::ModelOptions {
                kernels,
                precision: a
                    .precision
                    .resolve_here(dcpt_model::Workload::Training, kernels)?,
            };
            let trainer = Trainer::create(
                &out,
                &config,
                recipe,
                stage,
                init,
                (device, options),
                recorded_data(&a.data)?,
            )?;
            (trainer, source)
        }
    };
    let (mut trainer, mut source) = (trainer, data);
    if progress != ProgressMode::Quiet {
        for line in source.skip_lines() {
            eprintln!("{line}");
        }
    }
    trainer.record_skips(source.data_report())?;
    trainer.set_progress(progress);
    trainer.set_stop_flag(install_stop_handler()?);

    let recipe = trainer.train_config();
    if progress != ProgressMode::Quiet {
        eprintln!(
            "model on {} kernels, {} precision",
            trainer.kernels(),
            trainer.precision()
        );
        eprintln!(
            "{} stage: {} epochs × {} steps of {} pairs ({} × {} accumulated), lr {:.1e}, {} trainable tensors, \
             run dir {}",
            trainer.stage(),
            recipe.epochs,
            recipe.steps_per_epoch(),
            recipe.effective_batch(),
            recipe.batch_size,
            recipe.grad_accum_steps,
            recipe.lr,
            trainer.optimiser().len(),
            trainer.run_dir().display()
        );
        let state = trainer.state();
        if state.step > 0 && state.epoch >= recipe.epochs {
            eprintln!(
                "the run has finished its {} epochs (step {}); writing its final weights",
                recipe.epochs, state.step
            );
        } else if state.step > 0 {
            eprintln!(
                "resuming after step {} (epoch {})",
                state.step,
                state.epoch + 1
            );
        }
    }
    let summary = trainer.run(&mut source, a.max_steps);
    // Whatever the outcome, run.json says what was skipped and redrawn up to here.
    trainer.record_skips(source.data_report())?;
    let summary = summary?;
    if progress != ProgressMode::Quiet {
        let fmt = |v: Option<f64>| v.map(|x| format!("{x:.4}")).unwrap_or_else(|| "-".into());
        // One step's loss swings with its batch (and a step without a valid GIoU term drops it): over two or
        // more epochs, their means say where the run went.
        let loss = match summary.epoch_losses.as_slice() {
            [first, .., last] => format!("epoch mean loss {first:.4} -> {last:.4}"),
            _ => format!(
                "loss {} -> {} (first and last step)",
                fmt(summary.first_loss),
                fmt(summary.last_loss)
            ),
        };
        eprintln!(
            "{} steps this session, {loss}, {:.1} samples/s",
            summary.steps_run, summary.samples_per_s
        );
    }
    match summary.outcome {
        RunOutcome::Finished { weights } => println!("{}", weights.display()),
        RunOutcome::Interrupted { checkpoint } => {
            println!("{}", checkpoint.join("weights.safetensors").display());
            let message = format!(
                "stopped after writing checkpoint {}; continue with: dcpt train --resume {}",
                checkpoint.display(),
                super::common::shell_quoted(trainer.run_dir())
            );
            // A budget (--max-steps) reached is a normal end; Ctrl-C ends with the shell's SIGINT status.
            if trainer.stop_requested() {
                return Err(Interrupted(message).into());
            }
            if progress != ProgressMode::Quiet {
                eprintln!("{message}");
            }
        }
    }
    Ok(())
}

/// A count flag: at least 1 (clap names the flag and the value given).
fn parse_positive(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(v) => Ok(v),
        Err(e) => Err(format!("expected a whole number of at least 1 ({e})")),
    }
}

/// [`parse_positive`] for a count of steps.
fn parse_positive_u64(s: &str) -> Result<u64, String> {
    parse_positive(s).map(|v| v as u64)
}

/// `--lr`: a positive finite number.
fn parse_learning_rate(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v > 0.0 && v.is_finite() => Ok(v),
        Ok(_) => Err("must be a positive number".into()),
        Err(e) => Err(format!("expected a positive number ({e})")),
    }
}

/// The recipe after the flags: a value the library refuses is worded with the flag that set it, or the config.
fn check_recipe_flags(recipe: &TrainConfig, a: &TrainArgs, origin: &str) -> anyhow::Result<()> {
    let Err(e) = recipe.validate() else {
        return Ok(());
    };
    let source = |key: &str| -> String {
        let flag = match key {
            "epochs" => a.epochs.map(|v| format!("--epochs {v}")),
            "samples_per_epoch" => a
                .samples_per_epoch
                .map(|v| format!("--samples-per-epoch {v}")),
            "batch_size" => a.batch_size.map(|v| format!("--batch-size {v}")),
            "grad_accum_steps" => a.grad_accum.map(|v| format!("--grad-accum {v}")),
            "lr" => a.lr.map(|v| format!("--lr {v}")),
            _ => None,
        };
        flag.unwrap_or_else(|| format!("`{key}` of {origin}"))
    };
    if e.key == "samples_per_epoch" {
        bail!(
            "{}: fewer pairs than one optimiser step takes ({} = {} × {}, from {} and {})",
            source("samples_per_epoch"),
            recipe.effective_batch(),
            recipe.batch_size,
            recipe.grad_accum_steps,
            source("batch_size"),
            source("grad_accum_steps")
        );
    }
    bail!("{}: {}", source(&e.key), e.message)
}

/// The `--data` specs as a run records them: each folder made absolute (canonical) and the ratio written out,
/// so that `--resume` finds the data from any working folder. A folder whose absolute path is not UTF-8 is kept
/// as given.
fn recorded_data(data: &[String]) -> anyhow::Result<Vec<String>> {
    data.iter()
        .map(|given| {
            let mut spec: DataSpec = given.parse()?;
            let absolute = std::fs::canonicalize(&spec.root)
                .with_context(|| format!("--data {given}: {}", spec.root.display()))?;
            if absolute.to_str().is_none() {
                return Ok(given.clone());
            }
            spec.root = absolute;
            Ok(spec.to_string())
        })
        .collect()
}

/// Whether `--data` given to a resume names the run's data: the same formats, splits and ratios in the same
/// order, and the same folders. A folder counts as the same when both paths lead to it, or when the run
/// recorded a relative path (runs before absolute paths were recorded) that the given path ends with.
fn same_data(given: &[String], recorded: &[String]) -> anyhow::Result<bool> {
    if given.len() != recorded.len() {
        return Ok(false);
    }
    for (g, r) in given.iter().zip(recorded) {
        let g: DataSpec = g.parse()?;
        let r: DataSpec = r.parse()?;
        if (&g.format, &g.split, g.ratio) != (&r.format, &r.split, r.ratio) {
            return Ok(false);
        }
        let same_folder = match (
            std::fs::canonicalize(&g.root),
            std::fs::canonicalize(&r.root),
        ) {
            (Ok(a), Ok(b)) => a == b,
            (Ok(a), Err(_)) => r.root.is_relative() && a.ends_with(&r.root),
            _ => false,
        };
        if !same_folder {
            return Ok(false);
        }
    }
    Ok(true)
}

/// A run recorded before folders were made absolute may name its data relative to where it was started: say
/// so, instead of the loader's "not found".
fn check_recorded_data_resolves(
    recorded: &[String],
    run_dir: &std::path::Path,
) -> anyhow::Result<()> {
    for r in recorded {
        let spec: DataSpec = r.parse()?;
        if spec.root.is_relative() && !spec.root.exists() {
            bail!(
                "{}/run.json records --data {r}, a folder relative to where the run was started, and it is not \
                 found from here: resume from that folder, or pass --data with its path",
                run_dir.display()
            );
        }
    }
    Ok(())
}

fn open_data(
    data: &[String],
    config: &dcpt_model::DcptConfig,
    recipe: &TrainConfig,
    workers: usize,
    origin: &str,
) -> anyhow::Result<LoaderSource> {
    let specs: Vec<DataSpec> = data.iter().map(|s| s.parse()).collect::<Result<_, _>>()?;
    LoaderSource::new(&specs, config, recipe, workers, origin).context("opening the training data")
}

fn initialisation(a: &TrainArgs, stage: Stage) -> anyhow::Result<Initialisation> {
    match stage {
        Stage::Foundation => {
            if a.foundation.is_some() {
                bail!("--foundation is for the prompt stage; the foundation stage takes --init-from or --from-scratch");
            }
            if a.from_scratch {
                return Ok(Initialisation::Scratch);
            }
            let path = match &a.init_from {
                Some(p) => p.clone(),
                None => resolve_from_hub_cache(DEFAULT_MAE_REPO, DEFAULT_MAE_FILE)
                    .context("no --init-from given and the default MAE checkpoint is not available; pass --from-scratch to train without it")?,
            };
            Ok(Initialisation::Mae(path))
        }
        Stage::Prompt => {
            if a.init_from.is_some() || a.from_scratch {
                bail!("the prompt stage starts from a trained foundation: pass --foundation PATH (not --init-from / --from-scratch)");
            }
            let path = a
                .foundation
                .clone()
                .context("the prompt stage needs --foundation PATH (a trained foundation)")?;
            // A foundation run's folder stands for its final weights, as its help says.
            let path = if path.is_dir() {
                let weights = path.join("weights.safetensors");
                if !weights.is_file() {
                    bail!(
                        "--foundation {}: a folder without weights.safetensors (a finished foundation run's \
                         folder, or its weights file, is expected)",
                        path.display()
                    );
                }
                weights
            } else {
                path
            };
            Ok(Initialisation::Foundation(path))
        }
    }
}
