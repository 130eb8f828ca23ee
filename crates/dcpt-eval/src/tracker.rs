//! The one-pass tracker of SPEC §5: template cut once from the first frame, then per frame a search crop around
//! the previous state, a box prediction, the box mapped back to the image and clipped. No cosine window, no
//! template update.

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor};
use dcpt_data::{crop_target, image_to_tensor};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::benchmarks::Benchmark;
use crate::error::{EvalError, Result};
use crate::manifest::{EvalManifest, SequenceRecord, TrackPlan};
use crate::measures::BoxXywh;
use crate::results::ResultDir;

/// A model the tracker drives: it keeps the template and predicts a box for each search crop.
pub trait BoxPredictor {
    /// Store the template crop `(1, 3, Z, Z)`, normalised.
    fn set_template(&mut self, template: &Tensor) -> Result<()>;
    /// Normalised `(cx, cy, w, h)` of the target in search-crop coordinates, for a `(1, 3, X, X)` crop.
    fn predict(&mut self, search: &Tensor) -> Result<[f32; 4]>;
    /// Where crops are put as tensors.
    fn device(&self) -> &Device;
}

/// Crop factors and sizes (SPEC §5; the paper's defaults).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackerParams {
    pub template_factor: f64,
    pub template_size: u32,
    pub search_factor: f64,
    pub search_size: u32,
}

impl Default for TrackerParams {
    fn default() -> Self {
        Self {
            template_factor: 2.0,
            template_size: 128,
            search_factor: 4.0,
            search_size: 256,
        }
    }
}

/// Clip margin of the state, in pixels.
pub const CLIP_MARGIN: f64 = 10.0;

/// Map a prediction in search-crop coordinates back to the image: sizes scale by `search_size / resize_factor`,
/// the centre is shifted by the crop's offset, `cx_prev − ½·search_size / resize_factor`.
pub fn map_box_back(
    pred_cxcywh: [f32; 4],
    prev: BoxXywh,
    resize_factor: f64,
    search_size: u32,
) -> BoxXywh {
    let scale = search_size as f64 / resize_factor;
    let [cx, cy, w, h] = pred_cxcywh.map(|v| v as f64 * scale);
    let half_side = 0.5 * scale;
    let cx_prev = prev[0] + 0.5 * prev[2];
    let cy_prev = prev[1] + 0.5 * prev[3];
    let cx_real = cx + (cx_prev - half_side);
    let cy_real = cy + (cy_prev - half_side);
    [cx_real - 0.5 * w, cy_real - 0.5 * h, w, h]
}

/// Keep a box inside a `width × height` image with at least `margin` pixels of it visible and a size of at least
/// `margin`: `x1 = min(max(0, x1), W − m)`, `x2 = min(max(m, x1 + w), W)` with the original `x1`, `w = max(m,
/// x2 − x1)` (same for y).
pub fn clip_box(b: BoxXywh, height: f64, width: f64, margin: f64) -> BoxXywh {
    let [x1, y1, w, h] = b;
    let (x2, y2) = (x1 + w, y1 + h);
    let x1 = x1.max(0.0).min(width - margin);
    let x2 = x2.max(margin).min(width);
    let y1 = y1.max(0.0).min(height - margin);
    let y2 = y2.max(margin).min(height);
    [x1, y1, margin.max(x2 - x1), margin.max(y2 - y1)]
}

/// SPEC §5's tracker over a [`BoxPredictor`].
pub struct Tracker<P> {
    predictor: P,
    params: TrackerParams,
    state: Option<BoxXywh>,
}

impl<P: BoxPredictor> Tracker<P> {
    pub fn new(predictor: P, params: TrackerParams) -> Self {
        Self {
            predictor,
            params,
            state: None,
        }
    }

    pub fn params(&self) -> &TrackerParams {
        &self.params
    }

    pub fn predictor(&self) -> &P {
        &self.predictor
    }

    /// The current state (the last output box), once initialised.
    pub fn state(&self) -> Option<BoxXywh> {
        self.state
    }

