//! Drawing tracked boxes onto frames so a person can check a run by eye.

pub use image::{Rgb, RgbImage};

use crate::font::{register_font, FONT_FAMILY};
use crate::measures::BoxXywh;

/// Draw the outline of `b` (`thickness` pixels, growing inwards), clipped to the image.
pub fn draw_box(img: &mut RgbImage, b: BoxXywh, color: Rgb<u8>, thickness: u32) {
    let (w, h) = img.dimensions();
    // Any finite box is drawn, clipped; a degenerate size still marks where a tracker put it.
    if w == 0 || h == 0 || !dcpt_data::bbox::is_finite(&b) {
        return;
    }
    let clamp_x = |v: f64| v.round().clamp(0.0, (w - 1) as f64) as u32;
    let clamp_y = |v: f64| v.round().clamp(0.0, (h - 1) as f64) as u32;
    let (x0, y0) = (clamp_x(b[0]), clamp_y(b[1]));
    let (x1, y1) = (clamp_x(b[0] + b[2] - 1.0), clamp_y(b[1] + b[3] - 1.0));
    for t in 0..thickness {
        let (top, bottom) = (y0.saturating_add(t).min(y1), y1.saturating_sub(t).max(y0));
        let (left, right) = (x0.saturating_add(t).min(x1), x1.saturating_sub(t).max(x0));
        for x in x0..=x1 {
            img.put_pixel(x, top, color);
            img.put_pixel(x, bottom, color);
        }
        for y in y0..=y1 {
            img.put_pixel(left, y, color);
            img.put_pixel(right, y, color);
        }
    }
}

/// Write `text` in white on a dark band at the top-left corner, `size` pixels high (the embedded DejaVu font).
pub fn draw_label(img: &mut RgbImage, text: &str, size: u32) {
    use plotters::prelude::*;
    let (w, h) = img.dimensions();
    if w == 0 || h == 0 {
        return;
    }
    register_font();
    let band_h = (size + size / 2).min(h);
    let band_w = ((text.chars().count() as u32 * size * 3) / 5 + size).min(w);
    for y in 0..band_h {
        for x in 0..band_w {
            let p = img.get_pixel_mut(x, y);
            p.0 = p.0.map(|c| c / 3);
        }
    }
    let area = BitMapBackend::with_buffer(img.as_mut(), (w, h)).into_drawing_area();
    let style = (FONT_FAMILY, size as f64).into_font().color(&WHITE);
    // Text that does not fit is clipped by the backend; a failure only loses the label.
    let _ = area.draw(&Text::new(
        text.to_string(),
        ((size / 3) as i32, (size / 4) as i32),
        style,
    ));
    let _ = area.present();
}

/// Colour of the tracked box in `dcpt track`'s renders.
pub const TRACKED_COLOR: Rgb<u8> = Rgb([0, 255, 0]);

/// Mark a tracked frame for a person to look at: the box, and a label with the frame's index in the source and,
/// when known, the tracking rate so far. Line and text scale with the frame.
pub fn annotate_tracked_frame(image: &mut RgbImage, index: usize, b: BoxXywh, fps: Option<f64>) {
    let thickness = (image.width().min(image.height()) / 200).max(2);
    draw_box(image, b, TRACKED_COLOR, thickness);
    let label = match fps {
        Some(f) => format!("frame {index}  {f:.1} fps"),
        None => format!("frame {index}"),
    };
    let size = (image.height() / 24).clamp(12, 48);
    draw_label(image, &label, size);
}

/// Colours of the trackers' boxes in comparison renders, in the order the trackers are given; the ground truth
/// is drawn in [`GROUND_TRUTH_COLOR`].
pub const TRACKER_COLORS: [Rgb<u8>; 6] = [
    Rgb([255, 64, 64]),
    Rgb([64, 160, 255]),
    Rgb([255, 200, 0]),
    Rgb([255, 80, 255]),
    Rgb([0, 230, 230]),
    Rgb([255, 140, 0]),
];
pub const GROUND_TRUTH_COLOR: Rgb<u8> = Rgb([0, 255, 0]);

