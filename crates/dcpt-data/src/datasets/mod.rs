//! Datasets as they ship on disk (SPEC §8), behind one interface the pair sampler draws from.
//!
//! Every loader reads its annotation files once, up front, into [`Sequence`]s. Problems in bulk data (a malformed
//! row, a NaN or negative box, a missing frame, a split entry naming a sequence that is not there) do not abort
//! the load: the frame or sequence is left out and the reason counted in a [`LoadReport`], with the first few
//! occurrences kept verbatim (file and line). Problems that make the whole dataset unreadable (no root, no list,
//! a split file that is not a list of indices, JSON that does not parse) are errors.

mod bdd100k;
mod coco;
mod exdark;
mod got10k;
mod lasot;
mod otb;
mod shift;
mod trackingnet;

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use image::RgbImage;

use crate::bbox::{self, BoxXywh};
use crate::box_rows::parse_box;
pub(crate) use crate::box_rows::{fields, read_text};
use crate::error::{DataError, Result};

pub use bdd100k::load_bdd100k_night;
pub use coco::load_coco;
pub use exdark::load_exdark;
pub use got10k::{load_got10k, GOT10K_SPLITS};
pub use lasot::load_lasot;
pub use otb::load_otb_benchmark;
pub use shift::load_shift_night;
pub use trackingnet::load_trackingnet;

/// Where the frames of a sequence live.
#[derive(Debug, Clone)]
pub enum Frames {
    /// `dir/{first + i, zero padded to digits}.ext`, `count` frames.
    Numbered {
        dir: PathBuf,
        first: usize,
        digits: usize,
        ext: String,
        count: usize,
    },
    /// An explicit list, one path per frame.
    Listed(Vec<PathBuf>),
    /// One image used as a one-frame sequence (image datasets: one sequence per box).
    Single(Arc<PathBuf>),
}

impl Frames {
    pub fn len(&self) -> usize {
        match self {
            Frames::Numbered { count, .. } => *count,
            Frames::Listed(v) => v.len(),
            Frames::Single(_) => 1,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn path(&self, index: usize) -> PathBuf {
        match self {
            Frames::Numbered {
                dir,
                first,
                digits,
                ext,
                ..
            } => dir.join(numbered_name(first + index, *digits, ext)),
            Frames::Listed(v) => v[index].clone(),
            Frames::Single(p) => p.as_ref().clone(),
        }
    }
}

fn numbered_name(n: usize, digits: usize, ext: &str) -> String {
    format!("{n:0digits$}.{ext}")
}

/// One annotated sequence: a box and a visibility flag per frame.
#[derive(Debug, Clone)]
pub struct Sequence {
    pub name: String,
    pub frames: Frames,
    /// `x, y, w, h` in pixels, one per frame.
    pub boxes: Vec<BoxXywh>,
    /// The dataset marks the target visible and the box has `w, h > 0` (SPEC §6).
    pub visible: Vec<bool>,
}

impl Sequence {
    pub fn num_frames(&self) -> usize {
        self.boxes.len()
    }

    pub fn num_visible(&self) -> usize {
        self.visible.iter().filter(|&&v| v).count()
    }
}

/// What a loader left out and why.
#[derive(Debug, Clone, Default)]
pub struct LoadReport {
    /// Reason → how many items (frames, boxes, sequences, split entries) it removed.
    pub skips: BTreeMap<String, usize>,
    /// The first occurrences, with file and line, for the user to look at.
    pub examples: Vec<String>,
}

/// Images the night-only loaders (BDD100K-Night, SHIFT-Night) leave out by their time-of-day tag.
pub(crate) const NOT_NIGHT: &str = "not tagged night (this loader keeps night images only)";

/// Skip reasons that are rules of a format, not damage (BDD100K-Night boxes too small to track, SPEC §8).
pub const BY_DESIGN_SKIPS: &[&str] = &[SMALL_BOX, ZERO_SIZE_BOX, bdd100k::NO_BOXES, NOT_NIGHT];

/// The night image datasets (BDD100K-Night, ExDark, SHIFT-Night) use only boxes larger than this on both sides,
/// as the authors' loaders do (`valid = (w > 50) & (h > 50)` in each): the smallest objects of street scenes
/// are too small a target for a 128-pixel template.
pub const NIGHT_MIN_SIDE: f64 = 50.0;
/// The skip reason of a night dataset's box of [`NIGHT_MIN_SIDE`] or less on a side.
pub(crate) const SMALL_BOX: &str = "box 50 px or less on a side";
/// The skip reason of a box of zero width or height: real releases hold such annotations (COCO train2017 has
/// two), which every loader leaves out, so they are no damage.
pub(crate) const ZERO_SIZE_BOX: &str = "box of zero width or height";

/// Why an image dataset's `x,y,w,h` box is left out, or `None` to keep it: values that are not finite or a
/// negative size (damage), or a zero size (as released).
pub(crate) fn box_skip(bbox: &[f64; 4]) -> Option<&'static str> {
    if !bbox.iter().all(|v| v.is_finite()) || bbox[2] < 0.0 || bbox[3] < 0.0 {
        Some("NaN or negative box")
    } else if bbox[2] == 0.0 || bbox[3] == 0.0 {
        Some(ZERO_SIZE_BOX)
    } else {
        None
    }
}

/// [`box_skip`] and then the night datasets' [`NIGHT_MIN_SIDE`].
pub(crate) fn night_box_skip(bbox: &[f64; 4]) -> Option<&'static str> {
    box_skip(bbox).or((bbox[2] <= NIGHT_MIN_SIDE || bbox[3] <= NIGHT_MIN_SIDE).then_some(SMALL_BOX))
}

