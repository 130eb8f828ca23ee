//! COCO 2017: `<root>/annotations/instances_{train,val}2017.json` + `<root>/{train,val}2017/`; one single-image
//! sample per non-crowd object box.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Deserialize;

use super::{image_sample, read_text, Dataset, LoadReport};
use crate::error::{DataError, Result};

/// The skip reason for the second (and later) image listed under one id.
const DUPLICATE_ID: &str = "image id listed twice (its images and annotations left out)";

#[derive(Deserialize)]
struct Instances {
    images: Vec<ImageInfo>,
    annotations: Vec<Annotation>,
}

#[derive(Deserialize)]
struct ImageInfo {
    id: u64,
    file_name: String,
}

#[derive(Deserialize)]
struct Annotation {
    id: u64,
    image_id: u64,
    bbox: Vec<f64>,
    #[serde(default)]
    iscrowd: u8,
}

/// Loads COCO 2017 object boxes; `split` is `train` (default) or `val`.
pub fn load_coco(root: &Path, split: Option<&str>) -> Result<Dataset> {
    let split = split.unwrap_or("train");
    let ann_path = root
        .join("annotations")
        .join(format!("instances_{split}2017.json"));
    let image_dir = root.join(format!("{split}2017"));
    if !ann_path.is_file() {
        return Err(DataError::format(
            &ann_path,
            "COCO annotations not found (expected <root>/annotations/instances_<split>2017.json)",
        ));
    }
    let text = read_text(&ann_path)?;
    let inst: Instances = serde_json::from_str(&text).map_err(|e| {
        DataError::parse(
            &ann_path,
            e.line(),
            format!("not a COCO instances file: {e}"),
        )
    })?;
    let mut report = LoadReport::default();
    let mut files: HashMap<u64, Option<Arc<PathBuf>>> = HashMap::new();
    for im in &inst.images {
        let p = image_dir.join(&im.file_name);
        // An id listed twice cannot say which image its annotations belong to: both are left out (`None`).
        match files.entry(im.id) {
            std::collections::hash_map::Entry::Vacant(v) => {
                v.insert(Some(Arc::new(p)));
            }
            std::collections::hash_map::Entry::Occupied(mut o) => {
                let first = o.get_mut().take();
                report.skip(DUPLICATE_ID, || {
                    format!(
                        "{}: image id {} is {} and {}",
                        ann_path.display(),
                        im.id,
                        first.map_or_else(
                            || "another file".to_string(),
                            |f| f.display().to_string()
                        ),
                        p.display()
                    )
                });
            }
        }
    }
    let mut checked: HashMap<u64, bool> = HashMap::new();
    let mut sequences = Vec::new();
    for a in &inst.annotations {
        if a.iscrowd != 0 {
            continue;
        }
        let path = match files.get(&a.image_id) {
            Some(Some(path)) => path,
            unusable => {
                let reason = match unusable {
                    Some(None) => "annotation of an image id listed twice",
                    _ => "annotation names a missing image id",
                };
                report.skip(reason, || {
                    format!(
                        "{}: annotation {} image_id {}",
                        ann_path.display(),
                        a.id,
                        a.image_id
                    )
                });
                continue;
            }
        };
        let exists = *checked.entry(a.image_id).or_insert_with(|| path.is_file());
        if !exists {
            report.skip("missing image", || path.display().to_string());
            continue;
        }
        let bbox = match a.bbox.as_slice() {
            [x, y, w, h] => [*x, *y, *w, *h],
            _ => {
                report.skip("malformed box", || {
                    format!(
                        "{}: annotation {}: bbox {:?}",
                        ann_path.display(),
                        a.id,
                        a.bbox
                    )
                });
                continue;
            }
        };
        if let Some(reason) = super::box_skip(&bbox) {
            report.skip(reason, || {
                format!("{}: annotation {}: {bbox:?}", ann_path.display(), a.id)
            });
            continue;
        }
        sequences.push(image_sample(format!("ann{}", a.id), path.clone(), bbox));
    }
    Ok(Dataset {
        name: "coco".into(),
        is_video: false,
        sequences,
        report,
    })
}
