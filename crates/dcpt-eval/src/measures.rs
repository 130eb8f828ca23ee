//! The one-pass evaluation measures of pytracking (SPEC §7), with which the paper's numbers were made.
//!
//! Per sequence a prediction is cleaned against its annotation, then per-frame overlap, centre error and
//! normalised centre error are computed; curves count the frames under each threshold and a benchmark averages
//! the curves over its sequences.

use serde::{Deserialize, Serialize};

pub use dcpt_data::bbox::BoxXywh;

/// How invalid frames (an annotation row that is NaN or has w or h ≤ 0) count, as in pytracking's analysis.
/// In both kinds such a frame has IoU −1 (a miss in every success threshold) and normalised error −1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum DatasetKind {
    /// pytracking's `uav` (UAV123, UAVDark135, DarkTrack2021, NAT2021(-L)): an invalid frame has centre error −1,
    /// so it counts as a hit in the precision curve.
    Uav,
    /// Every other pytracking dataset (`otb`, ...): an invalid frame has centre error +∞ (a miss). pytracking
    /// itself stops on NaN rows here ("NaNs in annotation"); we score them as the invalid frames its rules make
    /// of them (docs/SPEC.md §7).
    Other,
}

/// Number of success-curve points: overlap thresholds 0, 0.05, ..., 1.
pub const OVERLAP_STEPS: usize = 21;
/// Number of precision-curve points: centre thresholds 0, 1, ..., 50 px.
pub const CENTER_STEPS: usize = 51;
/// Number of normalised-precision points: thresholds 0, 0.01, ..., 0.5.
pub const CENTER_NORM_STEPS: usize = 51;
/// Index of 20 px in the precision curve.
pub const PRECISION_AT: usize = 20;
/// Index of 0.2 in the normalised-precision curve.
pub const NORM_PRECISION_AT: usize = 20;

/// The thresholds of the three curves, as pytracking builds them (`arange`: start + i·step).
pub fn overlap_thresholds() -> Vec<f64> {
    (0..OVERLAP_STEPS).map(|i| i as f64 * 0.05).collect()
}

pub fn center_thresholds() -> Vec<f64> {
    (0..CENTER_STEPS).map(|i| i as f64).collect()
}

pub fn center_norm_thresholds() -> Vec<f64> {
    (0..CENTER_NORM_STEPS).map(|i| i as f64 / 100.0).collect()
}

/// Why a prediction could not be scored; `row` is 0-based (the results file's line is `row + 1`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MeasureError {
    #[error("the annotation has no rows")]
    EmptyAnnotation,
    #[error("the prediction has no rows")]
    EmptyPrediction,
    #[error("prediction row {} is NaN", row + 1)]
    NanPrediction { row: usize },
    #[error("prediction row {} has a negative size", row + 1)]
    NegativeSize { row: usize },
    #[error("no annotation row is valid (every row is NaN or has w or h ≤ 0), so the sequence has no frames to score")]
    NoValidFrames,
    #[error("the overlap of frame {} is NaN: the annotation row has a NaN coordinate with a positive size, or a coordinate is infinite (pytracking stops here too: \"Nans in calculated overlap\")", row + 1)]
    NanOverlap { row: usize },
}

/// Per-frame errors of one sequence, all of the annotation's length.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceErrors {
    pub kind: DatasetKind,
    /// IoU with inclusive pixel corners; −1 on invalid frames.
    pub overlap: Vec<f64>,
    /// Centre distance in pixels; −1 (UAV kind) or +∞ (others) on invalid frames.
    pub center: Vec<f64>,
    /// Centre distance after dividing both centres by the annotation's size; −1 on invalid frames.
    pub center_norm: Vec<f64>,
    /// Both annotated sizes > 0 (false for NaN rows).
    pub valid: Vec<bool>,
}

