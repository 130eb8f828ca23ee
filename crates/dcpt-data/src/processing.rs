//! Turns a template/search frame pair into jittered, augmented, normalised crops (SPEC §6).
//!
//! Per crop kind: `size' = size·exp(N(0,1)·scale_jitter)` per axis, `centre' = centre +
//! sqrt(w'·h')·centre_jitter·(U(0,1) − 0.5)` per axis, crop around the jittered box (SPEC §5), true box mapped into
//! normalised crop coordinates. Augmentation: grayscale on both crops together (p 0.05), then per crop (as
//! OSTrack's per-set transform) a horizontal flip (p 0.5) and a brightness factor U(0.8, 1.2) with clamp, then
//! ImageNet normalisation.

use image::RgbImage;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::crop::{crop_target, map_box_to_crop, Crop};
use crate::error::{DataError, Result};
use crate::tensor::{IMAGENET_MEAN, IMAGENET_STD};

/// Sizes, factors, jitter and augmentation of the training pipeline; defaults are the paper's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProcessingConfig {
    pub template_size: u32,
    pub search_size: u32,
    pub template_factor: f64,
    pub search_factor: f64,
    pub template_center_jitter: f64,
    pub template_scale_jitter: f64,
    pub search_center_jitter: f64,
    pub search_scale_jitter: f64,
    /// Token stride used to pool the padding mask for the rejection rule.
    pub patch_size: u32,
    pub grayscale_prob: f64,
    pub flip_prob: f64,
    /// Brightness factor is drawn from U(1 − b, 1 + b).
    pub brightness_jitter: f64,
    /// Frame sampling: search frame at most `max_gap + δ` after the template, δ growing by `gap_increment`.
    pub max_gap: usize,
    pub gap_increment: usize,
    /// A video sequence qualifies with at least this many frames …
    pub min_sequence_frames: usize,
    /// … and more than this many visible frames.
    pub min_visible_frames_exclusive: usize,
    /// Draws per sample before giving up (rejected crops, unreadable frames).
    pub max_attempts: usize,
}

impl Default for ProcessingConfig {
    fn default() -> Self {
        Self {
            template_size: 128,
            search_size: 256,
            template_factor: 2.0,
            search_factor: 4.0,
            template_center_jitter: 0.0,
            template_scale_jitter: 0.0,
            search_center_jitter: 3.0,
            search_scale_jitter: 0.25,
            patch_size: 16,
            grayscale_prob: 0.05,
            flip_prob: 0.5,
            brightness_jitter: 0.2,
            max_gap: 200,
            gap_increment: 5,
            min_sequence_frames: 20,
            min_visible_frames_exclusive: 4,
            max_attempts: 100,
        }
    }
}

impl ProcessingConfig {
    /// Largest centre jitter accepted, in units of the target's size (the paper: 0 and 3).
    pub const MAX_CENTER_JITTER: f64 = 100.0;
    /// Largest scale jitter accepted: sizes are scaled by e^(N(0,1)·s); the paper uses 0 and 0.25, and at 10 one
    /// draw in three already scales by more than e^10.
    pub const MAX_SCALE_JITTER: f64 = 10.0;

