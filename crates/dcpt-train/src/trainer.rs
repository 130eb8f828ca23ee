//! The training loop, its run directory and its checkpoints.
//!
//! ```text
//! RUN_DIR/
//!   config.toml            the resolved configuration: [model], [tracker] and the stage's full [train.<stage>]
//!   run.json               stage, data, initialisation, device, what the data loaders skipped
//!   lock                   held (flock) by the process training in the folder
//!   train.jsonl            one record per optimiser step
//!   checkpoints/step-00000468/{weights.safetensors, optimizer.safetensors, state.json}
//!   checkpoints/latest     name of the newest complete checkpoint
//!   weights.safetensors    the final weights, once the run has finished
//! ```
//! A checkpoint directory is written under a temporary name and renamed when complete, so a crash never leaves
//! half a checkpoint. Everything random in a step is a function of `(seed, epoch, position)`: the batch source
//! draws epoch `e` from the seed alone, and the stochastic-depth masks of micro-batch `k` come from a ChaCha8
//! stream numbered `k`. A resumed run therefore sees the same next batches and masks and, on the CPU, computes a
//! bit-identical continuation.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use dcpt_model::checkpoint::{
    fresh_varmap_model, fresh_varmap_model_seeded, load_into_varmap, save_varmap, MissingKeys,
};
use dcpt_model::init::init_backbone_from_mae;
use dcpt_model::{
    run_on_device, DcptConfig, Kernels, ModelConfig, ModelOptions, Precision, PrecisionRequest,
    Stage, Workload,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::actor::{
    apply_running_stats, build_stage_model, draw_drop_path, drop_path_rates, Actor, TrainBatch,
};
use crate::config::TrainConfig;
use crate::error::{Result, TrainError};
use crate::io::write_atomic;
use crate::optim::{clip_coefficient, AdamW};
use crate::progress::{EpochMeter, EpochProgress, ProgressMode};

/// Where batches come from. The batches of an epoch must depend only on the source's seed and the epoch, so
/// that a run resumed in the middle of an epoch continues with the batches it would have seen.
pub trait BatchSource {
    /// Positions the source at micro-batch `first_batch` of 0-based `epoch`.
    fn start_epoch(&mut self, epoch: usize, first_batch: usize) -> Result<()>;
    /// The next micro-batch of `batch_size` pairs.
    fn next_batch(&mut self) -> Result<TrainBatch>;
}

/// How the weights of a new run are initialised.
#[derive(Debug, Clone, PartialEq)]
pub enum Initialisation {
    /// candle's default initialisers for everything (only when the user asks for it).
    Scratch,
    /// The backbone from an MAE/timm ViT checkpoint (SPEC §6); head fresh.
    Mae(PathBuf),
    /// A trained foundation (safetensors or official `.pth.tar`); prompt tensors it lacks start fresh.
    Foundation(PathBuf),
    /// Every tensor of the model from a checkpoint (either stage): a run that starts from exactly these weights.
    Checkpoint(PathBuf),
}

impl Initialisation {
    fn describe(&self) -> String {
        match self {
            Initialisation::Scratch => "scratch".into(),
            Initialisation::Mae(p) => format!("mae:{}", p.display()),
            Initialisation::Foundation(p) => format!("foundation:{}", p.display()),
            Initialisation::Checkpoint(p) => format!("checkpoint:{}", p.display()),
        }
    }
}

/// What `run.json` records about a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    pub stage: Stage,
    /// Data sources as given (`NAME=DIR[:RATIO]`).
    pub data: Vec<String>,
    pub init: String,
    pub device: String,
    /// The number format the run trains in (`resume` keeps it). Runs recorded before it existed are f32.
    #[serde(default = "fp32")]
    pub precision: Precision,
    /// The kernels the run trains on (`resume` keeps them: fused and candle differ in rounding, so a change
    /// would not continue the run exactly). `None` for runs recorded before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kernels: Option<Kernels>,
    /// What the data loaders and the sampler left out, as [`crate::data::LoaderSource::data_report`] gives it
    /// (updated when the run stops).
    #[serde(default)]
    pub skipped: serde_json::Value,
}

fn fp32() -> Precision {
    Precision::Fp32
}

/// The run folder's lock: [`dcpt_io::DirLock`] on `RUN_DIR/lock`, held while the trainer lives. The kernel drops
/// it when the process ends in any way (kill -9 included), so a dead run never blocks its folder.
#[derive(Debug)]
pub struct RunLock {
    _lock: dcpt_io::DirLock,
}