    /// Cut the template around the initial box of the first frame.
    pub fn initialize(&mut self, frame: &RgbImage, init: BoxXywh) -> Result<()> {
        if !dcpt_data::bbox::is_valid(&init) {
            return Err(EvalError::Invalid(format!(
                "initial box {init:?} needs finite values and a positive size"
            )));
        }
        let crop = crop_target(
            frame,
            init,
            self.params.template_factor,
            self.params.template_size,
        )?;
        let template = image_to_tensor(&crop.image, self.predictor.device())?;
        self.predictor.set_template(&template)?;
        self.state = Some(init);
        Ok(())
    }

    /// Track one frame: the new state, which is also the frame's output box.
    pub fn track(&mut self, frame: &RgbImage) -> Result<BoxXywh> {
        let prev = self
            .state
            .ok_or_else(|| EvalError::Invalid("track called before initialize".into()))?;
        let p = self.params;
        let crop = crop_target(frame, prev, p.search_factor, p.search_size)?;
        let search = image_to_tensor(&crop.image, self.predictor.device())?;
        let pred = self.predictor.predict(&search)?;
        if !pred.iter().all(|v| v.is_finite()) {
            // Clipping would turn it into a box at the frame's edge that looks like a result.
            return Err(EvalError::Predictor(format!(
                "the network's box for this frame is not finite: {pred:?} (a NaN or infinite weight or \
                 activation)"
            )));
        }
        let mapped = map_box_back(pred, prev, crop.resize_factor, p.search_size);
        let (w, h) = frame.dimensions();
        let state = clip_box(mapped, h as f64, w as f64, CLIP_MARGIN);
        self.state = Some(state);
        Ok(state)
    }
}

/// The output of one sequence: a box per frame (frame 0 is the initial box) and per-frame seconds (frame 0's is
/// the initialisation).
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceRun {
    pub boxes: Vec<BoxXywh>,
    pub times: Vec<f64>,
}

impl SequenceRun {
    /// Frames per second of the tracking steps (frame 0, the initialisation, excluded when there are others).
    pub fn fps(&self) -> f64 {
        let steps = if self.times.len() > 1 {
            &self.times[1..]
        } else {
            &self.times[..]
        };
        let total: f64 = steps.iter().sum();
        if total > 0.0 {
            steps.len() as f64 / total
        } else {
            f64::INFINITY
        }
    }
}

/// Read a frame as RGB, strictly: a truncated or corrupt image is an error naming the frame
/// ([`dcpt_data::image_io`]), never a grey frame.
pub fn load_frame(path: &Path) -> Result<RgbImage> {
    Ok(dcpt_data::image_io::read_rgb(path)?)
}

/// Track a list of frame files from `init`; `on_frame` is called after each frame with its index.
pub fn track_frames<P: BoxPredictor>(
    tracker: &mut Tracker<P>,
    frames: &[PathBuf],
    init: BoxXywh,
    mut on_frame: impl FnMut(usize),
) -> Result<SequenceRun> {
    let first = frames
        .first()
        .ok_or_else(|| EvalError::Invalid("no frames to track".into()))?;
    let image = load_frame(first)?;
    let size = image.dimensions();
    let start = Instant::now();
    tracker.initialize(&image, init)?;
    let mut run = SequenceRun {
        boxes: vec![init],
        times: vec![start.elapsed().as_secs_f64()],
    };
    on_frame(0);
    for (i, path) in frames.iter().enumerate().skip(1) {
        let image = load_frame(path)?;
        // The state is a pixel position in the previous frame: a frame of another size is refused, not tracked.
        dcpt_data::image_io::check_same_size(first, size, path, image.dimensions())?;
        let start = Instant::now();
        let b = tracker.track(&image)?;
        run.times.push(start.elapsed().as_secs_f64());
        run.boxes.push(b);
        on_frame(i);
    }
    Ok(run)
}

/// What [`run_benchmark`] reports while it works.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Progress<'a> {
    /// A sequence whose results already exist.
    Skipped {
        sequence: &'a str,
    },
    Started {
        sequence: &'a str,
        frames: usize,
    },
    Frame {
        index: usize,
    },
    Finished {
        sequence: &'a str,
        fps: f64,
    },
    /// Something the user should know about a sequence (e.g. frames beyond its annotation, not tracked).
    Note {
        sequence: &'a str,
        message: &'a str,
    },
}

/// Which sequences [`run_benchmark`] tracked and which it found done.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunSummary {
    pub tracked: Vec<String>,
    pub skipped: Vec<String>,
}

