//! Training and benchmark data for DCPT (SPEC §5, §6, §8; `SPEC` is `docs/SPEC.md`).
//!
//! The split follows pytracking/OSTrack: [`datasets`] read sequences as they ship, [`sampler`] draws
//! template/search frame pairs, [`benchmarks`] is the one reader of the OTB-style evaluation layouts,
//! [`processing`] turns a pair into jittered, augmented crops, [`loader`] batches them on worker threads. [`crop`]
//! is the crop of SPEC §5 shared with the tracker, [`tensor`] the image normalisation of SPEC §2, [`synth`] writes
//! generated datasets in the real formats. Below them all: [`bbox`], the workspace's one box type and its validity
//! rule, [`box_rows`], the one parser of box text files, [`image_io`], the strict image reader and the PNG
//! writer, and [`listing`], the directory listings of frames (in natural order) and sequences.
//!
//! It knows no model: it depends on `dcpt-io` only, and `dcpt-eval`, `dcpt-train`, `dcpt-video` build on it.
//!
//! ```
//! use dcpt_data::{bbox, box_rows::parse_box_rows, crop_target};
//! use image::{Rgb, RgbImage};
//! use std::path::Path;
//!
//! let rows = parse_box_rows("10,20,30,40\nNaN,NaN,NaN,NaN\n", Path::new("groundtruth.txt"))?;
//! assert!(bbox::is_valid(&rows[0]) && !bbox::is_valid(&rows[1]));
//!
//! // The search crop of SPEC §5: a square of 4 × sqrt(w·h) around the box, resized to 64 pixels.
//! let frame = RgbImage::from_pixel(160, 120, Rgb([90, 90, 90]));
//! let crop = crop_target(&frame, rows[0], 4.0, 64)?;
//! assert_eq!(crop.image.dimensions(), (64, 64));
//! # Ok::<(), dcpt_data::DataError>(())
//! ```

pub mod bbox;
pub mod benchmarks;
pub mod box_rows;
pub mod crop;
pub mod datasets;
pub mod error;
pub mod image_io;
pub mod listing;
pub mod loader;
pub mod night;
pub mod processing;
pub mod sampler;
pub mod synth;
pub mod tensor;

pub use bbox::BoxXywh;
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