impl RunLock {
    pub fn acquire(run_dir: &Path) -> Result<Self> {
        match dcpt_io::DirLock::acquire(run_dir, "lock") {
            Ok(lock) => Ok(Self { _lock: lock }),
            Err(dcpt_io::LockError::Held { lock, pid }) => Err(TrainError::Usage(format!(
                "{} is in use by another `dcpt train` ({} holds {}); wait for it to finish or stop it, or \
                 choose another --out",
                run_dir.display(),
                pid.map_or_else(|| "a process".to_string(), |p| format!("process {p}")),
                lock.display()
            ))),
            Err(dcpt_io::LockError::Io { path, source }) => Err(TrainError::io(path, source)),
        }
    }
}

/// What a new run's folder may already hold: the files of a run of this program that stopped before its first
/// checkpoint (started again in place), and hidden temporary files.
const RUN_FILES: [&str; 5] = [
    "run.json",
    "config.toml",
    "train.jsonl",
    "lock",
    "checkpoints",
];

/// A new run may start in a folder that does not exist, is empty, or holds a run that never reached a
/// checkpoint. It may not start over a run with checkpoints (resume it), over a finished run's weights (whose
/// log and config it would replace, leaving them beside weights of another run), or in a folder of other files.
fn refuse_existing_run(run_dir: &Path) -> Result<()> {
    if run_dir.join("run.json").exists() && latest_checkpoint(run_dir)?.is_some() {
        return Err(TrainError::Usage(format!(
            "{} already holds a run with checkpoints; continue it with --resume {0}, or choose another --out",
            run_dir.display()
        )));
    }
    if run_dir.join("weights.safetensors").exists() {
        return Err(TrainError::Usage(format!(
            "{} holds a finished run (weights.safetensors); choose another --out, or move its files away to train \
             there again",
            run_dir.display()
        )));
    }
    let entries = match std::fs::read_dir(run_dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotADirectory => {
            return Err(TrainError::Usage(format!(
                "{} is a file; --out names the folder of a run",
                run_dir.display()
            )))
        }
        Err(e) => return Err(TrainError::io(run_dir, e)),
    };
    let mut foreign: Vec<String> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|name| !name.starts_with('.') && !RUN_FILES.contains(&name.as_str()))
        .collect();
    if !foreign.is_empty() {
        foreign.sort();
        let more = if foreign.len() > 3 {
            format!(" and {} more", foreign.len() - 3)
        } else {
            String::new()
        };
        foreign.truncate(3);
        return Err(TrainError::Usage(format!(
            "{} is not the folder of a run: it holds {}{more}; choose a new or empty folder for --out",
            run_dir.display(),
            foreign.join(", ")
        )));
    }
    Ok(())
}

/// Leftovers of a checkpoint write that was killed: `checkpoints/.step-N.PID.tmp` directories.
fn remove_partial_checkpoints(run_dir: &Path) -> Result<()> {
    let dir = run_dir.join("checkpoints");
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Ok(());
    };
    for entry in entries.flatten() {
        let p = entry.path();
        let partial = p
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with('.') && n.ends_with(".tmp"));
        if partial && p.is_dir() {
            std::fs::remove_dir_all(&p).map_err(|e| TrainError::io(&p, e))?;
        }
    }
    Ok(())
}

/// Position of a run, saved in every checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    pub format: String,
    pub stage: Stage,
    /// Optimiser steps done.
    pub step: u64,
    /// 0-based epoch in progress (== epochs when the run has finished).
    pub epoch: usize,
    /// Optimiser steps done within `epoch`.
    pub step_in_epoch: usize,
    pub samples_seen: u64,
    pub seed: u64,
    /// The stochastic-depth generator: ChaCha8 seeded from `seed`, stream = global micro-batch index.
    pub rng: String,
}

const STATE_FORMAT: &str = "dcpt-train-state-1";
const RNG_KIND: &str = "chacha8(seed), stream = micro-batch index";

/// One line of `train.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    pub step: u64,
    pub epoch: usize,
    pub lr: f64,
    pub loss: f64,
    pub loss_giou: f64,
    pub loss_l1: f64,
    pub mean_iou: f64,
    pub grad_norm: f64,
    /// Micro-batches of this step whose GIoU term was dropped for a degenerate prediction.
    pub degenerate: usize,
    pub samples_per_s: f64,
}

