//! The square context crop of SPEC §5, shared by the tracker and the training pipeline.
//!
//! Geometry follows the authors' `sample_target`: side `s = ceil(sqrt(w·h)·factor)`, corner
//! `x1 = round(cx − s/2)` (half to even, as Python's `round`), zero padding where the square leaves the image. Their
//! padding amounts are `max(0, −x1)` on the left and `max(x2 − W + 1, 0)` on the right, so a square that reaches the
//! right (bottom) border also turns the image's last column (row) into padding; the reference vectors show this and
//! we reproduce it.
//!
//! Resizing reproduces OpenCV's `INTER_LINEAR` on u8: half-pixel centres, horizontal weights clamped at the borders,
//! vertical weights not clamped (rows are), 11-bit fixed-point weights, and the rounding of its SIMD vertical pass.
//! An exact 2× reduction goes through OpenCV's fast area path, as `cv::resize` does. The padding mask is built at
//! crop size and resized the way OpenCV resizes a float mask; any non-zero value counts as padding.

use image::{GrayImage, RgbImage};

use crate::error::{DataError, Result};

/// A crop of SPEC §5: the resized square, its scale and where it is padding.
#[derive(Debug, Clone)]
pub struct Crop {
    /// `output_size × output_size` RGB.
    pub image: RgbImage,
    /// `output_size / s`: crop pixels per image pixel.
    pub resize_factor: f64,
    /// `output_size × output_size`, 255 where the crop is padding, 0 where it shows the image.
    pub padding_mask: GrayImage,
}

impl Crop {
    /// True when every pixel of the crop is padding.
    pub fn is_all_padding(&self) -> bool {
        self.padding_mask.as_raw().iter().all(|&m| m != 0)
    }

    /// The mask pooled to the token grid (`output_size / stride` per side) the way OSTrack does it, with
    /// nearest-neighbour downsampling (`F.interpolate` default): cell (i, j) takes the mask at
    /// (i·stride, j·stride). Row-major, true where padding.
    pub fn token_padding(&self, stride: u32) -> Vec<bool> {
        pool_padding(&self.padding_mask, stride)
    }
}

/// Token-grid pooling of a padding mask (see [`Crop::token_padding`]).
pub fn pool_padding(mask: &GrayImage, stride: u32) -> Vec<bool> {
    let stride = stride.max(1);
    let (w, h) = mask.dimensions();
    let (gw, gh) = (w / stride, h / stride);
    let mut out = Vec::with_capacity((gw * gh) as usize);
    for gy in 0..gh {
        for gx in 0..gw {
            out.push(mask.get_pixel(gx * stride, gy * stride)[0] != 0);
        }
    }
    out
}

/// Where the square sits in the image, before resizing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CropWindow {
    /// Top-left corner of the square in image pixels (may be negative).
    pub x1: i64,
    pub y1: i64,
    /// Side `s` of the square in image pixels.
    pub size: i64,
    /// Columns `[valid_x.0, valid_x.1)` and rows `[valid_y.0, valid_y.1)` of the square, in square coordinates,
    /// that show image content; the rest is padding. Empty ranges are possible.
    pub valid_x: (i64, i64),
    pub valid_y: (i64, i64),
}

/// Geometry of the crop of `bbox_xywh` (SPEC §5) in an image of `width × height`.
pub fn crop_window(
    bbox_xywh: [f64; 4],
    factor: f64,
    width: u32,
    height: u32,
) -> Result<CropWindow> {
    let [x, y, w, h] = bbox_xywh;
    if !crate::bbox::is_finite(&bbox_xywh) || !factor.is_finite() {
        return Err(DataError::Crop(format!(
            "box {bbox_xywh:?} or factor {factor} is not finite"
        )));
    }
    if !crate::bbox::has_positive_size(&bbox_xywh) {
        return Err(DataError::Crop(format!(
            "box {bbox_xywh:?} has a non-positive size"
        )));
    }
    let side = ((w * h).sqrt() * factor).ceil();
    if side < 1.0 {
        return Err(DataError::Crop(format!(
            "box {bbox_xywh:?} with factor {factor} gives crop side {side} < 1"
        )));
    }
    if side > 1.0e6 {
        return Err(DataError::Crop(format!(
            "box {bbox_xywh:?} with factor {factor} gives an absurd crop side {side}"
        )));
    }
    let s = side as i64;
    let x1 = (x + 0.5 * w - side * 0.5).round_ties_even() as i64;
    let y1 = (y + 0.5 * h - side * 0.5).round_ties_even() as i64;
    let (x2, y2) = (x1 + s, y1 + s);
    let (width, height) = (width as i64, height as i64);
    let x1_pad = (-x1).max(0);
    let y1_pad = (-y1).max(0);
    let x2_pad = (x2 - width + 1).max(0);
    let y2_pad = (y2 - height + 1).max(0);
    let valid = |lo: i64, hi: i64| {
        let hi = hi.max(lo);
        (lo.min(s), hi.min(s))
    };
    Ok(CropWindow {
        x1,
        y1,
        size: s,
        valid_x: valid(x1_pad, s - x2_pad),
        valid_y: valid(y1_pad, s - y2_pad),
    })
}