    /// Every field in its range; the error names the field ([`DataError::ConfigField`]).
    pub fn validate(&self) -> Result<()> {
        let bad = |key: &'static str, message: String| Err(DataError::ConfigField { key, message });
        for (key, v) in [
            ("template_size", self.template_size),
            ("search_size", self.search_size),
            ("patch_size", self.patch_size),
        ] {
            if v == 0 {
                return bad(key, "must be positive".into());
            }
        }
        for (key, v) in [
            ("template_size", self.template_size),
            ("search_size", self.search_size),
        ] {
            if v % self.patch_size != 0 {
                return bad(
                    key,
                    format!(
                        "({v}) must be a multiple of the patch size ({})",
                        self.patch_size
                    ),
                );
            }
        }
        for (key, v) in [
            ("template_factor", self.template_factor),
            ("search_factor", self.search_factor),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return bad(key, format!("is {v}, expected a positive number"));
            }
        }
        let ranges = [
            (
                "template_center_jitter",
                self.template_center_jitter,
                Self::MAX_CENTER_JITTER,
            ),
            (
                "search_center_jitter",
                self.search_center_jitter,
                Self::MAX_CENTER_JITTER,
            ),
            (
                "template_scale_jitter",
                self.template_scale_jitter,
                Self::MAX_SCALE_JITTER,
            ),
            (
                "search_scale_jitter",
                self.search_scale_jitter,
                Self::MAX_SCALE_JITTER,
            ),
            ("grayscale_prob", self.grayscale_prob, 1.0),
            ("flip_prob", self.flip_prob, 1.0),
            // The brightness factor U(1 − b, 1 + b) must not go negative.
            ("brightness_jitter", self.brightness_jitter, 1.0),
        ];
        for (key, v, max) in ranges {
            if !(0.0..=max).contains(&v) {
                return bad(key, format!("is {v}, expected a number from 0 to {max}"));
            }
        }
        let at_least = [
            // The search frame is drawn after the template, within max_gap (+ the growing increment).
            ("max_gap", self.max_gap, 1),
            // A template frame and a later search frame.
            ("min_sequence_frames", self.min_sequence_frames, 2),
            ("max_attempts", self.max_attempts, 1),
        ];
        for (key, v, min) in at_least {
            if v < min {
                return bad(key, format!("is {v}, expected at least {min}"));
            }
        }
        Ok(())
    }
}

/// One crop kind's parameters.
#[derive(Debug, Clone, Copy)]
pub struct CropSpec {
    pub factor: f64,
    pub size: u32,
    pub center_jitter: f64,
    pub scale_jitter: f64,
}

impl ProcessingConfig {
    pub fn template_spec(&self) -> CropSpec {
        CropSpec {
            factor: self.template_factor,
            size: self.template_size,
            center_jitter: self.template_center_jitter,
            scale_jitter: self.template_scale_jitter,
        }
    }
    pub fn search_spec(&self) -> CropSpec {
        CropSpec {
            factor: self.search_factor,
            size: self.search_size,
            center_jitter: self.search_center_jitter,
            scale_jitter: self.search_scale_jitter,
        }
    }
}

/// Standard normal draw (Box–Muller), so only `rand` is needed.
pub fn standard_normal(rng: &mut impl Rng) -> f64 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// The jittered extraction box of SPEC §6.
pub fn jitter_box(b: [f64; 4], spec: &CropSpec, rng: &mut impl Rng) -> [f64; 4] {
    let w = b[2] * (standard_normal(rng) * spec.scale_jitter).exp();
    let h = b[3] * (standard_normal(rng) * spec.scale_jitter).exp();
    let max_offset = (w * h).sqrt() * spec.center_jitter;
    let cx = b[0] + 0.5 * b[2] + max_offset * (rng.random::<f64>() - 0.5);
    let cy = b[1] + 0.5 * b[3] + max_offset * (rng.random::<f64>() - 0.5);
    [cx - 0.5 * w, cy - 0.5 * h, w, h]
}

/// A crop with its box, before augmentation.
#[derive(Debug, Clone)]
pub struct CroppedFrame {
    pub crop: Crop,
    /// Normalised `x, y, w, h` of the true box in crop coordinates.
    pub bbox: [f64; 4],
}

/// Jitter, crop and map the box; `None` when the crop must be rejected (all padding, or all padding on the token
/// grid).
pub fn crop_frame(
    image: &RgbImage,
    bbox: [f64; 4],
    spec: &CropSpec,
    patch_size: u32,
    rng: &mut impl Rng,
) -> Result<Option<CroppedFrame>> {
    let jittered = jitter_box(bbox, spec, rng);
    let crop = match crop_target(image, jittered, spec.factor, spec.size) {
        Ok(c) => c,
        // A jittered box can shrink below one pixel of crop; that draw is rejected like a padding-only crop.
        Err(DataError::Crop(_)) => return Ok(None),
        Err(e) => return Err(e),
    };
    if crop.is_all_padding() || crop.token_padding(patch_size).iter().all(|&p| p) {
        return Ok(None);
    }
    let mapped = map_box_to_crop(bbox, jittered, crop.resize_factor, spec.size);
    Ok(Some(CroppedFrame { crop, bbox: mapped }))
}

/// ITU-R 601 luma, replicated to three channels (OpenCV `RGB2GRAY`).
pub fn to_grayscale(img: &mut RgbImage) {
    for p in img.pixels_mut() {
        let [r, g, b] = p.0;
        let y = (0.299 * r as f32 + 0.587 * g as f32 + 0.114 * b as f32).round() as u8;
        p.0 = [y, y, y];
    }
}