/// How a call to [`Trainer::run`] ended.
#[derive(Debug, Clone, PartialEq)]
pub enum RunOutcome {
    Finished {
        weights: PathBuf,
    },
    /// Stopped by the stop flag (Ctrl-C); a checkpoint of the exact position was written.
    Interrupted {
        checkpoint: PathBuf,
    },
}

#[derive(Debug, Clone, PartialEq)]
pub struct RunSummary {
    pub outcome: RunOutcome,
    pub steps_run: u64,
    pub first_loss: Option<f64>,
    pub last_loss: Option<f64>,
    /// Mean loss of each epoch run in this call.
    pub epoch_losses: Vec<f64>,
    pub samples_per_s: f64,
}

pub struct Trainer {
    run_dir: PathBuf,
    config: DcptConfig,
    train: TrainConfig,
    stage: Stage,
    device: Device,
    varmap: VarMap,
    actor: Actor,
    optimiser: AdamW,
    state: TrainState,
    drop_path: Vec<f64>,
    progress: ProgressMode,
    stop: Option<Arc<AtomicBool>>,
    last_checkpoint: Option<PathBuf>,
    _lock: RunLock,
}

impl Trainer {
    /// Starts a new run in `run_dir`. A folder that holds a run with a checkpoint is refused (continue it with
    /// `--resume`); one whose run stopped before its first checkpoint (a failed or killed start) is started again.
    /// The model runs on `options`: [`Kernels`] (f32), or [`ModelOptions`] with a resolved precision, which
    /// `run.json` records.
    pub fn create(
        run_dir: &Path,
        config: &DcptConfig,
        train: TrainConfig,
        stage: Stage,
        init: Initialisation,
        (device, options): (Device, impl Into<ModelOptions>),
        data: Vec<String>,
    ) -> Result<Self> {
        let options = options.into();
        options.check_device(&device)?;
        if options.precision.int8_linears() {
            let precision = options.precision;
            return Err(TrainError::Usage(format!(
                "{precision} is an inference format (its int8 GEMMs have no backward): train in fp32 or bf16, then \
                 track or evaluate the weights with --precision {precision}"
            )));
        }
        train.validate().map_err(|e| TrainError::Config {
            origin: "training options".into(),
            message: format!("[train] {e}"),
        })?;
        let refuse_existing = || refuse_existing_run(run_dir);
        refuse_existing()?;
        let mut config = config.clone();
        if stage == Stage::Foundation {
            // The foundation is the base tracker: the prompt machinery only exists from the prompt stage on.
            config.model.prompt.dcp = false;
        } else if !config.model.prompt.dcp {
            return Err(TrainError::Usage(
                "the prompt stage needs [model.prompt] dcp = true: without prompts there is nothing to train".into(),
            ));
        }
        match (&init, stage) {
            (Initialisation::Foundation(_), Stage::Foundation) => {
                return Err(TrainError::Usage(
                    "--foundation is for the prompt stage; initialise the foundation stage with --init-from or \
                     --from-scratch"
                        .into(),
                ))
            }
            (Initialisation::Scratch | Initialisation::Mae(_), Stage::Prompt) => {
                return Err(TrainError::Usage(
                    "the prompt stage starts from a trained foundation: pass --foundation PATH".into(),
                ))
            }
            _ => {}
        }
        let (varmap, _) = fresh_varmap_model_seeded(&config.model, &device, train.seed)?;
        match &init {
            Initialisation::Scratch => {}
            Initialisation::Mae(path) => {
                init_backbone_from_mae(&config.model, &varmap, path)?;
            }
            Initialisation::Foundation(path) => {
                load_into_varmap(&config.model, &varmap, path, MissingKeys::AllowPrompt)?;
            }
            Initialisation::Checkpoint(path) => {
                load_into_varmap(&config.model, &varmap, path, MissingKeys::Error)?;
            }
        }

        dcpt_io::create_dir_all(run_dir).map_err(|e| TrainError::io(run_dir, e))?;
        let lock = RunLock::acquire(run_dir)?;
        // Again under the lock: another process may have started in the folder meanwhile.
        refuse_existing()?;
        remove_partial_checkpoints(run_dir)?;
        let info = RunInfo {
            stage,
            data,
            init: init.describe(),
            device: device_name(&device),
            precision: options.precision,
            kernels: Some(options.kernels),
            skipped: serde_json::Value::Null,
        };
        write_json(&run_dir.join("run.json"), &info)?;
        write_resolved_config(run_dir, &config, &train, stage)?;
        write_atomic(&run_dir.join("train.jsonl"), b"")?;
        let state = TrainState {
            format: STATE_FORMAT.into(),
            stage,
            step: 0,
            epoch: 0,
            step_in_epoch: 0,
            samples_seen: 0,
            seed: train.seed,
            rng: RNG_KIND.into(),
        };
        Self::assemble(
            run_dir,
            config,
            train,
            stage,
            (device, options),
            varmap,
            state,
            lock,
        )
    }

