//! OTB-style night benchmarks (UAVDark135, DarkTrack2021, NAT2021): a folder of frames per sequence and one
//! `x,y,w,h` text file per sequence (comma or whitespace separated, NaN rows allowed).
//!
//! Layout discovery: annotations in `<root>/anno/` (else `<root>/anno_revise/`), `<seq>.txt` each; frames in
//! `<root>/<layout>/<seq>/` for the first sub-folder `<layout>` (`data_seq` preferred) holding a folder per
//! annotated sequence; frames are the folder's `.jpg`/`.png` files in name order.

use std::path::{Path, PathBuf};

use super::{
    collect_sequences, read_box_file, require_dir, sub_dirs, Dataset, Frames, LoadReport, Sequence,
};
use crate::error::{DataError, Result};

pub fn load_otb_benchmark(root: &Path, name: &str) -> Result<Dataset> {
    require_dir(root, "the benchmark root")?;
    let ann_dir = ["anno", "anno_revise"]
        .iter()
        .map(|d| root.join(d))
        .find(|p| p.is_dir())
        .ok_or_else(|| {
            DataError::format(
                root,
                "no annotation folder: looked for anno/ and anno_revise/ (with <seq>.txt files)",
            )
        })?;
    let rd = std::fs::read_dir(&ann_dir).map_err(|e| DataError::io(&ann_dir, e))?;
    let mut names: Vec<String> = rd
        .flatten()
        .filter_map(|e| e.file_name().to_str().map(str::to_string))
        .filter_map(|n| n.strip_suffix(".txt").map(str::to_string))
        .collect();
    names.sort();
    if names.is_empty() {
        return Err(DataError::format(&ann_dir, "no <seq>.txt annotation files"));
    }
    let mut layouts: Vec<PathBuf> = sub_dirs(root)?
        .into_iter()
        .filter(|p| !p.starts_with(&ann_dir) && !p.ends_with("anno_revise") && !p.ends_with("anno"))
        .collect();
    layouts.sort_by_key(|p| !p.ends_with("data_seq"));
    let frames_root = layouts
        .into_iter()
        .find(|l| names.iter().any(|n| l.join(n).is_dir()))
        .ok_or_else(|| {
            DataError::format(
                root,
                format!(
                    "no frame folders: expected <root>/<layout>/<seq>/ (e.g. data_seq/{}/) beside {}",
                    names[0],
                    ann_dir.display()
                ),
            )
        })?;
    let mut report = LoadReport::default();
    let mut results = Vec::new();
    for n in &names {
        results.push((n.clone(), load_sequence(&ann_dir, &frames_root, n)));
    }
    let sequences = collect_sequences(results, &mut report);
    Ok(Dataset {
        name: name.to_ascii_lowercase(),
        is_video: true,
        sequences,
        report,
    })
}

fn load_sequence(ann_dir: &Path, frames_root: &Path, name: &str) -> Result<(Sequence, LoadReport)> {
    let mut report = LoadReport::default();
    let ann = ann_dir.join(format!("{name}.txt"));
    let mut boxes = read_box_file(&ann, &mut report)?;
    let dir = frames_root.join(name);
    require_dir(&dir, "the frame folder of an annotated sequence")?;
    let rd = std::fs::read_dir(&dir).map_err(|e| DataError::io(&dir, e))?;
    let mut frames: Vec<PathBuf> = rd
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.extension()
                .and_then(|x| x.to_str())
                .is_some_and(|x| matches!(x.to_ascii_lowercase().as_str(), "jpg" | "jpeg" | "png"))
        })
        .collect();
    frames.sort();
    if frames.len() != boxes.len() {
        let n = frames.len().min(boxes.len());
        report.skip("frame count differs from annotation rows", || {
            format!(
                "{}: {} frames, {} rows in {}; using the first {n}",
                dir.display(),
                frames.len(),
                boxes.len(),
                ann.display()
            )
        });
        frames.truncate(n);
        boxes.truncate(n);
    }
    let visible = boxes.iter().map(|b| b.is_some()).collect();
    let seq = Sequence {
        name: name.to_string(),
        frames: Frames::Listed(frames),
        boxes: boxes
            .into_iter()
            .map(|b| b.unwrap_or([f64::NAN; 4]))
            .collect(),
        visible,
    };
    Ok((seq, report))
}
