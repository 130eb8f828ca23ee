//! TrackingNet: `<root>/TRAIN_<k>/{anno/<seq>.txt, frames/<seq>/<i>.jpg}` with frames numbered from 0 without
//! padding. Visible means a positive-size box (the dataset has no other visibility labels).

use std::path::Path;

use rayon::prelude::*;

use super::{
    collect_sequences, read_box_file, require_dir, skip_not_utf8, sub_dirs, video_sequence,
    Dataset, Frames, LoadReport, Sequence,
};
use crate::error::{DataError, Result};
use crate::listing::{entries, split_by_name};

/// Loads TrackingNet; `chunks` is a comma-separated list of chunk numbers (`0,1,2`), `None` for every
/// `TRAIN_<k>` folder present.
pub fn load_trackingnet(root: &Path, chunks: Option<&str>) -> Result<Dataset> {
    require_dir(root, "the TrackingNet root (TRAIN_<k> folders)")?;
    let chunk_dirs: Vec<std::path::PathBuf> = match chunks {
        None | Some("all") => sub_dirs(root)?
            .into_iter()
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("TRAIN_"))
            })
            .collect(),
        Some(list) => {
            let mut dirs = Vec::new();
            for c in list.split(',') {
                let k: usize = c.trim().parse().map_err(|_| {
                    DataError::Config(format!(
                        "TrackingNet chunks must be numbers like 0,1,2; found {c:?}"
                    ))
                })?;
                let d = root.join(format!("TRAIN_{k}"));
                require_dir(&d, "a TrackingNet chunk")?;
                dirs.push(d);
            }
            dirs
        }
    };
    if chunk_dirs.is_empty() {
        return Err(DataError::format(root, "no TRAIN_<k> folder found"));
    }
    let mut report = LoadReport::default();
    let mut items = Vec::new();
    for chunk in &chunk_dirs {
        let anno = chunk.join("anno");
        require_dir(&anno, "the anno folder of a TrackingNet chunk")?;
        let files = entries(&anno, |p| p.extension().is_some_and(|e| e == "txt"))?;
        let names = split_by_name(files, Path::file_stem);
        skip_not_utf8(&mut report, &names.not_utf8);
        for (n, _) in names.named {
            items.push((chunk.clone(), n));
        }
    }
    let results: Vec<(String, Result<(Sequence, LoadReport)>)> = items
        .par_iter()
        .map(|(chunk, name)| (name.clone(), load_sequence(chunk, name)))
        .collect();
    let sequences = collect_sequences(results, &mut report);
    Ok(Dataset {
        name: "trackingnet".into(),
        is_video: true,
        sequences,
        report,
    })
}

fn load_sequence(chunk: &Path, name: &str) -> Result<(Sequence, LoadReport)> {
    let mut report = LoadReport::default();
    let boxes = read_box_file(&chunk.join("anno").join(format!("{name}.txt")), &mut report)?;
    let dir = chunk.join("frames").join(name);
    require_dir(&dir, "the frames of a TrackingNet sequence")?;
    let frames = Frames::Numbered {
        dir,
        first: 0,
        digits: 0,
        ext: "jpg".into(),
        count: boxes.len(),
    };
    let seq = video_sequence(name.to_string(), frames, boxes, |_| true, &mut report)?;
    Ok((seq, report))
}