    /// Continues the run in `run_dir` from its newest checkpoint (or from its start when none was written yet
    /// and the run has not moved). `epochs` may extend the run. The run keeps the precision and the kernels
    /// `run.json` records: other kernels are refused (they round differently, so the run would not continue
    /// exactly), and a bf16 run cannot continue where bf16 cannot run (neither AMX nor AVX-512 BF16).
    pub fn resume(
        run_dir: &Path,
        (device, kernels): (Device, Kernels),
        epochs: Option<usize>,
    ) -> Result<Self> {
        let info = read_run_info(run_dir)?;
        // The kernels first: a bf16 run asked to go on candle's kernels is refused for the kernels, which
        // is what was asked, not for bf16.
        if let Some(recorded) = info.kernels.filter(|&k| k != kernels) {
            return Err(TrainError::Usage(format!(
                "{} trains on the {recorded} kernels (run.json); continuing it on the {kernels} kernels would not \
                 resume it exactly (they round differently), so it continues on the {recorded} kernels only",
                run_dir.display()
            )));
        }
        let precision = PrecisionRequest::from(info.precision)
            .resolve_here(Workload::Training, kernels)
            .map_err(|e| {
                TrainError::Usage(format!(
                    "{} trains in {} (run.json), which cannot continue here: {e}",
                    run_dir.display(),
                    info.precision
                ))
            })?;
        let options = ModelOptions { kernels, precision };
        options.check_device(&device)?;
        let lock = RunLock::acquire(run_dir)?;
        remove_partial_checkpoints(run_dir)?;
        let config_path = run_dir.join("config.toml");
        let config = DcptConfig::from_toml_file(&config_path)?;
        let mut train =
            TrainConfig::from_config(&config, info.stage, &config_path.display().to_string())?;
        let checkpoint = latest_checkpoint(run_dir)?.ok_or_else(|| {
            TrainError::checkpoint(
                run_dir.join("checkpoints"),
                "no checkpoint to resume from (the run stopped before its first checkpoint); start it again with \
                 the command that created it (same --out): a folder without checkpoints may be started anew",
            )
        })?;
        let state: TrainState = read_json(&checkpoint.join("state.json"))?;
        if state.format != STATE_FORMAT || state.stage != info.stage {
            return Err(TrainError::checkpoint(
                checkpoint.join("state.json"),
                format!(
                    "not a {} checkpoint of this program ({} / {})",
                    info.stage, state.format, state.stage
                ),
            ));
        }
        if state.seed != train.seed {
            return Err(TrainError::checkpoint(
                checkpoint.join("state.json"),
                format!(
                    "seed {} differs from the config's {}; the run cannot continue exactly",
                    state.seed, train.seed
                ),
            ));
        }
        if let Some(e) = epochs {
            // The position is `state.epoch` whole epochs and `step_in_epoch` steps into the next: a run may end
            // where it stands only at an epoch's end, and cannot be taken back to before it.
            let reached = state.epoch + usize::from(state.step_in_epoch > 0);
            if e < reached.max(1) {
                return Err(TrainError::Usage(format!(
                    "--epochs {e} is fewer than the {reached} epoch(s) this run has reached (step {}): --epochs \
                     can only extend a run",
                    state.step
                )));
            }
            train.epochs = e;
            write_resolved_config(run_dir, &config, &train, info.stage)?;
        }
        let (varmap, _) = fresh_varmap_model(&config.model, &device)?;
        // Every tensor of the run's model, by name and shape, buffers included.
        let weights = checkpoint.join("weights.safetensors");
        load_into_varmap(&config.model, &varmap, &weights, MissingKeys::Error)?;
        let mut trainer = Self::assemble(
            run_dir,
            config,
            train,
            info.stage,
            (device, options),
            varmap,
            state,
            lock,
        )?;
        trainer
            .optimiser
            .load(&checkpoint.join("optimizer.safetensors"))?;
        trainer.last_checkpoint = Some(checkpoint);
        truncate_log(&run_dir.join("train.jsonl"), trainer.state.step)?;
        Ok(trainer)
    }

