//! Training and benchmark data for DCPT (SPEC §5, §6, §8).
//!
//! The split follows pytracking/OSTrack: `datasets` read sequences as they ship, `sampler` draws template/search
//! frame pairs, `processing` turns a pair into jittered, augmented crops, `loader` batches them on worker threads.
//! `crop` is the crop of SPEC §5 shared with the tracker, `tensor` the image normalisation of SPEC §2.

pub mod crop;
pub mod datasets;
pub mod error;
pub mod tensor;

pub use crop::{crop_target, map_box_from_crop, map_box_to_crop, Crop};
pub use datasets::{dataset_from_spec, Dataset, LoadReport, Sequence, SequenceDataset};
pub use error::{DataError, Result};
pub use tensor::{image_to_tensor, images_to_tensor, IMAGENET_MEAN, IMAGENET_STD};
