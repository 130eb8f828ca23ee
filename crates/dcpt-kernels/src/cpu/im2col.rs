//! Convolution as GEMM: the geometry of a 2-D convolution (NCHW, groups 1, dilation 1), im2col, and its adjoint
//! col2im for the input gradient.

use rayon::prelude::*;

/// Shapes of one convolution: input (b, c, h, w), kernel (o, c, kh, kw), output (b, o, oh, ow).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvGeometry {
    pub b: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub o: usize,
    pub kh: usize,
    pub kw: usize,
    pub oh: usize,
    pub ow: usize,
    pub stride: usize,
    pub padding: usize,
}

impl ConvGeometry {
    pub fn new(
        (b, c, h, w): (usize, usize, usize, usize),
        (o, wc, kh, kw): (usize, usize, usize, usize),
        stride: usize,
        padding: usize,
    ) -> candle_core::Result<Self> {
        if wc != c || stride == 0 || h + 2 * padding < kh || w + 2 * padding < kw {
            candle_core::bail!(
                "conv2d: input {:?} vs kernel {:?} (stride {stride}, padding {padding})",
                (b, c, h, w),
                (o, wc, kh, kw)
            )
        }
        Ok(Self {
            b,
            c,
            h,
            w,
            o,
            kh,
            kw,
            oh: (h + 2 * padding - kh) / stride + 1,
            ow: (w + 2 * padding - kw) / stride + 1,
            stride,
            padding,
        })
    }

    /// A 1×1, stride-1, unpadded convolution: a plain matmul over channels, no im2col.
    pub fn pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.padding == 0
    }

    /// Output positions per image.
    pub fn positions(&self) -> usize {
        self.oh * self.ow
    }

    /// Rows of the im2col matrix (c·kh·kw).
    pub fn patch_len(&self) -> usize {
        self.c * self.kh * self.kw
    }

    /// Values of one input image.
    pub fn image_len(&self) -> usize {
        self.c * self.h * self.w
    }

    /// Values of one output image.
    pub fn output_len(&self) -> usize {
        self.o * self.positions()
    }
}

/// Rows (c, ki, kj), columns (oy, ox): `cols[row, col] = image[c, oy·s + ki − pad, ox·s + kj − pad]` or 0.
pub fn im2col(
    image: &[f32],
    (c, h, w): (usize, usize, usize),
    (kh, kw): (usize, usize),
    stride: usize,
    padding: usize,
    (oh, ow): (usize, usize),
    cols: &mut [f32],
) {
    let p = oh * ow;
    let per_channel = kh * kw * p;
    let fill = |(ci, rows): (usize, &mut [f32])| {
        let plane = &image[ci * h * w..(ci + 1) * h * w];
        if stride == 1 {
            stride_one_rows(plane, (h, w), (kh, kw), padding, (oh, ow), rows);
            return;
        }
        for ki in 0..kh {
            for kj in 0..kw {
                let row = &mut rows[(ki * kw + kj) * p..(ki * kw + kj + 1) * p];
                for oy in 0..oh {
                    let iy = (oy * stride + ki) as isize - padding as isize;
                    let out_row = &mut row[oy * ow..(oy + 1) * ow];
                    if iy < 0 || iy >= h as isize {
                        out_row.fill(0.0);
                        continue;
                    }
                    let src = &plane[iy as usize * w..(iy as usize + 1) * w];
                    for (ox, v) in out_row.iter_mut().enumerate() {
                        let ix = (ox * stride + kj) as isize - padding as isize;
                        *v = if ix < 0 || ix >= w as isize {
                            0.0
                        } else {
                            src[ix as usize]
                        };
                    }
                }
            }
        }
    };
    if cols.len() >= 1 << 18 {
        cols.par_chunks_mut(per_channel).enumerate().for_each(fill);
    } else {
        cols.chunks_mut(per_channel).enumerate().for_each(fill);
    }
    debug_assert_eq!(cols.len(), c * kh * kw * p);
}

