//! Evaluation of DCPT on the night-time UAV benchmarks (SPEC §5, §7, §8; `SPEC` is `docs/SPEC.md`).
//!
//! The split mirrors pytracking: `benchmarks` read the datasets as they ship, `tracker` runs the one-pass
//! procedure over any [`tracker::BoxPredictor`], [`eval_run`] loads the DCPT tracker and decides whether a results
//! folder is resumed, `results` stores its output, `measures`, [`frame_scores`] and `analysis` score sequences and
//! result folders, `plots` draws the curves and `render` draws boxes onto frames.
//!
//! It knows the model (through `dcpt-model`'s public API) and the data crate; it knows nothing of video files or
//! of the command line.
//!
//! ```
//! use dcpt_eval::measures::{sequence_errors, Curves, DatasetKind};
//!
//! // A prediction 2 px off the annotation in every frame; frame 0 is the initial box.
//! let anno = vec![[10.0, 10.0, 40.0, 30.0]; 5];
//! let pred: Vec<[f64; 4]> = anno.iter().map(|b| [b[0] + 2.0, b[1], b[2], b[3]]).collect();
//! let errors = sequence_errors(&pred, &anno, DatasetKind::Uav)?;
//! let scores = Curves::from_errors(&errors).scores();
//! assert_eq!(scores.precision_20px, 100.0);
//! assert!(scores.success_auc > 80.0);
//! # Ok::<(), dcpt_eval::measures::MeasureError>(())
//! ```

pub mod analysis;
pub mod benchmarks;
pub mod error;
pub mod eval_run;
mod font;
pub mod frame_scores;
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
pub use eval_run::{
    check_tracker_name, default_tracker_name, discover_trackers, load_tracker, plan_result_dir,
    prepare_result_dir, tracker_names, Preparation,
};
pub use frame_scores::{score_tracked_frames, TrackedFrameScores};
pub use manifest::{EvalManifest, FolderState, SequenceData, SequenceRecord, TrackPlan};
pub use measures::{BoxXywh, Curves, DatasetKind, Scores};
pub use model_predictor::{tracker_params, DcptPredictor};
pub use results::ResultDir;
pub use tracker::{BoxPredictor, Tracker, TrackerParams};
