//! Evaluation of DCPT on the night-time UAV benchmarks (SPEC §5, §7, §8; `SPEC` is `docs/SPEC.md`).
//!
//! The split mirrors pytracking: `benchmarks` read the datasets as they ship, `tracker` runs the one-pass
//! procedure over any [`tracker::BoxPredictor`], `results` stores its output, `measures` and `analysis` score
//! result folders, `plots` draws the curves.

pub mod analysis;
pub mod benchmarks;
pub mod error;
pub mod manifest;
pub mod measures;
pub mod model_predictor;
pub mod plots;
pub mod render;
pub mod results;
pub mod tracker;

pub use analysis::{score_trackers, Report, SequenceNote, TrackerReport};
pub use benchmarks::{Benchmark, BenchmarkKind, SequenceInfo};
pub use error::{EvalError, Result};
pub use manifest::{EvalManifest, FolderState};
pub use measures::{BoxXywh, Curves, DatasetKind, Scores};
pub use model_predictor::{tracker_params, DcptPredictor};
pub use results::ResultDir;
pub use tracker::{BoxPredictor, Tracker, TrackerParams};