/// Clean a prediction against its annotation the way pytracking does before measuring (SPEC §7).
pub fn clean_prediction(pred: &[BoxXywh], anno: &[BoxXywh]) -> Result<Vec<BoxXywh>, MeasureError> {
    if anno.is_empty() {
        return Err(MeasureError::EmptyAnnotation);
    }
    if pred.is_empty() {
        return Err(MeasureError::EmptyPrediction);
    }
    for (row, p) in pred.iter().enumerate() {
        if p.iter().any(|v| v.is_nan()) {
            return Err(MeasureError::NanPrediction { row });
        }
        if p[2] < 0.0 || p[3] < 0.0 {
            return Err(MeasureError::NegativeSize { row });
        }
    }
    let mut pred: Vec<BoxXywh> = pred.to_vec();
    // Zero-size predictions are replaced in order, so a run of them all take the last non-zero box. Rows beyond
    // the annotation are cut below, so they need no replacement.
    for i in 1..pred.len().min(anno.len()) {
        let zero = pred[i][2] == 0.0 || pred[i][3] == 0.0;
        if zero && !anno[i].iter().any(|v| v.is_nan()) {
            pred[i] = pred[i - 1];
        }
    }
    pred.resize(anno.len(), [0.0; 4]);
    pred[0] = anno[0];
    Ok(pred)
}

fn centre(b: &BoxXywh) -> [f64; 2] {
    [b[0] + 0.5 * (b[2] - 1.0), b[1] + 0.5 * (b[3] - 1.0)]
}

/// IoU of two boxes with inclusive pixel corners (a box of width w covers pixels x .. x + w − 1). A NaN
/// coordinate gives NaN, as torch's elementwise max, min and clamp in pytracking's `calc_iou_overlap` do
/// (`f64::max` and `min` would drop it and score such a frame as if the coordinate were not there).
pub fn iou(p: &BoxXywh, a: &BoxXywh) -> f64 {
    let tl = [max_nan(p[0], a[0]), max_nan(p[1], a[1])];
    let br = [
        min_nan(p[0] + p[2] - 1.0, a[0] + a[2] - 1.0),
        min_nan(p[1] + p[3] - 1.0, a[1] + a[3] - 1.0),
    ];
    let inter = max_nan(br[0] - tl[0] + 1.0, 0.0) * max_nan(br[1] - tl[1] + 1.0, 0.0);
    let union = p[2] * p[3] + a[2] * a[3] - inter;
    inter / union
}

/// `a.max(b)`, NaN if either is.
fn max_nan(a: f64, b: f64) -> f64 {
    if a.is_nan() || b.is_nan() {
        f64::NAN
    } else {
        a.max(b)
    }
}

/// `a.min(b)`, NaN if either is.
fn min_nan(a: f64, b: f64) -> f64 {
    if a.is_nan() || b.is_nan() {
        f64::NAN
    } else {
        a.min(b)
    }
}

/// Centre error in pixels.
pub fn center_error(p: &BoxXywh, a: &BoxXywh) -> f64 {
    let (cp, ca) = (centre(p), centre(a));
    ((cp[0] - ca[0]).powi(2) + (cp[1] - ca[1]).powi(2)).sqrt()
}

/// Centre error with both centres divided by the annotation's size.
pub fn center_error_normalised(p: &BoxXywh, a: &BoxXywh) -> f64 {
    let (cp, ca) = (centre(p), centre(a));
    let dx = cp[0] / a[2] - ca[0] / a[2];
    let dy = cp[1] / a[3] - ca[1] / a[3];
    (dx * dx + dy * dy).sqrt()
}

/// The per-frame errors of a sequence (pytracking's `calc_seq_err_robust`).
pub fn sequence_errors(
    pred: &[BoxXywh],
    anno: &[BoxXywh],
    kind: DatasetKind,
) -> Result<SequenceErrors, MeasureError> {
    let pred = clean_prediction(pred, anno)?;
    let n = anno.len();
    let mut errors = SequenceErrors {
        kind,
        overlap: Vec::with_capacity(n),
        center: Vec::with_capacity(n),
        center_norm: Vec::with_capacity(n),
        valid: Vec::with_capacity(n),
    };
    let invalid_center = match kind {
        DatasetKind::Uav => -1.0,
        DatasetKind::Other => f64::INFINITY,
    };
    for (row, (p, a)) in pred.iter().zip(anno).enumerate() {
        let valid = dcpt_data::bbox::has_positive_size(a);
        errors.valid.push(valid);
        if valid {
            let o = iou(p, a);
            if o.is_nan() {
                return Err(MeasureError::NanOverlap { row });
            }
            errors.overlap.push(o);
            errors.center.push(center_error(p, a));
            errors.center_norm.push(center_error_normalised(p, a));
        } else {
            errors.overlap.push(-1.0);
            errors.center.push(invalid_center);
            errors.center_norm.push(-1.0);
        }
    }
    if errors.valid_frames() == 0 {
        return Err(MeasureError::NoValidFrames);
    }
    Ok(errors)
}

