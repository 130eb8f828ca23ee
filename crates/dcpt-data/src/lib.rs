//! Training and benchmark data for DCPT (SPEC §5, §6, §8; `SPEC` is `docs/SPEC.md`).
//!
//! The split follows pytracking/OSTrack: [`datasets`] read sequences as they ship, [`sampler`] draws
//! template/search frame pairs, [`benchmarks`] is the one reader of the OTB-style evaluation layouts, [`processing`] turns a pair into jittered, augmented crops, [`loader`] batches
//! them on worker threads. [`crop`] is the crop of SPEC §5 shared with the tracker, [`tensor`] the image
//! normalisation of SPEC §2, [`synth`] writes generated datasets in the real formats.

pub mod benchmarks;
pub mod crop;
pub mod datasets;
pub mod error;
pub mod image_io;
pub mod loader;
pub mod processing;
pub mod sampler;
pub mod synth;
pub mod tensor;

pub use crop::{crop_target, crop_window, map_box_from_crop, map_box_to_crop, Crop, CropWindow};
pub use datasets::{
    dataset_from_spec, dataset_stats, Dataset, DatasetStats, Frames, LoadReport, Sequence,
    SequenceDataset,
};
pub use error::{DataError, Result};
pub use loader::{Batch, EpochIter, Loader};
pub use processing::ProcessingConfig;
pub use sampler::{FrameDraw, PairSampler};
pub use tensor::{image_to_tensor, images_to_tensor, IMAGENET_MEAN, IMAGENET_STD};
