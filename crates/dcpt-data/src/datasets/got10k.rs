//! GOT-10k train set: `<root>/train/list.txt` and one folder per sequence with `groundtruth.txt`,
//! `absence.label`, `cover.label` and `00000001.jpg…`. Visible means not absent and cover > 0.
//!
//! The official splits are indices (0-based) into the sorted sequence list; they ship inside this crate so a
//! user needs nothing beyond the dataset itself.

use std::path::Path;

use rayon::prelude::*;

use super::{
    collect_sequences, read_box_file, read_flags, read_text, require_dir, video_sequence, Dataset,
    Frames, LoadReport, Sequence,
};
use crate::error::{DataError, Result};

/// Split name → (file name, contents).
pub const GOT10K_SPLITS: &[(&str, &str, &str)] = &[
    (
        "train_full",
        "got10k_train_full_split.txt",
        include_str!("../../data_specs/got10k_train_full_split.txt"),
    ),
    (
        "train",
        "got10k_train_split.txt",
        include_str!("../../data_specs/got10k_train_split.txt"),
    ),
    (
        "val",
        "got10k_val_split.txt",
        include_str!("../../data_specs/got10k_val_split.txt"),
    ),
    (
        "vottrain",
        "got10k_vot_train_split.txt",
        include_str!("../../data_specs/got10k_vot_train_split.txt"),
    ),
    (
        "votval",
        "got10k_vot_val_split.txt",
        include_str!("../../data_specs/got10k_vot_val_split.txt"),
    ),
];

/// Loads GOT-10k. `root` may be the dataset root (containing `train/`) or the `train/` folder itself. `split`:
/// `train_full`, `train`, `val`, `vottrain`, `votval`, `all` or `None` (every sequence in `list.txt`), or a path
/// to a split file of the same form.
pub fn load_got10k(root: &Path, split: Option<&str>) -> Result<Dataset> {
    let train = if root.join("train").join("list.txt").is_file() {
        root.join("train")
    } else {
        root.to_path_buf()
    };
    require_dir(&train, "the GOT-10k train folder")?;
    let list_path = train.join("list.txt");
    let list = read_text(&list_path)?;
    let mut names: Vec<String> = list
        .lines()
        .map(|l| l.trim().to_string())
        .filter(|l| !l.is_empty())
        .collect();
    if names.is_empty() {
        return Err(DataError::format(&list_path, "list.txt names no sequence"));
    }
    names.sort();
    // A name listed twice would be loaded twice (drawn twice as often) and shift the official splits' indices.
    let listed = names.len();
    names.dedup();
    let mut report = LoadReport::default();
    for _ in names.len()..listed {
        report.skip("sequence listed twice in list.txt (loaded once)", || {
            list_path.display().to_string()
        });
    }
    let chosen: Vec<String> = match split {
        None | Some("all") => names.clone(),
        Some(s) => {
            let (file, text) = split_text(s)?;
            let mut chosen = Vec::new();
            for (i, line) in text.lines().enumerate() {
                let line = line.trim();
                if line.is_empty() {
                    continue;
                }
                let idx: usize = line.parse().map_err(|_| {
                    DataError::parse(
                        &file,
                        i + 1,
                        format!("expected a sequence index, found {line:?}"),
                    )
                })?;
                match names.get(idx) {
                    Some(n) => chosen.push(n.clone()),
                    None => report.skip("split names a missing sequence", || {
                        format!(
                            "{}:{}: index {idx}, but {} lists {} sequences",
                            file,
                            i + 1,
                            list_path.display(),
                            names.len()
                        )
                    }),
                }
            }
            chosen
        }
    };

    let results: Vec<(String, Result<(Sequence, LoadReport)>)> = chosen
        .par_iter()
        .map(|name| (name.clone(), load_sequence(&train, name)))
        .collect();
    let sequences = collect_sequences(results, &mut report);
    Ok(Dataset {
        name: "got10k".into(),
        is_video: true,
        sequences,
        report,
    })
}

fn split_text(split: &str) -> Result<(String, String)> {
    if let Some((_, file, text)) = GOT10K_SPLITS.iter().find(|(n, _, _)| *n == split) {
        return Ok((format!("data_specs/{file}"), text.to_string()));
    }
    let p = Path::new(split);
    if p.is_file() {
        return Ok((p.display().to_string(), read_text(p)?));
    }
    let known: Vec<&str> = GOT10K_SPLITS.iter().map(|(n, _, _)| *n).collect();
    Err(DataError::Config(format!(
        "unknown GOT-10k split {split:?}: use one of {}, all, or a path to a split file",
        known.join(", ")
    )))
}

fn load_sequence(train: &Path, name: &str) -> Result<(Sequence, LoadReport)> {
    let dir = train.join(name);
    require_dir(&dir, "a GOT-10k sequence folder")?;
    let mut report = LoadReport::default();
    let gt = dir.join("groundtruth.txt");
    let boxes = read_box_file(&gt, &mut report)?;
    let n = boxes.len();
    // GOT-10k's values: absence 0 (present) or 1 (absent); cover 0 (fully covered) to 8 (fully visible).
    let absence = label_file(&dir.join("absence.label"), n, 1, &mut report)?;
    let cover = label_file(&dir.join("cover.label"), n, 8, &mut report)?;
    let frames = Frames::Numbered {
        dir: dir.clone(),
        first: 1,
        digits: 8,
        ext: "jpg".into(),
        count: n,
    };
    let seq = video_sequence(
        name.to_string(),
        frames,
        boxes,
        |i| {
            let present = absence.as_ref().is_none_or(|a| a[i] == 0);
            let covered = cover.as_ref().is_none_or(|c| c[i] > 0);
            present && covered
        },
        &mut report,
    )?;
    Ok((seq, report))
}

/// A per-frame label file of values 0..=`max`; when it is missing, visibility falls back to the boxes and the
/// fact is counted. The wrong length, or a value beyond `max` (another file's values, or damage), is an error
/// that skips the sequence.
fn label_file(
    path: &Path,
    n: usize,
    max: u32,
    report: &mut LoadReport,
) -> Result<Option<Vec<u32>>> {
    if !path.is_file() {
        report.skip("label file missing (visibility from boxes only)", || {
            path.display().to_string()
        });
        return Ok(None);
    }
    let flags = read_flags(path)?;
    if flags.len() != n {
        return Err(DataError::format(
            path,
            format!("{} labels for {n} rows of groundtruth.txt", flags.len()),
        ));
    }
    if let Some(i) = flags.iter().position(|&v| v > max) {
        return Err(DataError::format(
            path,
            format!(
                "label {} is {}, but these labels run from 0 to {max}",
                i + 1,
                flags[i]
            ),
        ));
    }
    Ok(Some(flags))
}