/// A benchmark sequence as it would be tracked: its annotation, its frames (cut to the annotation, one size)
/// and the note about frames left over.
pub(crate) struct ReadSequence {
    pub anno: Vec<BoxXywh>,
    pub frames: Vec<PathBuf>,
    pub note: Option<String>,
}

/// Every sequence of `bench`, read as it would be tracked (frame sizes from the headers), in order; when any
/// cannot be tracked, the error lists them all, so that nothing is tracked from a benchmark that is half
/// unusable.
pub(crate) fn read_sequences(bench: &Benchmark) -> Result<Vec<ReadSequence>> {
    let mut read = Vec::with_capacity(bench.sequences.len());
    let mut untrackable = Vec::new();
    for seq in &bench.sequences {
        let planned = bench.annotation(seq).and_then(|anno| {
            let (frames, note) = bench.frames_with_note(seq, anno.len())?;
            Ok(ReadSequence { anno, frames, note })
        });
        match planned {
            Ok(r) => read.push(r),
            Err(e) => untrackable.push((seq.name.clone(), e)),
        }
    }
    if !untrackable.is_empty() {
        return Err(EvalError::Untrackable {
            of: read.len() + untrackable.len(),
            sequences: untrackable,
        });
    }
    Ok(read)
}

/// Track every sequence of `bench` whose complete results from the same data are not yet in `out` (see
/// [`EvalManifest::has_complete`]), writing each one's files atomically as it finishes and then recording it in
/// `manifest` (written to `out`), so an interrupted run resumes where it stopped and a resume never keeps a
/// result made from other data. `manifest` is the one [`crate::eval_run::prepare_result_dir`] prepared. The
/// annotations and frames of every sequence are those of `plan`, read from `bench` before anything ran
/// ([`TrackPlan::read`]: when any sequence cannot be tracked, nothing is).
pub fn run_benchmark<P: BoxPredictor>(
    tracker: &mut Tracker<P>,
    bench: &Benchmark,
    plan: TrackPlan,
    out: &ResultDir,
    manifest: &mut EvalManifest,
    mut progress: impl FnMut(Progress),
) -> Result<RunSummary> {
    let mut summary = RunSummary::default();
    if !plan.is_of(bench) {
        return Err(EvalError::Invalid(format!(
            "run_benchmark: the plan was read from other sequences than those of {}",
            bench.base.display()
        )));
    }
    let mut plans = Vec::with_capacity(bench.sequences.len());
    for (name, read, data) in plan.sequences {
        let complete = manifest.has_complete(out, &name, &data);
        plans.push((read, data, complete));
    }
    for (seq, (ReadSequence { anno, frames, note }, data, complete)) in
        bench.sequences.iter().zip(plans)
    {
        if complete {
            progress(Progress::Skipped {
                sequence: &seq.name,
            });
            summary.skipped.push(seq.name.clone());
            continue;
        }
        if let Some(record) = manifest.sequences.get(&seq.name) {
            if record.data == data && out.is_done(&seq.name) {
                let rows = out.read_boxes(&seq.name).map_or(0, |b| b.len());
                let message = format!(
                    "{} holds {rows} of the {} rows this run wrote (cut short or edited since): tracked again",
                    out.boxes_path(&seq.name).display(),
                    record.data.frames
                );
                progress(Progress::Note {
                    sequence: &seq.name,
                    message: &message,
                });
            }
        }
        if let Some(message) = &note {
            progress(Progress::Note {
                sequence: &seq.name,
                message,
            });
        }
        progress(Progress::Started {
            sequence: &seq.name,
            frames: frames.len(),
        });
        let run = track_frames(tracker, &frames, anno[0], |index| {
            progress(Progress::Frame { index })
        })
        .map_err(|source| EvalError::InSequence {
            sequence: seq.name.clone(),
            anno: seq.anno_path.clone(),
            source: Box::new(source),
        })?;
        out.write_sequence(&seq.name, &run.boxes, &run.times)?;
        manifest.sequences.insert(
            seq.name.clone(),
            SequenceRecord {
                data,
                files: out.sequence_files(&seq.name),
            },
        );
        out.write_manifest(manifest)?;
        progress(Progress::Finished {
            sequence: &seq.name,
            fps: run.fps(),
        });
        summary.tracked.push(seq.name.clone());
    }
    Ok(summary)
}
