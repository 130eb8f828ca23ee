//! Scores of one tracked sequence whose frames are a selection of a source (every N-th, from a start): the
//! ground truth row of each tracked frame is picked by the frame's index in the source.

use crate::measures::{
    center_error, sequence_errors, BoxXywh, Curves, DatasetKind, MeasureError, Scores,
};

/// The measures of the tracked frames that the ground truth covers.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackedFrameScores {
    /// Frames scored: the tracked frames up to the first one beyond the ground truth's rows.
    pub scored: usize,
    pub scores: Scores,
    /// Centre location error in pixels of each scored frame, `None` where its annotation is not valid.
    pub center_error: Vec<Option<f64>>,
}

impl TrackedFrameScores {
    /// Scored frames with a valid annotation.
    pub fn annotated(&self) -> usize {
        self.center_error.iter().flatten().count()
    }

    /// Annotated frames whose centre error is at most `threshold` pixels.
    pub fn within(&self, threshold: f64) -> usize {
        self.center_error
            .iter()
            .flatten()
            .filter(|&&e| e <= threshold)
            .count()
    }
}

/// Score `boxes` (tracked at source frames `indices`, in order) against `ground_truth` (row i is source frame
/// i) with pytracking's one-pass measures of `kind`; `None` when the ground truth has no row for the first
/// tracked frame.
pub fn score_tracked_frames(
    indices: &[usize],
    boxes: &[BoxXywh],
    ground_truth: &[BoxXywh],
    kind: DatasetKind,
) -> Result<Option<TrackedFrameScores>, MeasureError> {
    let scored = indices
        .iter()
        .take_while(|&&i| i < ground_truth.len())
        .count();
    if scored == 0 {
        return Ok(None);
    }
    let pred = &boxes[..scored];
    let anno: Vec<BoxXywh> = indices[..scored].iter().map(|&i| ground_truth[i]).collect();
    let errors = sequence_errors(pred, &anno, kind)?;
    let scores = Curves::from_errors(&errors).scores();
    let center_error = pred
        .iter()
        .zip(&anno)
        .zip(&errors.valid)
        .map(|((p, a), &valid)| valid.then(|| center_error(p, a)))
        .collect();
    Ok(Some(TrackedFrameScores {
        scored,
        scores,
        center_error,
    }))
}