impl SequenceErrors {
    /// The curves' denominator: every annotated frame, in every kind (pytracking's `seq_length` with its
    /// default `exclude_invalid_frames=False`, which its benchmark scripts use).
    pub fn frames_scored(&self) -> usize {
        self.valid.len()
    }

    /// Annotation rows that are valid (both sizes > 0).
    pub fn valid_frames(&self) -> usize {
        self.valid.iter().filter(|&&v| v).count()
    }

    /// Annotation rows that are NaN or have w or h ≤ 0.
    pub fn invalid_frames(&self) -> usize {
        self.valid.iter().filter(|&&v| !v).count()
    }
}

/// The three curves of one sequence as fractions of its frames (0..1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Curves {
    pub success: Vec<f64>,
    pub precision: Vec<f64>,
    pub norm_precision: Vec<f64>,
}

/// Headline scores in percent.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Scores {
    pub success_auc: f64,
    pub precision_20px: f64,
    #[serde(rename = "norm_precision_0.2")]
    pub norm_precision_02: f64,
}

impl Curves {
    /// Curves of one sequence: success counts IoU > t, the precisions count error ≤ t, over
    /// [`SequenceErrors::frames_scored`] frames.
    pub fn from_errors(errors: &SequenceErrors) -> Self {
        let n = errors.frames_scored() as f64;
        let count_above =
            |values: &[f64], t: f64| values.iter().filter(|&&v| v > t).count() as f64 / n;
        let count_within =
            |values: &[f64], t: f64| values.iter().filter(|&&v| v <= t).count() as f64 / n;
        Self {
            success: overlap_thresholds()
                .into_iter()
                .map(|t| count_above(&errors.overlap, t))
                .collect(),
            precision: center_thresholds()
                .into_iter()
                .map(|t| count_within(&errors.center, t))
                .collect(),
            norm_precision: center_norm_thresholds()
                .into_iter()
                .map(|t| count_within(&errors.center_norm, t))
                .collect(),
        }
    }

    /// The mean curve over sequences (each sequence weighs the same, whatever its length).
    pub fn mean(curves: &[Curves]) -> Option<Self> {
        if curves.is_empty() {
            return None;
        }
        let k = curves.len() as f64;
        let avg = |pick: fn(&Curves) -> &Vec<f64>| {
            let len = pick(&curves[0]).len();
            (0..len)
                .map(|i| curves.iter().map(|c| pick(c)[i]).sum::<f64>() / k)
                .collect::<Vec<f64>>()
        };
        Some(Self {
            success: avg(|c| &c.success),
            precision: avg(|c| &c.precision),
            norm_precision: avg(|c| &c.norm_precision),
        })
    }

    /// The curves in percent.
    pub fn percent(&self) -> Self {
        let p = |v: &Vec<f64>| v.iter().map(|x| x * 100.0).collect();
        Self {
            success: p(&self.success),
            precision: p(&self.precision),
            norm_precision: p(&self.norm_precision),
        }
    }

    /// Success AUC (mean of the success curve), precision at 20 px and normalised precision at 0.2, in percent.
    pub fn scores(&self) -> Scores {
        let auc = self.success.iter().sum::<f64>() / self.success.len() as f64;
        Scores {
            success_auc: auc * 100.0,
            precision_20px: self.precision[PRECISION_AT] * 100.0,
            norm_precision_02: self.norm_precision[NORM_PRECISION_AT] * 100.0,
        }
    }
}