    #[allow(clippy::too_many_arguments)]
    fn assemble(
        run_dir: &Path,
        config: DcptConfig,
        train: TrainConfig,
        stage: Stage,
        (device, options): (Device, ModelOptions),
        varmap: VarMap,
        state: TrainState,
        lock: RunLock,
    ) -> Result<Self> {
        let (model, trainable) = build_stage_model(
            &config.model,
            &varmap,
            stage,
            train.backbone_lr_multiplier,
            &device,
            options,
        )?;
        let optimiser = AdamW::new(trainable, train.adamw())?;
        let rate = train.drop_path_rate.unwrap_or(config.model.drop_path_rate);
        let drop_path = drop_path_rates(config.model.depth, rate);
        Ok(Self {
            run_dir: run_dir.to_path_buf(),
            actor: Actor::new(model, stage, train.loss_weights),
            config,
            train,
            stage,
            device,
            varmap,
            optimiser,
            state,
            drop_path,
            progress: ProgressMode::Bar,
            stop: None,
            last_checkpoint: None,
            _lock: lock,
        })
    }

    /// Record in `run.json` what the data loaders and the sampler skipped (see [`RunInfo::skipped`]).
    pub fn record_skips(&self, skipped: serde_json::Value) -> Result<()> {
        let mut info = read_run_info(&self.run_dir)?;
        info.skipped = skipped;
        write_json(&self.run_dir.join("run.json"), &info)
    }

    pub fn set_progress(&mut self, mode: ProgressMode) {
        self.progress = mode;
    }

    /// A flag that, once set (by a Ctrl-C handler), makes the run checkpoint and return after the current step.
    pub fn set_stop_flag(&mut self, flag: Arc<AtomicBool>) {
        self.stop = Some(flag);
    }

    /// Whether the stop flag (Ctrl-C) has been raised.
    pub fn stop_requested(&self) -> bool {
        self.stop.as_ref().is_some_and(|f| f.load(Ordering::SeqCst))
    }

    pub fn model_config(&self) -> &ModelConfig {
        &self.config.model
    }

    pub fn config(&self) -> &DcptConfig {
        &self.config
    }

    pub fn train_config(&self) -> &TrainConfig {
        &self.train
    }

    pub fn stage(&self) -> Stage {
        self.stage
    }

    pub fn state(&self) -> &TrainState {
        &self.state
    }

    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    pub fn optimiser(&self) -> &AdamW {
        &self.optimiser
    }

    /// The kernels the model runs on.
    pub fn kernels(&self) -> Kernels {
        self.actor.model().kernels()
    }

    /// The number format of the model's block GEMMs (f32, or bf16 mixed precision).
    pub fn precision(&self) -> Precision {
        self.actor.model().precision()
    }