const MAX_EXAMPLES: usize = 40;
const EXAMPLES_PER_REASON: usize = 3;

impl LoadReport {
    pub fn skip(&mut self, reason: &str, detail: impl FnOnce() -> String) {
        let count = self.skips.entry(reason.to_string()).or_default();
        *count += 1;
        if *count <= EXAMPLES_PER_REASON && self.examples.len() < MAX_EXAMPLES {
            self.examples.push(format!("{reason}: {}", detail()));
        }
    }

    pub fn merge(&mut self, other: LoadReport) {
        for (k, v) in other.skips {
            *self.skips.entry(k).or_default() += v;
        }
        for e in other.examples {
            if self.examples.len() < MAX_EXAMPLES {
                self.examples.push(e);
            }
        }
    }

    pub fn total_skipped(&self) -> usize {
        self.skips.values().sum()
    }

    /// Skips that point at damaged or incomplete data, i.e. all but those the format's own rules make
    /// ([`BY_DESIGN_SKIPS`]).
    pub fn problems(&self) -> usize {
        self.skips
            .iter()
            .filter(|(reason, _)| !BY_DESIGN_SKIPS.contains(&reason.as_str()))
            .map(|(_, n)| n)
            .sum()
    }
}

/// A dataset the pair sampler can draw from.
pub trait SequenceDataset: Send + Sync {
    /// Short name, e.g. `got10k`.
    fn name(&self) -> &str;
    /// Video datasets give template and search from different frames; image datasets use one image twice.
    fn is_video(&self) -> bool;
    fn num_sequences(&self) -> usize;
    fn sequence(&self, index: usize) -> &Sequence;
    /// What was skipped while loading.
    fn report(&self) -> &LoadReport;

    fn frame_path(&self, seq: usize, frame: usize) -> PathBuf {
        self.sequence(seq).frames.path(frame)
    }

    fn load_frame(&self, seq: usize, frame: usize) -> Result<RgbImage> {
        load_rgb(&self.frame_path(seq, frame))
    }
}

/// The in-memory dataset every loader produces.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub name: String,
    pub is_video: bool,
    pub sequences: Vec<Sequence>,
    pub report: LoadReport,
}

impl SequenceDataset for Dataset {
    fn name(&self) -> &str {
        &self.name
    }
    fn is_video(&self) -> bool {
        self.is_video
    }
    fn num_sequences(&self) -> usize {
        self.sequences.len()
    }
    fn sequence(&self, index: usize) -> &Sequence {
        &self.sequences[index]
    }
    fn report(&self) -> &LoadReport {
        &self.report
    }
}

/// Totals for `dcpt data check`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DatasetStats {
    pub sequences: usize,
    pub frames: usize,
    pub visible_boxes: usize,
}

pub fn dataset_stats(ds: &dyn SequenceDataset) -> DatasetStats {
    let mut s = DatasetStats {
        sequences: ds.num_sequences(),
        ..Default::default()
    };
    for i in 0..ds.num_sequences() {
        let seq = ds.sequence(i);
        s.frames += seq.num_frames();
        s.visible_boxes += seq.num_visible();
    }
    s
}

