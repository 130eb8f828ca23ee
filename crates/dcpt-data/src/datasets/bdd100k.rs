//! BDD100K-Night: single-image samples, one per box over 50 px on both sides ([`super::NIGHT_MIN_SIDE`]), from
//! night-time images.
//!
//! Two layouts: the official release `<root>/images/100k/{train,val}/<name>.jpg` with
//! `<root>/labels/bdd100k_labels_images_{train,val}.json` (or the 2020 labels `<root>/labels/det_20/det_{train,val}.json`,
//! the same list), keeping images whose `attributes.timeofday` is
//! `night`; or the authors' `<root>/images/<name>` with a pre-filtered `<root>/annotations/bdd100k_night.json`.
//! Lane and drivable-area labels carry `poly2d` instead of `box2d` and are not boxes.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Deserialize;

use super::{image_sample, read_text, Dataset, LoadReport};
use crate::error::{DataError, Result};

/// The skip reason of a night image without a `box2d` label (a rule of the format, not damage).
pub(crate) const NO_BOXES: &str = "night image without box labels";

#[derive(Deserialize)]
pub(crate) struct LabelledImage {
    pub name: String,
    #[serde(default)]
    pub attributes: Option<Attributes>,
    #[serde(default)]
    pub labels: Option<Vec<Label>>,
}

#[derive(Deserialize)]
pub(crate) struct Attributes {
    #[serde(default)]
    pub timeofday: Option<String>,
}

#[derive(Deserialize)]
pub(crate) struct Label {
    #[serde(default)]
    pub box2d: Option<Box2d>,
}

#[derive(Deserialize, Clone, Copy)]
pub(crate) struct Box2d {
    pub x1: f64,
    pub y1: f64,
    pub x2: f64,
    pub y2: f64,
}

/// Loads BDD100K night boxes. `split` selects `train` (default) or `val` in the official layout.
pub fn load_bdd100k_night(root: &Path, split: Option<&str>) -> Result<Dataset> {
    let split = split.unwrap_or("train");
    if split != "train" && split != "val" {
        return Err(DataError::Config(format!(
            "unknown BDD100K split {split:?}: use train or val"
        )));
    }
    let official = root
        .join("labels")
        .join(format!("bdd100k_labels_images_{split}.json"));
    // The 2020 detection labels (`bdd100k_det_20_labels_trainval.zip`), the same list of labelled images.
    let det_20 = root
        .join("labels")
        .join("det_20")
        .join(format!("det_{split}.json"));
    let authors = root.join("annotations").join("bdd100k_night.json");
    let (labels_path, image_dir, prefiltered) = if let Some(labels) =
        [&official, &det_20].into_iter().find(|p| p.is_file())
    {
        (
            labels.clone(),
            root.join("images").join("100k").join(split),
            false,
        )
    } else if authors.is_file() {
        (authors, root.join("images"), true)
    } else {
        return Err(DataError::format(
            root,
            format!(
                "no BDD100K labels: looked for {} and {} (official layouts) and {} (authors' layout)",
                official.display(),
                det_20.display(),
                authors.display()
            ),
        ));
    };
    let text = read_text(&labels_path)?;
    let images: Vec<LabelledImage> = serde_json::from_str(&text).map_err(|e| {
        DataError::parse(
            &labels_path,
            e.line(),
            format!("not a BDD100K label list: {e}"),
        )
    })?;
    let mut report = LoadReport::default();
    let mut sequences = Vec::new();
    for img in images {
        let night = img
            .attributes
            .as_ref()
            .and_then(|a| a.timeofday.as_deref())
            .map(|t| t == "night");
        match night {
            Some(true) => {}
            None if prefiltered => {}
            _ => {
                report.skip(super::NOT_NIGHT, || {
                    format!("{}: {}", labels_path.display(), img.name)
                });
                continue;
            }
        }
        let path = image_dir.join(&img.name);
        let labels = img.labels.unwrap_or_default();
        if labels.iter().all(|l| l.box2d.is_none()) {
            // Lanes and drivable areas only, or no labels at all (`null`, `[]`): nothing to track in it.
            report.skip(NO_BOXES, || {
                format!("{}: {}", labels_path.display(), img.name)
            });
            continue;
        }
        if !path.is_file() {
            report.skip("missing image", || path.display().to_string());
            continue;
        }
        let path: Arc<PathBuf> = Arc::new(path);
        for (k, label) in labels.iter().enumerate() {
            let Some(b) = label.box2d else {
                continue;
            };
            let bbox = [b.x1, b.y1, b.x2 - b.x1, b.y2 - b.y1];
            if let Some(reason) = super::night_box_skip(&bbox) {
                report.skip(reason, || {
                    format!(
                        "{}: {} label {k}: {:.0}x{:.0}",
                        labels_path.display(),
                        img.name,
                        bbox[2],
                        bbox[3]
                    )
                });
                continue;
            }
            sequences.push(image_sample(
                format!("{}#{k}", img.name),
                path.clone(),
                bbox,
            ));
        }
    }
    Ok(Dataset {
        name: "bdd100k-night".into(),
        is_video: false,
        sequences,
        report,
    })
}
