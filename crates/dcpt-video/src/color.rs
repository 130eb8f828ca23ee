//! YUV 4:2:0 → RGB the way ffmpeg converts when it writes PNG frames: the matrix and range the stream declares
//! (BT.601 and limited range when it declares none), each chroma sample used for its 2×2 block of luma.

use image::RgbImage;

/// The luma/chroma matrix (Kr, Kb of H.264 Annex E table E-5).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Matrix {
    /// ITU-R BT.601 (SMPTE 170M, BT.470BG): ffmpeg's default.
    Bt601,
    Bt709,
    /// FCC 73.682.
    Fcc,
    Smpte240m,
    /// BT.2020 non-constant luminance.
    Bt2020,
}

impl Matrix {
    fn kr_kb(self) -> (f64, f64) {
        match self {
            Self::Bt601 => (0.299, 0.114),
            Self::Bt709 => (0.2126, 0.0722),
            Self::Fcc => (0.30, 0.11),
            Self::Smpte240m => (0.212, 0.087),
            Self::Bt2020 => (0.2627, 0.0593),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Bt601 => "BT.601",
            Self::Bt709 => "BT.709",
            Self::Fcc => "FCC",
            Self::Smpte240m => "SMPTE 240M",
            Self::Bt2020 => "BT.2020",
        }
    }
}

/// Matrix and range of a YUV stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ColorSpace {
    pub matrix: Matrix,
    /// Full range (0–255) instead of limited (Y 16–235, chroma 16–240).
    pub full_range: bool,
}

impl Default for ColorSpace {
    fn default() -> Self {
        Self {
            matrix: Matrix::Bt601,
            full_range: false,
        }
    }
}

impl std::fmt::Display for ColorSpace {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let range = if self.full_range { "full" } else { "limited" };
        write!(f, "{} {range} range", self.matrix.name())
    }
}

const SHIFT: u32 = 16;

/// Per-value tables of a colour space in 16.16 fixed point, so a pixel costs five lookups and three adds.
#[derive(Debug, Clone)]
pub struct YuvToRgb {
    y: [i32; 256],
    r_v: [i32; 256],
    g_u: [i32; 256],
    g_v: [i32; 256],
    b_u: [i32; 256],
}

impl YuvToRgb {
    pub fn new(cs: ColorSpace) -> Self {
        let (kr, kb) = cs.matrix.kr_kb();
        let kg = 1.0 - kr - kb;
        // Y' in [0, 1] and chroma in [-0.5, 0.5] from the code values.
        let (y_off, y_scale, c_scale) = if cs.full_range {
            (0.0, 1.0 / 255.0, 1.0 / 255.0)
        } else {
            (16.0, 1.0 / 219.0, 1.0 / 224.0)
        };
        let one = (1 << SHIFT) as f64 * 255.0;
        let mut t = Self {
            y: [0; 256],
            r_v: [0; 256],
            g_u: [0; 256],
            g_v: [0; 256],
            b_u: [0; 256],
        };
        for i in 0..256 {
            let yv = (i as f64 - y_off) * y_scale;
            let c = (i as f64 - 128.0) * c_scale;
            // The rounding half is folded into the luma term.
            t.y[i] = (yv * one + (1 << (SHIFT - 1)) as f64).round() as i32;
            t.r_v[i] = (2.0 * (1.0 - kr) * c * one).round() as i32;
            t.b_u[i] = (2.0 * (1.0 - kb) * c * one).round() as i32;
            t.g_u[i] = (-2.0 * kb * (1.0 - kb) / kg * c * one).round() as i32;
            t.g_v[i] = (-2.0 * kr * (1.0 - kr) / kg * c * one).round() as i32;
        }
        t
    }

    #[inline]
    fn pixel(&self, y: u8, u: u8, v: u8) -> [u8; 3] {
        let yy = self.y[y as usize];
        let clamp = |x: i32| (x >> SHIFT).clamp(0, 255) as u8;
        [
            clamp(yy + self.r_v[v as usize]),
            clamp(yy + self.g_u[u as usize] + self.g_v[v as usize]),
            clamp(yy + self.b_u[u as usize]),
        ]
    }