/// The formats [`dataset_from_spec`] understands.
pub const FORMATS: &[&str] = &[
    "got10k",
    "lasot",
    "bdd100k-night",
    "coco",
    "trackingnet",
    "exdark",
    "shift-night",
    "uavdark135",
    "darktrack2021",
    "nat2021",
    "nat2021l",
    "uav123",
    "otb",
];

/// Opens a dataset by format name (as in `--data got10k=DIR:RATIO`). `split` is format specific: GOT-10k
/// `train_full|train|val|vottrain|votval`, LaSOT `train` (or `all`), BDD100K/COCO/SHIFT `train|val`, TrackingNet
/// a comma-separated list of chunk numbers.
pub fn dataset_from_spec(
    format: &str,
    root: &Path,
    split: Option<&str>,
) -> Result<Arc<dyn SequenceDataset>> {
    let ds = match format.to_ascii_lowercase().as_str() {
        "got10k" | "got-10k" => load_got10k(root, split)?,
        "lasot" => load_lasot(root, split)?,
        "bdd100k-night" | "bdd100k" | "bdd" => load_bdd100k_night(root, split)?,
        "coco" | "coco2017" => load_coco(root, split)?,
        "trackingnet" => load_trackingnet(root, split)?,
        "exdark" => load_exdark(root)?,
        "shift-night" | "shift" => load_shift_night(root, split)?,
        other if other.parse::<crate::benchmarks::BenchmarkKind>().is_ok() => {
            load_otb_benchmark(root, other.parse()?)?
        }
        other => {
            return Err(DataError::Config(format!(
                "unknown dataset format {other:?}; known: {}",
                FORMATS.join(", ")
            )))
        }
    };
    Ok(Arc::new(ds))
}

// ---- helpers shared by the loaders ----

/// Frames are read by the workspace's one strict image reader ([`crate::image_io::read_rgb`]).
pub(crate) fn load_rgb(path: &Path) -> Result<RgbImage> {
    crate::image_io::read_rgb(path)
}

pub(crate) fn require_dir(path: &Path, what: &str) -> Result<()> {
    if path.is_dir() {
        Ok(())
    } else {
        Err(DataError::format(
            path,
            format!("expected {what} here (directory not found)"),
        ))
    }
}

/// Reads a per-frame box file of a training dataset. Rows that do not parse, and rows with NaN or non-positive
/// sizes, become invisible frames, counted as skips (except `0,0,0,0`-style absent markers); trailing empty lines are ignored. `None` marks a row left out.
pub(crate) fn read_box_file(path: &Path, report: &mut LoadReport) -> Result<Vec<Option<BoxXywh>>> {
    let text = read_text(path)?;
    let mut lines: Vec<&str> = text.lines().collect();
    while lines.last().is_some_and(|l| l.trim().is_empty()) {
        lines.pop();
    }
    let mut out = Vec::with_capacity(lines.len());
    for (i, line) in lines.iter().enumerate() {
        match parse_box(line) {
            Ok(b) if bbox::is_valid(&b) => out.push(Some(b)),
            Ok(b) => {
                // A 0×0 box is how these formats mark an absent target; anything else invalid (NaN, negative) is
                // a damaged row.
                let absent_marker = bbox::is_finite(&b) && b[2] == 0.0 && b[3] == 0.0;
                if !absent_marker {
                    report.skip("NaN or negative box", || {
                        format!("{}:{}: {b:?}", path.display(), i + 1)
                    });
                }
                out.push(None);
            }
            Err(msg) => {
                report.skip("malformed box row", || {
                    format!("{}:{}: {msg}", path.display(), i + 1)
                });
                out.push(None);
            }
        }
    }
    Ok(out)
}

/// Per-frame 0/1 (or small integer) flags, one per line or comma separated on one line.
pub(crate) fn read_flags(path: &Path) -> Result<Vec<u32>> {
    let text = read_text(path)?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        for f in fields(line) {
            let v = f.parse::<f64>().map_err(|_| {
                DataError::parse(
                    path,
                    i + 1,
                    format!("expected an integer flag, found {f:?}"),
                )
            })?;
            if !(v.is_finite() && v >= 0.0 && v.fract() == 0.0) {
                return Err(DataError::parse(
                    path,
                    i + 1,
                    format!("expected a non-negative integer flag, found {f:?}"),
                ));
            }
            out.push(v as u32);
        }
    }
    Ok(out)
}