/// SPEC §5 crop: the square of side `ceil(sqrt(w·h)·factor)` around the box centre, zero padded, resized to
/// `output_size × output_size`.
pub fn crop_target(
    image: &RgbImage,
    bbox_xywh: [f64; 4],
    factor: f64,
    output_size: u32,
) -> Result<Crop> {
    if output_size == 0 {
        return Err(DataError::Crop("output size 0".into()));
    }
    let (width, height) = image.dimensions();
    if width == 0 || height == 0 {
        return Err(DataError::Crop("empty image".into()));
    }
    let win = crop_window(bbox_xywh, factor, width, height)?;
    let out = output_size as usize;
    let s = win.size as usize;
    let src = PaddedSource { image, win };
    let (pixels, mask) = if is_exact_half(s, out) {
        resize_area_half(&src, out)
    } else {
        resize_linear(&src, out)
    };
    let image = RgbImage::from_raw(output_size, output_size, pixels)
        .ok_or_else(|| DataError::Crop("internal: crop buffer size".into()))?;
    let padding_mask = GrayImage::from_raw(output_size, output_size, mask)
        .ok_or_else(|| DataError::Crop("internal: mask buffer size".into()))?;
    Ok(Crop {
        image,
        resize_factor: output_size as f64 / win.size as f64,
        padding_mask,
    })
}

/// Normalised `x, y, w, h` of `box_xywh` inside the crop taken around `extract_xywh` (SPEC §6): centre
/// `(out − 1)/2 + (c − c_extract)·resize_factor`, size `·resize_factor`, everything divided by `out`.
pub fn map_box_to_crop(
    box_xywh: [f64; 4],
    extract_xywh: [f64; 4],
    resize_factor: f64,
    output_size: u32,
) -> [f64; 4] {
    let out = output_size as f64;
    let half = (out - 1.0) / 2.0;
    let w = box_xywh[2] * resize_factor;
    let h = box_xywh[3] * resize_factor;
    let cx = half + (centre(box_xywh, 0) - centre(extract_xywh, 0)) * resize_factor;
    let cy = half + (centre(box_xywh, 1) - centre(extract_xywh, 1)) * resize_factor;
    [(cx - 0.5 * w) / out, (cy - 0.5 * h) / out, w / out, h / out]
}

/// Inverse of [`map_box_to_crop`]: a normalised crop box back to image `x, y, w, h`.
pub fn map_box_from_crop(
    crop_box_norm: [f64; 4],
    extract_xywh: [f64; 4],
    resize_factor: f64,
    output_size: u32,
) -> [f64; 4] {
    let out = output_size as f64;
    let half = (out - 1.0) / 2.0;
    let w = crop_box_norm[2] * out;
    let h = crop_box_norm[3] * out;
    let cx = crop_box_norm[0] * out + 0.5 * w;
    let cy = crop_box_norm[1] * out + 0.5 * h;
    let icx = centre(extract_xywh, 0) + (cx - half) / resize_factor;
    let icy = centre(extract_xywh, 1) + (cy - half) / resize_factor;
    let iw = w / resize_factor;
    let ih = h / resize_factor;
    [icx - 0.5 * iw, icy - 0.5 * ih, iw, ih]
}