/// One channel's im2col rows for a stride-1 convolution. The maps are small (8 × 8 in the tiny model, 16 × 16 in
/// the paper's head and prompts), so the rows are zeroed in one pass and only the part of each tap that lies
/// inside the image is copied: per tap, the output rows whose input row exists and the output columns whose
/// input column does, one copy per row, or one copy for all of them when the tap's columns are the image's.
fn stride_one_rows(
    plane: &[f32],
    (h, w): (usize, usize),
    (kh, kw): (usize, usize),
    padding: usize,
    (oh, ow): (usize, usize),
    rows: &mut [f32],
) {
    let p = oh * ow;
    rows.fill(0.0);
    for ki in 0..kh {
        // Output rows oy with input row oy + ki − pad inside the image.
        let y_lo = padding.saturating_sub(ki).min(oh);
        let y_hi = (h + padding).saturating_sub(ki).clamp(y_lo, oh);
        for kj in 0..kw {
            let x_lo = padding.saturating_sub(kj).min(ow);
            let x_hi = (w + padding).saturating_sub(kj).clamp(x_lo, ow);
            if y_hi == y_lo || x_hi == x_lo {
                continue;
            }
            let row = &mut rows[(ki * kw + kj) * p..(ki * kw + kj + 1) * p];
            let (iy0, ix0, n) = (y_lo + ki - padding, x_lo + kj - padding, x_hi - x_lo);
            if n == w && n == ow {
                row[y_lo * ow..y_hi * ow].copy_from_slice(&plane[iy0 * w..(iy0 + y_hi - y_lo) * w]);
                continue;
            }
            for (dy, oy) in (y_lo..y_hi).enumerate() {
                let src = (iy0 + dy) * w + ix0;
                row[oy * ow + x_lo..oy * ow + x_hi].copy_from_slice(&plane[src..src + n]);
            }
        }
    }
}