/// Names of the files in `dir` (one directory read, to find missing frames without a stat per frame). Only
/// UTF-8 names: they are looked up by generated frame names, which are.
pub(crate) fn file_names(dir: &Path) -> Result<HashSet<String>> {
    Ok(crate::listing::entries(dir, |_| true)?
        .iter()
        .filter_map(|p| p.file_name()?.to_str().map(str::to_string))
        .collect())
}

pub(crate) use crate::listing::sub_dirs;

/// Sequence folders (or files) whose name is not UTF-8 cannot be named by a sequence: counted as left out.
pub(crate) fn skip_not_utf8(report: &mut LoadReport, paths: &[PathBuf]) {
    for p in paths {
        report.skip(NOT_UTF8, || p.display().to_string());
    }
}

/// The skip reason for names that are not UTF-8.
pub const NOT_UTF8: &str = "name not UTF-8 (sequence left out)";

/// Builds a video sequence from per-frame boxes and the dataset's own visibility, checking that the numbered
/// frames exist. Frames whose image is missing become invisible (counted).
pub(crate) fn video_sequence(
    name: String,
    frames: Frames,
    boxes: Vec<Option<BoxXywh>>,
    dataset_visible: impl Fn(usize) -> bool,
    report: &mut LoadReport,
) -> Result<Sequence> {
    let present = match &frames {
        Frames::Numbered { dir, .. } => Some((dir.clone(), file_names(dir)?)),
        _ => None,
    };
    let mut out_boxes = Vec::with_capacity(boxes.len());
    let mut visible = Vec::with_capacity(boxes.len());
    for (i, b) in boxes.into_iter().enumerate() {
        let mut vis = b.is_some() && dataset_visible(i);
        if let (
            Some((dir, names)),
            Frames::Numbered {
                first, digits, ext, ..
            },
        ) = (&present, &frames)
        {
            let fname = numbered_name(first + i, *digits, ext);
            if !names.contains(&fname) {
                if vis {
                    report.skip("missing frame", || dir.join(&fname).display().to_string());
                }
                vis = false;
            }
        }
        out_boxes.push(b.unwrap_or([f64::NAN; 4]));
        visible.push(vis);
    }
    Ok(Sequence {
        name,
        frames,
        boxes: out_boxes,
        visible,
    })
}

/// Splits the `Result`s of a parallel per-sequence load into sequences and one merged report; sequences without
/// any visible frame are dropped (counted).
pub(crate) fn collect_sequences(
    results: Vec<(String, Result<(Sequence, LoadReport)>)>,
    report: &mut LoadReport,
) -> Vec<Sequence> {
    let mut seqs = Vec::new();
    for (name, r) in results {
        match r {
            Ok((seq, rep)) => {
                report.merge(rep);
                if seq.num_visible() == 0 {
                    report.skip("sequence without visible frames", || name.clone());
                } else {
                    seqs.push(seq);
                }
            }
            Err(e @ DataError::MixedFrameSizes { .. }) => report
                .skip("sequence with frames of mixed sizes", || {
                    format!("{name}: {e}")
                }),
            Err(e) => report.skip("unreadable sequence", || format!("{name}: {e}")),
        }
    }
    seqs
}

/// One single-image sequence per box (image datasets).
pub(crate) fn image_sample(name: String, image: Arc<PathBuf>, bbox: BoxXywh) -> Sequence {
    Sequence {
        name,
        frames: Frames::Single(image),
        boxes: vec![bbox],
        visible: vec![true],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbered_frame_names() {
        let f = Frames::Numbered {
            dir: PathBuf::from("d"),
            first: 1,
            digits: 8,
            ext: "jpg".into(),
            count: 3,
        };
        assert_eq!(f.path(0), PathBuf::from("d/00000001.jpg"));
        let g = Frames::Numbered {
            dir: PathBuf::from("d"),
            first: 0,
            digits: 0,
            ext: "jpg".into(),
            count: 3,
        };
        assert_eq!(g.path(2), PathBuf::from("d/2.jpg"));
    }
}
