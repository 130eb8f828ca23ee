//! Training of DCPT (SPEC §6; `SPEC` is `docs/SPEC.md`): the box loss, an AdamW whose state is checkpointed,
//! and the two-stage trainer (foundation on daytime data, then the darkness clue prompts on night data with the
//! foundation frozen).
//!
//! The split follows pytracking/OSTrack: `loss` is the objective, `actor` runs the network and the objective on
//! one batch, `optim` holds the optimiser, gradient clipping and the learning-rate schedule, `trainer` owns the
//! loop, the run directory and its checkpoints; `memory` sets how the training process keeps freed memory.
//!
//! It knows the model, the data crate and `dcpt-io`; nothing of evaluation, video or the command line.
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use dcpt_train::{box_loss, LossWeights};
//!
//! // A predicted box (centre/size, normalised) equal to the ground truth (corner/size): both terms vanish.
//! let pred = Tensor::new(&[[0.5f32, 0.5, 0.2, 0.2]], &Device::Cpu)?;
//! let gt = Tensor::new(&[[0.4f32, 0.4, 0.2, 0.2]], &Device::Cpu)?;
//! let loss = box_loss(&pred, &gt, LossWeights::default())?.values()?;
//! assert!(loss.total.abs() < 1e-5 && (loss.mean_iou - 1.0).abs() < 1e-5);
//! # Ok::<(), dcpt_train::TrainError>(())
//! ```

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