/// Mirror image and normalised box.
pub fn flip_horizontal(img: &mut RgbImage, bbox: &mut [f64; 4]) {
    image::imageops::flip_horizontal_in_place(img);
    bbox[0] = 1.0 - bbox[0] - bbox[2];
}

/// Brightness factor then ImageNet normalisation, written planar (C, H, W) into `out`.
pub fn normalise_with_brightness(img: &RgbImage, brightness: f32, out: &mut [f32]) {
    let n = (img.width() * img.height()) as usize;
    debug_assert_eq!(out.len(), 3 * n);
    for (i, p) in img.as_raw().chunks_exact(3).enumerate() {
        for c in 0..3 {
            let v = (p[c] as f32 * brightness / 255.0).clamp(0.0, 1.0);
            out[c * n + i] = (v - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
        }
    }
}

/// A processed training pair: normalised planar crops and boxes.
#[derive(Debug, Clone)]
pub struct ProcessedPair {
    pub template: Vec<f32>,
    pub search: Vec<f32>,
    pub template_box: [f32; 4],
    pub search_box: [f32; 4],
}

/// Augments two crops (grayscale jointly, flip and brightness per crop) and normalises them.
pub fn augment_pair(
    cfg: &ProcessingConfig,
    mut template: CroppedFrame,
    mut search: CroppedFrame,
    rng: &mut impl Rng,
) -> ProcessedPair {
    if rng.random::<f64>() < cfg.grayscale_prob {
        to_grayscale(&mut template.crop.image);
        to_grayscale(&mut search.crop.image);
    }
    let mut finish = |f: &mut CroppedFrame| {
        if rng.random::<f64>() < cfg.flip_prob {
            flip_horizontal(&mut f.crop.image, &mut f.bbox);
        }
        let b = cfg.brightness_jitter;
        let factor = rng.random_range((1.0 - b).max(0.0)..=(1.0 + b)) as f32;
        let (w, h) = f.crop.image.dimensions();
        let mut data = vec![0.0f32; (3 * w * h) as usize];
        normalise_with_brightness(&f.crop.image, factor, &mut data);
        (data, f.bbox.map(|v| v as f32))
    };
    let (t, tb) = finish(&mut template);
    let (s, sb) = finish(&mut search);
    ProcessedPair {
        template: t,
        search: s,
        template_box: tb,
        search_box: sb,
    }
}

#[cfg(test)]
mod config_tests {
    use super::*;

    #[test]
    fn every_field_is_range_checked_naming_it() {
        ProcessingConfig::default().validate().unwrap();
        type Change = fn(&mut ProcessingConfig);
        let cases: [(&str, Change); 13] = [
            ("search_factor", |c| c.search_factor = f64::NAN),
            ("template_factor", |c| c.template_factor = -1.0),
            ("search_center_jitter", |c| c.search_center_jitter = -0.5),
            ("template_center_jitter", |c| {
                c.template_center_jitter = f64::NAN
            }),
            ("search_scale_jitter", |c| c.search_scale_jitter = 1e9),
            ("template_scale_jitter", |c| {
                c.template_scale_jitter = f64::INFINITY
            }),
            ("grayscale_prob", |c| c.grayscale_prob = 1.5),
            ("flip_prob", |c| c.flip_prob = -0.1),
            ("brightness_jitter", |c| c.brightness_jitter = 2.0),
            ("max_gap", |c| c.max_gap = 0),
            ("min_sequence_frames", |c| c.min_sequence_frames = 1),
            ("max_attempts", |c| c.max_attempts = 0),
            ("search_size", |c| c.search_size = 100),
        ];
        for (key, change) in cases {
            let mut c = ProcessingConfig::default();
            change(&mut c);
            match c.validate() {
                Err(DataError::ConfigField { key: k, .. }) => assert_eq!(k, key),
                other => panic!("{key}: {other:?}"),
            }
        }
    }

    #[test]
    fn unknown_keys_are_refused() {
        let json = serde_json::json!({ "search_centre_jitter": 2.0 });
        let err = serde_json::from_value::<ProcessingConfig>(json).unwrap_err();
        assert!(err.to_string().contains("search_centre_jitter"), "{err}");
    }
}
