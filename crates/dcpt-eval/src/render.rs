//! Drawing tracked boxes onto frames so a person can check a run by eye.

use std::path::Path;

pub use image::{Rgb, RgbImage};

use crate::error::{EvalError, Result};
use crate::results::write_atomic;

use crate::measures::BoxXywh;
use crate::plots::{register_font, FONT_FAMILY};

/// Draw the outline of `b` (`thickness` pixels, growing inwards), clipped to the image.
pub fn draw_box(img: &mut RgbImage, b: BoxXywh, color: Rgb<u8>, thickness: u32) {
    let (w, h) = img.dimensions();
    if w == 0 || h == 0 || !b.iter().all(|v| v.is_finite()) {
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

/// Encode `img` as PNG and write it atomically.
pub fn write_png(img: &RgbImage, path: &Path) -> Result<()> {
    let mut bytes = std::io::Cursor::new(Vec::new());
    img.write_to(&mut bytes, image::ImageFormat::Png)
        .map_err(|source| EvalError::Image {
            path: path.to_path_buf(),
            source,
        })?;
    write_atomic(path, bytes.get_ref())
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
}
