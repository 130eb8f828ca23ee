//! SHIFT-Night: the discrete-sequence front-camera set in Scalabel form, `det_2d.json` (`{"frames": [{name,
//! videoName, attributes: {timeofday_coarse}, labels: [{box2d}]}]}`) with images under `img/<videoName>/<name>`
//! (or `<videoName>/<name>`) beside it. Frames whose time of day is `night` are kept; like the other night image
//! sets, each box larger than 50 px on both sides ([`super::NIGHT_MIN_SIDE`], as the authors' loader keeps them)
//! is a single-image sample.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Deserialize;

use super::bdd100k::Box2d;
use super::{image_sample, read_text, Dataset, LoadReport};
use crate::error::{DataError, Result};

#[derive(Deserialize)]
struct Scalabel {
    frames: Vec<Frame>,
}

#[derive(Deserialize)]
struct Frame {
    name: String,
    #[serde(default, rename = "videoName")]
    video_name: Option<String>,
    #[serde(default)]
    attributes: Option<serde_json::Map<String, serde_json::Value>>,
    #[serde(default)]
    labels: Option<Vec<Label>>,
}

#[derive(Deserialize)]
struct Label {
    #[serde(default)]
    box2d: Option<Box2d>,
}

/// `split` is `train` (default) or `val`; it picks `<root>/<split>/front/det_2d.json` or
/// `<root>/discrete/images/<split>/front/det_2d.json` when `<root>/det_2d.json` is absent.
pub fn load_shift_night(root: &Path, split: Option<&str>) -> Result<Dataset> {
    let split = split.unwrap_or("train");
    let candidates = [
        root.join("det_2d.json"),
        root.join("front").join("det_2d.json"),
        root.join(split).join("front").join("det_2d.json"),
        root.join("discrete")
            .join("images")
            .join(split)
            .join("front")
            .join("det_2d.json"),
    ];
    let Some(labels_path) = candidates.iter().find(|p| p.is_file()).cloned() else {
        let looked: Vec<String> = candidates.iter().map(|p| p.display().to_string()).collect();
        return Err(DataError::format(
            root,
            format!("no SHIFT det_2d.json; looked for {}", looked.join(", ")),
        ));
    };
    let base = labels_path.parent().unwrap_or(root).to_path_buf();
    let text = read_text(&labels_path)?;
    let set: Scalabel = serde_json::from_str(&text).map_err(|e| {
        DataError::parse(
            &labels_path,
            e.line(),
            format!("not a Scalabel det_2d file: {e}"),
        )
    })?;
    let mut report = LoadReport::default();
    let mut sequences = Vec::new();
    for frame in set.frames {
        let night = frame.attributes.as_ref().is_some_and(|a| {
            ["timeofday_coarse", "timeofday"]
                .iter()
                .any(|k| a.get(*k).and_then(|v| v.as_str()) == Some("night"))
        });
        if !night {
            report.skip(super::NOT_NIGHT, || {
                format!("{}: {}", labels_path.display(), frame.name)
            });
            continue;
        }
        let labels = frame.labels.unwrap_or_default();
        if labels.iter().all(|l| l.box2d.is_none()) {
            report.skip(super::bdd100k::NO_BOXES, || {
                format!("{}: {}", labels_path.display(), frame.name)
            });
            continue;
        }
        let video = frame.video_name.clone().unwrap_or_default();
        let options: [PathBuf; 3] = [
            base.join("img").join(&video).join(&frame.name),
            base.join(&video).join(&frame.name),
            base.join("img")
                .join("front")
                .join(&video)
                .join(&frame.name),
        ];
        let Some(image) = options.iter().find(|p| p.is_file()).cloned() else {
            report.skip("missing image", || options[0].display().to_string());
            continue;
        };
        let image = Arc::new(image);
        for (k, l) in labels.iter().enumerate() {
            let Some(b) = l.box2d else { continue };
            let bbox = [b.x1, b.y1, b.x2 - b.x1, b.y2 - b.y1];
            if let Some(reason) = super::night_box_skip(&bbox) {
                report.skip(reason, || {
                    format!(
                        "{}: {}/{} label {k}: {:.0}x{:.0}",
                        labels_path.display(),
                        video,
                        frame.name,
                        bbox[2],
                        bbox[3]
                    )
                });
                continue;
            }
            sequences.push(image_sample(
                format!("{video}/{}#{k}", frame.name),
                image.clone(),
                bbox,
            ));
        }
    }
    Ok(Dataset {
        name: "shift-night".into(),
        is_video: false,
        sequences,
        report,
    })
}
