//! DCPT (Darkness Clue-Prompted Tracking, ICRA 2024) in candle: the one-stream ViT tracker with a corner
//! head, darkness clue prompter blocks at every layer and the two gated-feature-aggregation gates, under the
//! official parameter names so that the authors' checkpoints load directly. See `docs/SPEC.md` §1–§4 (every
//! `SPEC §N` in this workspace's comments is a section of `docs/SPEC.md`).

pub mod backbone;
pub mod checkpoint;
pub mod config;
pub mod dcp;
pub mod error;
pub mod gates;
pub mod head;
pub mod init;
pub mod model;
pub mod ops;
pub mod params;
pub mod pos_embed;
pub mod reference;
pub mod vit;

pub use checkpoint::{
    load_model, load_model_on, load_model_with_kernels, load_model_with_options, MissingKeys,
};
pub use config::{DcptConfig, ModelConfig, PromptConfig, TrackerConfig};
pub use dcpt_kernels::{
    parse_device, Compute, ComputeRequest, Kernels, ModelOptions, Precision, PrecisionRequest,
};
pub use error::{ModelError, Result};
pub use head::BatchNormMode;
pub use model::{Dcpt, DcptOutput, ForwardOptions};
pub use params::Stage;
pub use vit::DropPathScales;
