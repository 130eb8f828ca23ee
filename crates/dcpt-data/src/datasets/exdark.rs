//! ExDark: `<root>/ExDark/<Class>/<image>` with per-image annotation files
//! `<root>/ExDark_Annno/<Class>/<image>.txt` (the release's own spelling; any folder whose name starts with
//! `ExDark_Ann` is accepted). Each file starts with a `% bbGt` header, then one `<class> left top width height
//! …` row per object. One single-image sample per box larger than 50 px on both sides
//! ([`super::NIGHT_MIN_SIDE`], as the authors' loader keeps them).

use std::path::Path;
use std::sync::Arc;

use super::{fields, image_sample, read_text, require_dir, sub_dirs, Dataset, LoadReport};
use crate::error::{DataError, Result};
use crate::listing::entries;

pub fn load_exdark(root: &Path) -> Result<Dataset> {
    require_dir(root, "the ExDark root")?;
    let ann_root = sub_dirs(root)?
        .into_iter()
        .find(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.to_ascii_lowercase().starts_with("exdark_ann"))
        })
        .ok_or_else(|| {
            DataError::format(
                root,
                "no annotation folder (expected ExDark_Annno/ beside ExDark/)",
            )
        })?;
    let image_root = if root.join("ExDark").is_dir() {
        root.join("ExDark")
    } else {
        root.to_path_buf()
    };
    let mut report = LoadReport::default();
    let mut sequences = Vec::new();
    let mut ann_files = Vec::new();
    for class_dir in sub_dirs(&ann_root)? {
        // Image samples are named by their path (shown lossily where it is not UTF-8): no name is left out.
        ann_files.extend(entries(&class_dir, |p| {
            p.extension().is_some_and(|x| x == "txt")
        })?);
    }
    for ann in ann_files {
        let Ok(rel) = ann.strip_prefix(&ann_root) else {
            continue;
        };
        let image = image_root.join(rel.with_extension(""));
        if !image.is_file() {
            report.skip("missing image", || {
                format!("{} (annotated in {})", image.display(), ann.display())
            });
            continue;
        }
        let image = Arc::new(image);
        // One damaged file (not UTF-8, unreadable) leaves out its image, not the dataset.
        let text = match read_text(&ann) {
            Ok(text) => text,
            Err(e) => {
                report.skip("unreadable annotation file", || e.to_string());
                continue;
            }
        };
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('%') {
                continue;
            }
            let vals: Vec<&str> = fields(line).collect();
            let parsed: Option<Vec<f64>> = vals
                .get(1..5)
                .map(|v| v.iter().filter_map(|s| s.parse::<f64>().ok()).collect());
            let bbox = match parsed {
                Some(v) if v.len() == 4 => [v[0], v[1], v[2], v[3]],
                _ => {
                    report.skip("malformed box row", || {
                        format!(
                            "{}:{}: expected <class> left top width height, found {line:?}",
                            ann.display(),
                            i + 1
                        )
                    });
                    continue;
                }
            };
            if let Some(reason) = super::night_box_skip(&bbox) {
                report.skip(reason, || format!("{}:{}: {bbox:?}", ann.display(), i + 1));
                continue;
            }
            sequences.push(image_sample(
                format!("{}#{}", rel.display(), i + 1),
                image.clone(),
                bbox,
            ));
        }
    }
    Ok(Dataset {
        name: "exdark".into(),
        is_video: false,
        sequences,
        report,
    })
}