    pub fn run_dir(&self) -> &Path {
        &self.run_dir
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn last_checkpoint(&self) -> Option<&Path> {
        self.last_checkpoint.as_deref()
    }

    /// Trains until the configured number of epochs, or `max_steps` more optimiser steps when given (for tests
    /// and short trials; the position is checkpointed as on Ctrl-C).
    pub fn run(
        &mut self,
        source: &mut dyn BatchSource,
        max_steps: Option<u64>,
    ) -> Result<RunSummary> {
        let steps_per_epoch = self.train.steps_per_epoch();
        let accum = self.train.grad_accum_steps;
        let schedule = self.train.schedule();
        let mut log = open_log(&self.run_dir.join("train.jsonl"))?;
        let mut summary = RunSummary {
            outcome: RunOutcome::Finished {
                weights: self.run_dir.join("weights.safetensors"),
            },
            steps_run: 0,
            first_loss: None,
            last_loss: None,
            epoch_losses: Vec::new(),
            samples_per_s: 0.0,
        };
        let started = Instant::now();
        let mut samples_this_call = 0usize;

        while self.state.epoch < self.train.epochs {
            let epoch = self.state.epoch;
            let lr = schedule.lr(epoch);
            source.start_epoch(epoch, self.state.step_in_epoch * accum)?;
            let progress = EpochProgress::start(
                self.progress,
                format!("{} epoch {}/{}", self.stage, epoch + 1, self.train.epochs),
                steps_per_epoch,
                self.state.step_in_epoch,
                self.train.log_every,
            );
            let mut meter = EpochMeter::default();
            while self.state.step_in_epoch < steps_per_epoch {
                let t0 = Instant::now();
                let record = match self.step(source, epoch, lr) {
                    Ok(mut r) => {
                        r.samples_per_s =
                            self.train.effective_batch() as f64 / t0.elapsed().as_secs_f64();
                        r
                    }
                    Err(e) => {
                        progress.abandon();
                        return Err(e);
                    }
                };
                meter.add(
                    record.loss,
                    record.mean_iou,
                    self.train.effective_batch(),
                    t0.elapsed().as_secs_f64(),
                );
                samples_this_call += self.train.effective_batch();
                summary.steps_run += 1;
                summary.first_loss.get_or_insert(record.loss);
                summary.last_loss = Some(record.loss);
                append_record(&mut log, &self.run_dir, &record)?;
                progress.step(self.state.step_in_epoch, self.state.step, &meter, lr);

                let stop_requested = self.stop.as_ref().is_some_and(|f| f.load(Ordering::SeqCst));
                let budget_spent = max_steps.is_some_and(|m| summary.steps_run >= m);
                if (stop_requested || budget_spent) && self.state.step_in_epoch < steps_per_epoch {
                    sync_log(&log, &self.run_dir)?;
                    let checkpoint = self.save_checkpoint()?;
                    progress.finish(
                        &meter,
                        lr,
                        true,
                        &format!("(checkpoint {})", checkpoint.display()),
                    );
                    summary.outcome = RunOutcome::Interrupted { checkpoint };
                    summary.samples_per_s =
                        samples_this_call as f64 / started.elapsed().as_secs_f64();
                    return Ok(summary);
                }
            }
            self.state.epoch += 1;
            self.state.step_in_epoch = 0;
            sync_log(&log, &self.run_dir)?;
            let checkpoint = self.save_checkpoint()?;
            summary.epoch_losses.push(meter.mean_loss());
            progress.finish(&meter, lr, false, "");
            let stop_requested = self.stop.as_ref().is_some_and(|f| f.load(Ordering::SeqCst));
            let budget_spent = max_steps.is_some_and(|m| summary.steps_run >= m);
            if (stop_requested || budget_spent) && self.state.epoch < self.train.epochs {
                summary.outcome = RunOutcome::Interrupted { checkpoint };
                summary.samples_per_s = samples_this_call as f64 / started.elapsed().as_secs_f64();
                return Ok(summary);
            }
        }
        let weights = self.run_dir.join("weights.safetensors");
        save_varmap(&self.varmap, &weights)?;
        summary.outcome = RunOutcome::Finished { weights };
        summary.samples_per_s =
            samples_this_call as f64 / started.elapsed().as_secs_f64().max(1e-9);
        Ok(summary)
    }

    /// One optimiser step: `grad_accum_steps` forward/backward passes, clipping, AdamW.
    fn step(&mut self, source: &mut dyn BatchSource, epoch: usize, lr: f64) -> Result<StepRecord> {
        let accum = self.train.grad_accum_steps;
        let next_step = self.state.step + 1;
        let mut summed: Option<Vec<Option<Tensor>>> = None;
        let (mut loss, mut giou, mut l1, mut iou, mut degenerate) = (0.0, 0.0, 0.0, 0.0, 0usize);
        for micro in 0..accum {
            let batch = source.next_batch()?.to_device(&self.device)?;
            if batch.len() != self.train.batch_size {
                return Err(TrainError::Usage(format!(
                    "the data source gave a batch of {} pairs, the config asks for {}",
                    batch.len(),
                    self.train.batch_size
                )));
            }
            let stream = (self.state.step * accum as u64) + micro as u64;
            let masks = self.drop_path_masks(stream, batch.len())?;
            // Forward, loss and backward on a worker of the pool, the others kept polling it
            // (`dcpt_kernels::run_on_device`): the quickstart's prompt stage ran 1.06–1.13× as many samples a
            // second so (AMD EPYC Zen 5, 150-step runs alternated), with the same weights.
            let (actor, varmap) = (&self.actor, &self.varmap);
            let pass = run_on_device(&self.device, || -> Result<_> {
                let out = actor.forward(&batch, masks)?;
                let values = out.loss.values()?;
                if !values.total.is_finite() {
                    return Ok(Err(values.total));
                }
                apply_running_stats(varmap, &out.running_stats)?;
                let scaled = if accum > 1 {
                    out.loss.total.affine(1.0 / accum as f64, 0.0)?
                } else {
                    out.loss.total
                };
                Ok(Ok((values, scaled.backward()?)))
            })?;
            let (values, backward) =
                pass.map_err(|total| self.non_finite("loss", total, next_step, epoch))?;
            let grads = self.optimiser.gradients(&backward);
            summed = Some(match summed {
                None => grads,
                Some(acc) => acc
                    .into_iter()
                    .zip(grads)
                    .map(|(a, g)| match (a, g) {
                        (Some(a), Some(g)) => Ok(Some((a + g)?)),
                        (a, g) => Ok(a.or(g)),
                    })
                    .collect::<Result<Vec<_>>>()?,
            });
            let n = accum as f64;
            loss += values.total / n;
            giou += values.giou / n;
            l1 += values.l1 / n;
            iou += values.mean_iou / n;
            degenerate += values.degenerate as usize;
        }
        let grads = summed.unwrap_or_default();
        // Clipping's coefficient is applied inside the update, not as a scaled copy of every gradient.
        let (grad_norm, clip) = clip_coefficient(&grads, self.train.grad_clip_norm)?;
        if !grad_norm.is_finite() {
            return Err(self.non_finite("gradient norm", grad_norm, next_step, epoch));
        }
        let optimiser = &mut self.optimiser;
        run_on_device(&self.device, || {
            optimiser.step_with_grad_scale(&grads, lr, clip)
        })?;
        self.state.step = next_step;
        self.state.step_in_epoch += 1;
        self.state.samples_seen += self.train.effective_batch() as u64;
        Ok(StepRecord {
            step: next_step,
            epoch,
            lr,
            loss,
            loss_giou: giou,
            loss_l1: l1,
            mean_iou: iou,
            grad_norm,
            degenerate,
            samples_per_s: 0.0,
        })
    }

    fn drop_path_masks(
        &self,
        stream: u64,
        batch: usize,
    ) -> Result<Option<Vec<dcpt_model::DropPathScales>>> {
        if self.drop_path.iter().all(|&r| r <= 0.0) {
            return Ok(None);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.state.seed);
        rng.set_stream(stream);
        Ok(Some(draw_drop_path(
            &self.drop_path,
            batch,
            &mut rng,
            &self.device,
        )?))
    }

    fn non_finite(&self, what: &'static str, value: f64, step: u64, epoch: usize) -> TrainError {
        TrainError::NonFinite {
            what,
            value,
            step,
            epoch,
            last_checkpoint: self.last_checkpoint.clone(),
        }
    }

    /// Writes a checkpoint of the current position and prunes old ones; returns its directory.
    pub fn save_checkpoint(&mut self) -> Result<PathBuf> {
        let dir = self.run_dir.join("checkpoints");
        dcpt_io::create_dir_all(&dir).map_err(|e| TrainError::io(&dir, e))?;
        let name = format!("step-{:08}", self.state.step);
        let target = dir.join(&name);
        let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(|e| TrainError::io(&tmp, e))?;
        }
        dcpt_io::create_dir_all(&tmp).map_err(|e| TrainError::io(&tmp, e))?;
        let written = save_varmap(&self.varmap, &tmp.join("weights.safetensors"))
            .map_err(TrainError::from)
            .and_then(|()| self.optimiser.save(&tmp.join("optimizer.safetensors")))
            .and_then(|()| write_json(&tmp.join("state.json"), &self.state));
        if let Err(e) = written {
            // A full disk, typically: the half-written checkpoint goes (the next start would remove it anyway), so
            // that what is left is the last whole one.
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
        if target.exists() {
            std::fs::remove_dir_all(&target).map_err(|e| TrainError::io(&target, e))?;
        }
        std::fs::rename(&tmp, &target).map_err(|e| TrainError::io(&target, e))?;
        write_atomic(&dir.join("latest"), name.as_bytes())?;
        self.last_checkpoint = Some(target.clone());
        prune_checkpoints(&dir, self.train.keep_checkpoints)?;
        Ok(target)
    }
}

/// `run.json` of a run directory.
pub fn read_run_info(run_dir: &Path) -> Result<RunInfo> {
    let path = run_dir.join("run.json");
    if !path.is_file() {
        return Err(TrainError::Usage(format!(
            "{} is not a run directory (it has no run.json)",
            run_dir.display()
        )));
    }
    read_json(&path)
}

fn device_name(device: &Device) -> String {
    match device {
        Device::Cpu => "cpu".into(),
        Device::Cuda(_) => "cuda".into(),
        Device::Metal(_) => "metal".into(),
    }
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let mut text = serde_json::to_string_pretty(value)
        .map_err(|e| TrainError::checkpoint(path, format!("cannot encode: {e}")))?;
    text.push('\n');
    write_atomic(path, text.as_bytes())
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| {
        TrainError::checkpoint(
            path,
            format!("line {}, column {}: {e}", e.line(), e.column()),
        )
    })
}