/// One tracker's panel of a side-by-side comparison frame.
pub struct Panel<'a> {
    pub name: &'a str,
    pub color: Rgb<u8>,
    /// The tracker's box on this frame.
    pub bbox: BoxXywh,
}

/// One frame of a comparison: a copy of `frame` per tracker, placed left to right, each with the ground truth
/// (when the target is annotated on this frame) and that tracker's box, labelled with its name, the frame index
/// and its IoU. Panels are separated by a 4-pixel dark gap.
pub fn side_by_side(
    frame: &RgbImage,
    index: usize,
    ground_truth: Option<BoxXywh>,
    panels: &[Panel<'_>],
) -> RgbImage {
    const GAP: u32 = 4;
    let (w, h) = frame.dimensions();
    let n = panels.len().max(1) as u32;
    let mut out = RgbImage::from_pixel(w * n + GAP * (n - 1), h, Rgb([16, 16, 16]));
    let thickness = (w.min(h) / 160).max(2);
    let label_size = (h / 16).clamp(12, 48);
    for (i, p) in panels.iter().enumerate() {
        let mut img = frame.clone();
        let iou = ground_truth.map(|gt| crate::measures::iou(&p.bbox, &gt));
        if let Some(gt) = ground_truth {
            draw_box(&mut img, gt, GROUND_TRUTH_COLOR, (thickness / 2).max(1));
        }
        draw_box(&mut img, p.bbox, p.color, thickness);
        let label = match iou {
            Some(v) if v.is_finite() => format!("{}  frame {index}  IoU {v:.2}", p.name),
            _ => format!("{}  frame {index}  (target not annotated)", p.name),
        };
        draw_label(&mut img, &label, label_size);
        image::imageops::replace(&mut out, &img, (i as u32 * (w + GAP)) as i64, 0);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn label_writes_light_text_on_a_dark_band() {
        let mut img = RgbImage::from_pixel(320, 180, Rgb([120, 120, 120]));
        draw_label(&mut img, "frame 12  3.4 fps", 16);
        let band = (0..24u32).flat_map(|y| (0..100u32).map(move |x| (x, y)));
        let (mut light, mut dark) = (0, 0);
        for (x, y) in band {
            let v = img.get_pixel(x, y).0[0];
            if v > 200 {
                light += 1;
            } else if v == 40 {
                dark += 1;
            }
        }
        assert!(light > 30 && dark > 300, "light {light} dark {dark}");
        // Below the band the frame is untouched.
        assert_eq!(img.get_pixel(10, 100).0, [120, 120, 120]);
    }

    #[test]
    fn side_by_side_places_one_panel_per_tracker_with_its_box() {
        let frame = RgbImage::from_pixel(100, 80, Rgb([50, 50, 50]));
        let gt = [40.0, 40.0, 20.0, 20.0];
        let panels = [
            Panel {
                name: "A",
                color: TRACKER_COLORS[0],
                bbox: [10.0, 50.0, 20.0, 20.0],
            },
            Panel {
                name: "B",
                color: TRACKER_COLORS[1],
                bbox: gt,
            },
        ];
        let out = side_by_side(&frame, 3, Some(gt), &panels);
        assert_eq!(out.dimensions(), (204, 80));
        // A's box is drawn in the left panel only, B's in the right one (offset by the panel width and the gap).
        assert_eq!(*out.get_pixel(10, 60), TRACKER_COLORS[0]);
        assert_eq!(*out.get_pixel(104 + 10, 60), Rgb([50, 50, 50]));
        assert_eq!(*out.get_pixel(104 + 40, 50), TRACKER_COLORS[1]);
        // The ground truth shows where the tracker's box does not cover it.
        assert_eq!(*out.get_pixel(40, 50), GROUND_TRUTH_COLOR);
        // The gap between the panels.
        assert_eq!(*out.get_pixel(101, 60), Rgb([16, 16, 16]));
    }
}