fn centre(b: [f64; 4], axis: usize) -> f64 {
    b[axis] + 0.5 * b[axis + 2]
}

/// The padded square, read lazily so a large square is never materialised.
struct PaddedSource<'a> {
    image: &'a RgbImage,
    win: CropWindow,
}

impl PaddedSource<'_> {
    #[inline]
    fn is_padding(&self, cy: usize, cx: usize) -> bool {
        let (cx, cy) = (cx as i64, cy as i64);
        !(cx >= self.win.valid_x.0
            && cx < self.win.valid_x.1
            && cy >= self.win.valid_y.0
            && cy < self.win.valid_y.1)
    }

    #[inline]
    fn pixel(&self, cy: usize, cx: usize) -> [u8; 3] {
        if self.is_padding(cy, cx) {
            [0; 3]
        } else {
            let x = (self.win.x1 + cx as i64) as u32;
            let y = (self.win.y1 + cy as i64) as u32;
            self.image.get_pixel(x, y).0
        }
    }
}

/// OpenCV takes its fast area path when the scale is exactly 2 on both axes.
fn is_exact_half(src: usize, dst: usize) -> bool {
    let scale = 1.0 / (dst as f64 / src as f64);
    let iscale = scale.round();
    iscale == 2.0 && (scale - iscale).abs() < f64::EPSILON
}

fn resize_area_half(src: &PaddedSource, out: usize) -> (Vec<u8>, Vec<u8>) {
    let mut pixels = vec![0u8; out * out * 3];
    let mut mask = vec![0u8; out * out];
    for dy in 0..out {
        for dx in 0..out {
            let taps = [
                (2 * dy, 2 * dx),
                (2 * dy, 2 * dx + 1),
                (2 * dy + 1, 2 * dx),
                (2 * dy + 1, 2 * dx + 1),
            ];
            let mut sum = [2u32; 3];
            let mut padded = false;
            for (ty, tx) in taps {
                let p = src.pixel(ty, tx);
                for c in 0..3 {
                    sum[c] += p[c] as u32;
                }
                padded |= src.is_padding(ty, tx);
            }
            let o = (dy * out + dx) * 3;
            for c in 0..3 {
                pixels[o + c] = (sum[c] >> 2) as u8;
            }
            mask[dy * out + dx] = if padded { 255 } else { 0 };
        }
    }
    (pixels, mask)
}

const COEF_BITS: u32 = 11;
const COEF_SCALE: f32 = (1 << COEF_BITS) as f32;

/// One output coordinate of a linear resize: the two source taps and their weights.
#[derive(Debug, Clone, Copy)]
struct Tap {
    i0: usize,
    i1: usize,
    w0: i32,
    w1: i32,
    /// Whether the second tap has a non-zero float weight (the float mask sees any such tap).
    second: bool,
}

/// OpenCV's coordinate mapping; `clamp_weights` is true for the horizontal axis only, where OpenCV zeroes the
/// fraction at the borders. Vertically it keeps the fraction and clamps the row indices instead.
fn linear_taps(src: usize, dst: usize, clamp_weights: bool) -> Vec<Tap> {
    let scale = 1.0 / (dst as f64 / src as f64);
    let last = src as i64 - 1;
    (0..dst)
        .map(|d| {
            let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let mut si = f.floor() as i64;
            let mut frac = f - si as f32;
            if clamp_weights {
                if si < 0 {
                    frac = 0.0;
                    si = 0;
                }
                if si >= last {
                    frac = 0.0;
                    si = last;
                }
            }
            let w0 = ((1.0f32 - frac) * COEF_SCALE).round_ties_even() as i32;
            let w1 = (frac * COEF_SCALE).round_ties_even() as i32;
            Tap {
                i0: si.clamp(0, last) as usize,
                i1: (si + 1).clamp(0, last) as usize,
                w0,
                w1,
                second: frac != 0.0,
            }
        })
        .collect()
}

