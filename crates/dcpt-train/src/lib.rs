//! Training of DCPT (SPEC §6; `SPEC` is `docs/SPEC.md`): the box loss, an AdamW whose state is checkpointed,
//! and the two-stage trainer (foundation on daytime data, then the darkness clue prompts on night data with the
//! foundation frozen).
//!
//! The split follows pytracking/OSTrack: `loss` is the objective, `actor` runs the network and the objective on
//! one batch, `optim` holds the optimiser, gradient clipping and the learning-rate schedule, `trainer` owns the
//! loop, the run directory and its checkpoints; `memory` sets how the training process keeps freed memory.

pub mod actor;
pub mod config;
pub mod data;
pub mod error;
pub mod interrupt;
pub mod io;
pub mod loss;
pub mod memory;
pub mod optim;
pub mod progress;
pub mod trainer;

pub use actor::{build_stage_model, Actor, TrainBatch};
pub use config::TrainConfig;
pub use data::{DataSpec, LoaderSource};
pub use error::{Result, TrainError};
pub use loss::{box_loss, BoxLoss, LossValues, LossWeights};
pub use optim::{clip_coefficient, clip_grad_norm, AdamW, AdamWConfig, StepDecay, TrainableParam};
pub use progress::ProgressMode;
pub use trainer::{
    BatchSource, Initialisation, RunInfo, RunOutcome, RunSummary, StepRecord, TrainState, Trainer,
};