/// `config.toml` of a run: the model as trained and the stage's complete recipe.
fn write_resolved_config(
    run_dir: &Path,
    config: &DcptConfig,
    train: &TrainConfig,
    stage: Stage,
) -> Result<()> {
    let path = run_dir.join("config.toml");
    let recipe =
        toml::Table::try_from(train).map_err(|e| TrainError::checkpoint(&path, e.to_string()))?;
    let mut train_table = toml::Table::new();
    train_table.insert(stage.to_string(), toml::Value::Table(recipe));
    let mut resolved = config.clone();
    resolved
        .other
        .insert("train".into(), toml::Value::Table(train_table));
    let text = format!(
        "# Resolved configuration of this run ({stage} stage), written by `dcpt train`.\n{}",
        resolved.to_toml_string()
    );
    write_atomic(&path, text.as_bytes())
}

/// The newest complete checkpoint directory: the one `latest` names, or else the highest step present.
pub fn latest_checkpoint(run_dir: &Path) -> Result<Option<PathBuf>> {
    let dir = run_dir.join("checkpoints");
    if let Ok(name) = std::fs::read_to_string(dir.join("latest")) {
        let candidate = dir.join(name.trim());
        if candidate.join("state.json").is_file() {
            return Ok(Some(candidate));
        }
    }
    Ok(list_checkpoints(&dir)?.pop())
}