    /// Convert planar 4:2:0 planes (`strides` in bytes: Y, U, V) of a `width × height` picture. The planes must
    /// hold `height` luma rows and at least one chroma row of `⌈width/2⌉` samples.
    pub fn convert_420(
        &self,
        planes: [&[u8]; 3],
        strides: [usize; 3],
        width: u32,
        height: u32,
    ) -> RgbImage {
        let (w, h) = (width as usize, height as usize);
        let mut out = vec![0u8; w * h * 3];
        // Decoders may hand over ⌊h/2⌋ chroma rows for an odd height; the last luma row then reuses the last one.
        let chroma_rows = |plane: &[u8], stride: usize| (plane.len() / stride.max(1)).max(1);
        let (u_rows, v_rows) = (
            chroma_rows(planes[1], strides[1]),
            chroma_rows(planes[2], strides[2]),
        );
        for (row, line) in out.chunks_exact_mut(w * 3).enumerate() {
            let y_row = &planes[0][row * strides[0]..][..w];
            let u_row = &planes[1][(row / 2).min(u_rows - 1) * strides[1]..];
            let v_row = &planes[2][(row / 2).min(v_rows - 1) * strides[2]..];
            for (col, px) in line.chunks_exact_mut(3).enumerate() {
                px.copy_from_slice(&self.pixel(y_row[col], u_row[col / 2], v_row[col / 2]));
            }
        }
        RgbImage::from_raw(width, height, out).expect("buffer sized width × height × 3")
    }

    /// Convert a monochrome (4:0:0) luma plane: chroma is neutral (128), as ffmpeg fills it.
    pub fn convert_luma(&self, luma: &[u8], stride: usize, width: u32, height: u32) -> RgbImage {
        let w = width as usize;
        let mut out = vec![0u8; w * height as usize * 3];
        for (row, line) in out.chunks_exact_mut(w * 3).enumerate() {
            let y_row = &luma[row * stride..][..w];
            for (px, &y) in line.chunks_exact_mut(3).zip(y_row) {
                px.copy_from_slice(&self.pixel(y, 128, 128));
            }
        }
        RgbImage::from_raw(width, height, out).expect("buffer sized width × height × 3")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn convert(cs: ColorSpace, y: u8, u: u8, v: u8) -> [u8; 3] {
        let img = YuvToRgb::new(cs).convert_420([&[y; 4], &[u], &[v]], [2, 1, 1], 2, 2);
        img.get_pixel(1, 1).0
    }

    #[test]
    fn limited_range_black_white_and_grey() {
        for m in [Matrix::Bt601, Matrix::Bt709, Matrix::Bt2020] {
            let cs = ColorSpace {
                matrix: m,
                full_range: false,
            };
            assert_eq!(convert(cs, 16, 128, 128), [0, 0, 0]);
            assert_eq!(convert(cs, 235, 128, 128), [255, 255, 255]);
            assert_eq!(convert(cs, 126, 128, 128), [128, 128, 128]);
        }
    }

    #[test]
    fn primaries_match_the_matrices() {
        // BT.601 limited red: Y 81, U 90, V 240 (the textbook values).
        let bt601 = ColorSpace::default();
        let red = convert(bt601, 81, 90, 240);
        assert!(red[0] >= 253 && red[1] <= 2 && red[2] <= 2, "{red:?}");
        // BT.709 limited red: Y 63, U 102, V 240.
        let bt709 = ColorSpace {
            matrix: Matrix::Bt709,
            full_range: false,
        };
        let red = convert(bt709, 63, 102, 240);
        assert!(red[0] >= 253 && red[1] <= 2 && red[2] <= 2, "{red:?}");
        // The same code values read with the wrong matrix are visibly off.
        let wrong = convert(bt601, 63, 102, 240);
        assert!(wrong[1] > 10 || wrong[0] < 240, "{wrong:?}");
        // Full range: code values are the levels.
        let full = ColorSpace {
            matrix: Matrix::Bt601,
            full_range: true,
        };
        assert_eq!(convert(full, 0, 128, 128), [0, 0, 0]);
        assert_eq!(convert(full, 200, 128, 128), [200, 200, 200]);
    }

    #[test]
    fn chroma_covers_its_2x2_block() {
        // 4×2 picture: two chroma samples, left grey, right strongly red.
        let y = [126u8; 8];
        let img = YuvToRgb::new(ColorSpace::default()).convert_420(
            [&y, &[128, 128], &[128, 240]],
            [4, 2, 2],
            4,
            2,
        );
        for yy in 0..2 {
            assert_eq!(img.get_pixel(1, yy).0, [128, 128, 128]);
            assert!(img.get_pixel(2, yy).0[0] > 200);
        }
    }
}