/// The adjoint of [`im2col`]: adds each column entry back onto the pixel it was read from.
pub fn col2im(cols: &[f32], g: &ConvGeometry, image: &mut [f32]) {
    let p = g.positions();
    let (stride, padding) = (g.stride, g.padding);
    image.fill(0.0);
    for ci in 0..g.c {
        let plane = &mut image[ci * g.h * g.w..(ci + 1) * g.h * g.w];
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let row = &cols[((ci * g.kh + ki) * g.kw + kj) * p..][..p];
                // Stride 1: the output columns whose input column lies inside the image, as in `im2col`, are
                // one contiguous add per row that the compiler vectorises. Each pixel still receives its terms
                // in the same order, so the sums are the same bits as the general loop's.
                let lo = padding.saturating_sub(kj).min(g.ow);
                let hi = (g.w + padding).saturating_sub(kj).clamp(lo, g.ow);
                for oy in 0..g.oh {
                    let iy = (oy * stride + ki) as isize - padding as isize;
                    if iy < 0 || iy >= g.h as isize {
                        continue;
                    }
                    let dst = &mut plane[iy as usize * g.w..(iy as usize + 1) * g.w];
                    let src = &row[oy * g.ow..(oy + 1) * g.ow];
                    if stride == 1 {
                        if hi > lo {
                            let start = lo + kj - padding;
                            for (d, &v) in
                                dst[start..start + (hi - lo)].iter_mut().zip(&src[lo..hi])
                            {
                                *d += v;
                            }
                        }
                        continue;
                    }
                    for (ox, &v) in src.iter().enumerate() {
                        let ix = (ox * stride + kj) as isize - padding as isize;
                        if ix >= 0 && ix < g.w as isize {
                            dst[ix as usize] += v;
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod im2col_tests {
    use super::{col2im, im2col, ConvGeometry};

    /// (kernel, stride, padding) cases on small maps, with paddings wider than the kernel.
    const KERNELS_STRIDES_PADDINGS: [(usize, usize, usize); 6] = [
        (3, 1, 1),
        (1, 1, 3),
        (5, 1, 2),
        (2, 1, 0),
        (3, 2, 1),
        (3, 1, 6),
    ];

    /// col2im is the adjoint of im2col: <im2col(x), y> = <x, col2im(y)> for any x and y.
    #[test]
    fn col2im_is_the_adjoint() {
        for (k, stride, pad) in [
            (3, 1, 1),
            (3, 2, 1),
            (1, 1, 0),
            (5, 1, 2),
            (3, 1, 4),
            (1, 1, 2),
        ] {
            let g = ConvGeometry::new((1, 3, 6, 5), (2, 3, k, k), stride, pad).unwrap();
            let x: Vec<f32> = (0..g.image_len())
                .map(|i| ((i * 37) % 17) as f32 - 8.0)
                .collect();
            let y: Vec<f32> = (0..g.patch_len() * g.positions())
                .map(|i| ((i * 11) % 13) as f32 - 6.0)
                .collect();
            let mut cols = vec![0f32; y.len()];
            im2col(
                &x,
                (g.c, g.h, g.w),
                (g.kh, g.kw),
                stride,
                pad,
                (g.oh, g.ow),
                &mut cols,
            );
            let mut back = vec![0f32; x.len()];
            col2im(&y, &g, &mut back);
            let lhs: f64 = cols.iter().zip(&y).map(|(a, b)| (a * b) as f64).sum();
            let rhs: f64 = x.iter().zip(&back).map(|(a, b)| (a * b) as f64).sum();
            assert_eq!(lhs, rhs, "k{k} s{stride} p{pad}");
        }
    }

    /// The stride-1 row copies against the definition, including paddings wider than the kernel.
    #[test]
    fn im2col_matches_definition() {
        let (c, h, w) = (2, 5, 4);
        let image: Vec<f32> = (0..c * h * w).map(|i| i as f32 + 1.0).collect();
        for (k, stride, pad) in KERNELS_STRIDES_PADDINGS {
            let oh = (h + 2 * pad - k) / stride + 1;
            let ow = (w + 2 * pad - k) / stride + 1;
            let mut cols = vec![f32::NAN; c * k * k * oh * ow];
            im2col(&image, (c, h, w), (k, k), stride, pad, (oh, ow), &mut cols);
            for ci in 0..c {
                for ki in 0..k {
                    for kj in 0..k {
                        for oy in 0..oh {
                            for ox in 0..ow {
                                let iy = (oy * stride + ki) as isize - pad as isize;
                                let ix = (ox * stride + kj) as isize - pad as isize;
                                let inside =
                                    (0..h as isize).contains(&iy) && (0..w as isize).contains(&ix);
                                let expect = if inside {
                                    image[ci * h * w + iy as usize * w + ix as usize]
                                } else {
                                    0.0
                                };
                                let row = (ci * k + ki) * k + kj;
                                let got = cols[row * oh * ow + oy * ow + ox];
                                assert_eq!(
                                    got, expect,
                                    "k{k} s{stride} p{pad} c{ci} ({ki},{kj}) ({oy},{ox})"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    /// col2im against its definition, term by term in the definition's order (channel, tap, output row, output
    /// column), on values whose sums round: the stride-1 row adds must give the same bits as the general loop.
    #[test]
    fn col2im_is_the_definitions_bits() {
        for (k, stride, pad) in KERNELS_STRIDES_PADDINGS {
            let g = ConvGeometry::new((1, 3, 5, 4), (2, 3, k, k), stride, pad).unwrap();
            let p = g.positions();
            let cols: Vec<f32> = (0..g.patch_len() * p)
                .map(|i| ((i * 7919) % 1013) as f32 * 0.0137 - 6.9)
                .collect();
            let mut expect = vec![0f32; g.image_len()];
            for ci in 0..g.c {
                for ki in 0..k {
                    for kj in 0..k {
                        for oy in 0..g.oh {
                            for ox in 0..g.ow {
                                let iy = (oy * stride + ki) as isize - pad as isize;
                                let ix = (ox * stride + kj) as isize - pad as isize;
                                if (0..g.h as isize).contains(&iy)
                                    && (0..g.w as isize).contains(&ix)
                                {
                                    let row = (ci * k + ki) * k + kj;
                                    expect[ci * g.h * g.w + iy as usize * g.w + ix as usize] +=
                                        cols[row * p + oy * g.ow + ox];
                                }
                            }
                        }
                    }
                }
            }
            let mut got = vec![f32::NAN; g.image_len()];
            col2im(&cols, &g, &mut got);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&expect), "k{k} s{stride} p{pad}");
        }
    }
}