fn list_checkpoints(dir: &Path) -> Result<Vec<PathBuf>> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(TrainError::io(dir, e)),
    };
    let mut found: Vec<PathBuf> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("step-"))
                && p.join("state.json").is_file()
        })
        .collect();
    found.sort();
    Ok(found)
}

fn prune_checkpoints(dir: &Path, keep: usize) -> Result<()> {
    let all = list_checkpoints(dir)?;
    let excess = all.len().saturating_sub(keep.max(1));
    for old in &all[..excess] {
        std::fs::remove_dir_all(old).map_err(|e| TrainError::io(old, e))?;
    }
    Ok(())
}

fn open_log(path: &Path) -> Result<std::fs::File> {
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| TrainError::io(path, e))
}

fn append_record(log: &mut std::fs::File, run_dir: &Path, record: &StepRecord) -> Result<()> {
    let path = run_dir.join("train.jsonl");
    let mut line =
        serde_json::to_string(record).map_err(|e| TrainError::checkpoint(&path, e.to_string()))?;
    line.push('\n');
    log.write_all(line.as_bytes())
        .map_err(|e| TrainError::io(&path, e))
}

/// The log on disk up to its last record, before a checkpoint is written: a power cut can then tear only
/// records past the checkpoint, which a resume drops ([`truncate_log`]).
fn sync_log(log: &std::fs::File, run_dir: &Path) -> Result<()> {
    log.sync_data()
        .map_err(|e| TrainError::io(run_dir.join("train.jsonl"), e))
}

/// Drops log records past `step` (written after the checkpoint a run resumes from), atomically. A last line
/// cut short (no line end: a write stopped by a full disk or a power cut) is one of those, as the log is
/// synced before every checkpoint; a damaged line anywhere else is an error.
fn truncate_log(path: &Path, step: u64) -> Result<()> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
        Err(e) => return Err(TrainError::io(path, e)),
    };
    let torn_tail = !text.is_empty() && !text.ends_with('\n');
    let lines: Vec<&str> = text.lines().collect();
    let mut kept = String::with_capacity(text.len());
    for (i, line) in lines.iter().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let record: StepRecord = match serde_json::from_str(line) {
            Ok(r) => r,
            Err(_) if torn_tail && i + 1 == lines.len() => break,
            Err(e) => {
                return Err(TrainError::checkpoint(
                    path,
                    format!("line {}: not a step record: {e}", i + 1),
                ))
            }
        };
        if record.step <= step {
            kept.push_str(line);
            kept.push('\n');
        }
    }
    write_atomic(path, kept.as_bytes())
}

/// Reads `train.jsonl` back.
pub fn read_log(path: &Path) -> Result<Vec<StepRecord>> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| TrainError::checkpoint(path, format!("line {}: {e}", i + 1)))
        })
        .collect()
}
