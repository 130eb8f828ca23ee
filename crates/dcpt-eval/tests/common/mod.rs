//! Shared test helpers: synthetic OTB-style benchmarks and a predictor that finds a bright box in the crop.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use dcpt_eval::measures::BoxXywh;
use dcpt_eval::BoxPredictor;
use image::{Rgb, RgbImage};

/// A "perfect" model: the frames show one bright rectangle on a dark background, and this predictor returns that
/// rectangle's extent in the search crop as normalised (cx, cy, w, h). A correct tracker then reproduces the
/// ground truth up to crop resampling.
pub struct BrightBoxPredictor {
    pub device: Device,
    pub templates_set: usize,
    pub predictions: usize,
}

impl Default for BrightBoxPredictor {
    fn default() -> Self {
        Self::new()
    }
}

impl BrightBoxPredictor {
    pub fn new() -> Self {
        Self {
            device: Device::Cpu,
            templates_set: 0,
            predictions: 0,
        }
    }
}

impl BoxPredictor for BrightBoxPredictor {
    fn set_template(&mut self, template: &Tensor) -> dcpt_eval::Result<()> {
        assert_eq!(template.dims(), &[1, 3, 128, 128]);
        self.templates_set += 1;
        Ok(())
    }

    fn predict(&mut self, search: &Tensor) -> dcpt_eval::Result<[f32; 4]> {
        let (_, _, h, w) = search.dims4()?;
        let red: Vec<f32> = search.get(0)?.get(0)?.flatten_all()?.to_vec1()?;
        let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
        for y in 0..h {
            for x in 0..w {
                // Normalised white is ≈ 2.2, black ≈ −2.1; resampled edges fall in between.
                if red[y * w + x] > 0.0 {
                    x0 = x0.min(x);
                    y0 = y0.min(y);
                    x1 = x1.max(x + 1);
                    y1 = y1.max(y + 1);
                }
            }
        }
        self.predictions += 1;
        if x0 == usize::MAX {
            return Ok([0.5, 0.5, 0.1, 0.1]);
        }
        let (w, h) = (w as f32, h as f32);
        Ok([
            (x0 + x1) as f32 / 2.0 / w,
            (y0 + y1) as f32 / 2.0 / h,
            (x1 - x0) as f32 / w,
            (y1 - y0) as f32 / h,
        ])
    }

    fn device(&self) -> &Device {
        &self.device
    }
}

pub const FRAME_W: u32 = 200;
pub const FRAME_H: u32 = 150;

/// Ground truth of a sequence: an integer-aligned box moving a few pixels per frame.
pub fn moving_box(seq_index: usize, frames: usize) -> Vec<BoxXywh> {
    (0..frames)
        .map(|t| {
            let t = t as f64;
            let x = 40.0 + 10.0 * seq_index as f64 + 3.0 * t;
            let y = 50.0
                + 2.0
                    * t
                    * if seq_index.is_multiple_of(2) {
                        1.0
                    } else {
                        -0.5
                    };
            [x, y, 24.0 + seq_index as f64 * 2.0, 18.0]
        })
        .collect()
}

pub fn draw_frame(b: &BoxXywh) -> RgbImage {
    let mut img = RgbImage::from_pixel(FRAME_W, FRAME_H, Rgb([10, 12, 20]));
    for y in b[1] as u32..(b[1] + b[3]) as u32 {
        for x in b[0] as u32..(b[0] + b[2]) as u32 {
            if x < FRAME_W && y < FRAME_H {
                img.put_pixel(x, y, Rgb([255, 255, 255]));
            }
        }
    }
    img
}

pub fn write_boxes(path: &Path, boxes: &[BoxXywh]) {
    let text: String = boxes
        .iter()
        .map(|b| format!("{},{},{},{}\n", b[0], b[1], b[2], b[3]))
        .collect();
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, text).unwrap();
}

/// `<root>/data_seq/<seq>/NNNNN.png` + `<root>/anno/<seq>.txt`, the UAVDark135 layout. Returns the sequence names.
pub fn write_benchmark(root: &Path, sequences: usize, frames: usize) -> Vec<String> {
    let mut names = Vec::new();
    for s in 0..sequences {
        let name = format!("seq{:02}", s + 1);
        let gt = moving_box(s, frames);
        let dir = root.join("data_seq").join(&name);
        std::fs::create_dir_all(&dir).unwrap();
        for (t, b) in gt.iter().enumerate() {
            draw_frame(b)
                .save(dir.join(format!("{:05}.png", t + 1)))
                .unwrap();
        }
        write_boxes(&root.join("anno").join(format!("{name}.txt")), &gt);
        names.push(name);
    }
    names
}

pub fn tempdir() -> tempfile::TempDir {
    tempfile::tempdir().expect("temp dir")
}

pub fn path_of(dir: &tempfile::TempDir) -> PathBuf {
    dir.path().to_path_buf()
}

/// The manifest of a run with the fake predictor (its "weights" a small file under `root`), prepared for `out`
/// on `bench` the way `dcpt eval` prepares it; panics when the folder is refused.
pub fn prepared_manifest(
    root: &Path,
    bench: &dcpt_eval::Benchmark,
    out: &dcpt_eval::ResultDir,
    weights_bytes: &[u8],
) -> dcpt_eval::EvalManifest {
    let weights = root.join(format!("weights-{}.bin", weights_bytes.len()));
    std::fs::write(&weights, weights_bytes).unwrap();
    let mut manifest = dcpt_eval::EvalManifest::new(
        bench.kind.id(),
        &weights,
        serde_json::Value::Null,
        "fp32",
        "cpu",
        &bench.root,
    )
    .unwrap();
    let plan = dcpt_eval::TrackPlan::read(bench).unwrap();
    match dcpt_eval::prepare_result_dir(out, &mut manifest, bench, plan.data(), false).unwrap() {
        dcpt_eval::Preparation::Refused { holds, .. } => panic!("refused: {holds}"),
        _ => manifest,
    }
}