fn resize_linear(src: &PaddedSource, out: usize) -> (Vec<u8>, Vec<u8>) {
    let s = src.win.size as usize;
    let xt = linear_taps(s, out, true);
    let yt = linear_taps(s, out, false);
    let mut pixels = vec![0u8; out * out * 3];
    let mut mask = vec![0u8; out * out];

    // Horizontal pass per needed source row, exact integers (weights sum to 2^11), cached across output rows.
    let mut rows: Vec<Option<Vec<i32>>> = vec![None; s];
    let hrow = |sy: usize, rows: &mut Vec<Option<Vec<i32>>>| {
        if rows[sy].is_none() {
            let mut buf = vec![0i32; out * 3];
            for (dx, t) in xt.iter().enumerate() {
                let p0 = src.pixel(sy, t.i0);
                let p1 = src.pixel(sy, t.i1);
                for c in 0..3 {
                    buf[dx * 3 + c] = p0[c] as i32 * t.w0 + p1[c] as i32 * t.w1;
                }
            }
            rows[sy] = Some(buf);
        }
    };

    for (dy, ty) in yt.iter().enumerate() {
        hrow(ty.i0, &mut rows);
        hrow(ty.i1, &mut rows);
        let (r0, r1) = match (&rows[ty.i0], &rows[ty.i1]) {
            (Some(a), Some(b)) => (a, b),
            _ => unreachable!("rows filled just above"),
        };
        let orow = &mut pixels[dy * out * 3..(dy + 1) * out * 3];
        for ((o, &a), &b) in orow.iter_mut().zip(r0.iter()).zip(r1.iter()) {
            *o = vertical_fixed(a, b, ty.w0, ty.w1);
        }
        for (dx, tx) in xt.iter().enumerate() {
            let mut padded = src.is_padding(ty.i0, tx.i0);
            if tx.second {
                padded |= src.is_padding(ty.i0, tx.i1);
            }
            if ty.second {
                padded |= src.is_padding(ty.i1, tx.i0);
                if tx.second {
                    padded |= src.is_padding(ty.i1, tx.i1);
                }
            }
            mask[dy * out + dx] = if padded { 255 } else { 0 };
        }
        // Rows above the current window are never read again: the taps move down monotonically.
        for r in rows.iter_mut().take(ty.i0) {
            *r = None;
        }
    }
    (pixels, mask)
}

/// OpenCV's SIMD vertical step for u8: each product is taken `>> 4` then high-16, then `(sum + 2) >> 2`.
#[inline]
fn vertical_fixed(a: i32, b: i32, w0: i32, w1: i32) -> u8 {
    let a = ((a >> 4).clamp(i16::MIN as i32, i16::MAX as i32) * w0) >> 16;
    let b = ((b >> 4).clamp(i16::MIN as i32, i16::MAX as i32) * w1) >> 16;
    ((a + b + 2) >> 2).clamp(0, 255) as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn taps_match_opencv_mapping() {
        // Downscale 4 -> 2: centres at 0.5 and 2.5.
        let t = linear_taps(4, 2, true);
        assert_eq!((t[0].i0, t[0].w0, t[0].w1), (0, 1024, 1024));
        assert_eq!((t[1].i0, t[1].w0, t[1].w1), (2, 1024, 1024));
        // Upscale 2 -> 4: first output maps to -0.25, clamped horizontally, not vertically.
        let h = linear_taps(2, 4, true);
        assert_eq!((h[0].i0, h[0].w0, h[0].w1), (0, 2048, 0));
        let v = linear_taps(2, 4, false);
        assert_eq!((v[0].i0, v[0].i1, v[0].w0, v[0].w1), (0, 0, 512, 1536));
    }

    #[test]
    fn constant_image_stays_constant() {
        let img = RgbImage::from_pixel(50, 40, image::Rgb([200, 100, 7]));
        let c = crop_target(&img, [20.0, 15.0, 8.0, 6.0], 2.0, 33).unwrap();
        let centre = c.image.get_pixel(16, 16).0;
        assert_eq!(centre, [200, 100, 7]);
        assert!(!c.is_all_padding());
    }

    #[test]
    fn window_rejects_degenerate_boxes() {
        assert!(crop_window([0.0, 0.0, 0.0, 5.0], 2.0, 10, 10).is_err());
        assert!(crop_window([0.0, f64::NAN, 3.0, 5.0], 2.0, 10, 10).is_err());
        assert!(crop_window([0.0, 0.0, 0.01, 0.01], 2.0, 10, 10).is_ok());
    }
}
