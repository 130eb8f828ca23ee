//! LaSOT: `<root>/<class>/<class>-<n>/{img/00000001.jpg…, groundtruth.txt, full_occlusion.txt, out_of_view.txt}`.
//! Visible means neither fully occluded nor out of view (each file is one comma-separated line of 0/1).

use std::path::Path;

use rayon::prelude::*;

use super::{
    collect_sequences, read_box_file, read_flags, read_text, require_dir, skip_not_utf8, sub_dirs,
    video_sequence, Dataset, Frames, LoadReport, Sequence,
};
use crate::error::{DataError, Result};
use crate::listing::split_by_name;

const TRAIN_SPLIT: &str = include_str!("../../data_specs/lasot_train_split.txt");

/// Loads LaSOT. `split`: `train` (the official 1120 training sequences), `all`/`None` (every `<class>-<n>`
/// folder found), or a path to a file of sequence names.
pub fn load_lasot(root: &Path, split: Option<&str>) -> Result<Dataset> {
    require_dir(root, "the LaSOT root (one folder per class)")?;
    let mut report = LoadReport::default();
    let names: Vec<String> = match split {
        None | Some("all") => {
            let mut names = Vec::new();
            let classes = split_by_name(sub_dirs(root)?, Path::file_name);
            skip_not_utf8(&mut report, &classes.not_utf8);
            for (class, class_dir) in &classes.named {
                let seqs = split_by_name(sub_dirs(class_dir)?, Path::file_name);
                skip_not_utf8(&mut report, &seqs.not_utf8);
                for (n, seq_dir) in seqs.named {
                    let named_after_class =
                        n.rsplit_once('-').map(|(c, _)| c) == Some(class.as_str());
                    if n.starts_with('.') {
                        // A hidden folder (an editor's or a sync tool's) is no sequence and no damage.
                        continue;
                    } else if !named_after_class {
                        report.skip("folder not named <class>-<n> (left out)", || {
                            seq_dir.display().to_string()
                        });
                    } else if !seq_dir.join("groundtruth.txt").is_file() {
                        report.skip("sequence folder without groundtruth.txt", || {
                            seq_dir.display().to_string()
                        });
                    } else {
                        names.push(n);
                    }
                }
            }
            if names.is_empty() {
                return Err(DataError::format(
                    root,
                    "no <class>/<class>-<n>/groundtruth.txt found",
                ));
            }
            names
        }
        Some(s) => {
            let (file, text) = if s == "train" {
                (
                    "data_specs/lasot_train_split.txt".to_string(),
                    TRAIN_SPLIT.to_string(),
                )
            } else if Path::new(s).is_file() {
                (s.to_string(), read_text(Path::new(s))?)
            } else {
                return Err(DataError::Config(format!(
                    "unknown LaSOT split {s:?}: use train, all, or a path to a list of sequence names"
                )));
            };
            let mut names = Vec::new();
            for (i, line) in text.lines().enumerate() {
                let name = line.trim();
                if name.is_empty() {
                    continue;
                }
                let Some((class, _)) = name.rsplit_once('-') else {
                    return Err(DataError::parse(
                        &file,
                        i + 1,
                        format!("expected <class>-<n>, found {name:?}"),
                    ));
                };
                if root.join(class).join(name).is_dir() {
                    names.push(name.to_string());
                } else {
                    report.skip("split names a missing sequence", || {
                        format!(
                            "{file}:{}: {}",
                            i + 1,
                            root.join(class).join(name).display()
                        )
                    });
                }
            }
            names
        }
    };

    let results: Vec<(String, Result<(Sequence, LoadReport)>)> = names
        .par_iter()
        .map(|name| (name.clone(), load_sequence(root, name)))
        .collect();
    let sequences = collect_sequences(results, &mut report);
    Ok(Dataset {
        name: "lasot".into(),
        is_video: true,
        sequences,
        report,
    })
}

fn load_sequence(root: &Path, name: &str) -> Result<(Sequence, LoadReport)> {
    let class = name.rsplit_once('-').map_or(name, |(c, _)| c);
    let dir = root.join(class).join(name);
    let mut report = LoadReport::default();
    let boxes = read_box_file(&dir.join("groundtruth.txt"), &mut report)?;
    let n = boxes.len();
    let occluded = flag_line(&dir.join("full_occlusion.txt"), n)?;
    let out_of_view = flag_line(&dir.join("out_of_view.txt"), n)?;
    let frames = Frames::Numbered {
        dir: dir.join("img"),
        first: 1,
        digits: 8,
        ext: "jpg".into(),
        count: n,
    };
    let seq = video_sequence(
        name.to_string(),
        frames,
        boxes,
        |i| occluded[i] == 0 && out_of_view[i] == 0,
        &mut report,
    )?;
    Ok((seq, report))
}

fn flag_line(path: &Path, n: usize) -> Result<Vec<u32>> {
    let flags = read_flags(path)?;
    if flags.len() != n {
        return Err(DataError::format(
            path,
            format!("{} flags for {n} rows of groundtruth.txt", flags.len()),
        ));
    }
    Ok(flags)
}
