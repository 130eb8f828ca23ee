//! Convolutions (stride 1, groups 1, dilation 1) on position-major maps — (B, H, W, C) row-major, one row of C
//! channels per position, which is the layout of the ViT's tokens — as GEMMs on the [`amx`] backend.
//!
//! Rows of the GEMM's A are the patches ("im2row"), with K ordered (ki, kj, c) so that each kernel tap is a
//! copy of C contiguous channels; the weight (O, C, kh, kw) is reordered to (O, kh·kw·C) and packed once; the
//! output comes out position-major (positions × O), ready to be the next convolution's input without a
//! transpose. The inference paths of the DCP blocks and the corner head run on these: in bf16 (where their
//! NCHW im2col + fp32 GEMMs were overhead- and fp32-bound), and with [`Backend::Fp32`] the same code in f32
//! (the frozen fp32 and int8 models: DCP blocks x12 43 -> 30 ms against the per-layer ops on an AMD EPYC
//! Zen 3).
//!
//! Where the fp32 weights are the panel GEMM's (the AVX2 and AVX-512 tiers), the patches are not gathered:
//! the input is zero-padded once and each tile reads its rows of a tap straight from it
//! (`amx::panels::conv`, the same sums to the bit). One thread, Intel Xeon (Ice Lake), `cargo bench -p
//! dcpt-kernels --bench f32_gemm`: the DCP encoder (64 → 32) 0.102 → 0.077 ms, the head's first layer
//! (768 → 512) 13.0 → 12.3 ms, its second (256 → 128) 1.07 → 0.97 ms; the DCP decoder (32 → 64, K blocks
//! of 32) the same.

use std::cell::Cell;

use rayon::prelude::*;

use super::activation::Activation;
use super::amx::panels::PaddedMap;
use super::amx::{self, AmxError, Backend, Epilogue, PackedB, RowBlock};
use super::scratch::{with_packed_scratch, ScratchSlot};

type Result<T> = std::result::Result<T, AmxError>;

/// Below this many A values (64 Ki) the patches are gathered on one thread: waking the pool costs more.
const PARALLEL_MIN_VALUES: usize = 1 << 16;

/// A position-major map: `batch` images of `h` × `w` positions, position `p` (counted over the whole batch)
/// holding its `c` channels at `data[p·ld..p·ld + c]`. A stride `ld` > `c` reads some of the channels of a
/// wider map (one tower's half of the corner head's shared first layer).
#[derive(Debug, Clone, Copy)]
pub struct Map<'a> {
    pub data: &'a [f32],
    pub batch: usize,
    pub h: usize,
    pub w: usize,
    pub c: usize,
    pub ld: usize,
}

impl<'a> Map<'a> {
    /// A dense map, rows `c` apart.
    pub fn new(data: &'a [f32], (batch, h, w, c): (usize, usize, usize, usize)) -> Self {
        Self::strided(data, (batch, h, w, c), c)
    }

    pub fn strided(
        data: &'a [f32],
        (batch, h, w, c): (usize, usize, usize, usize),
        ld: usize,
    ) -> Self {
        Map {
            data,
            batch,
            h,
            w,
            c,
            ld,
        }
    }

    pub fn positions(&self) -> usize {
        self.batch * self.h * self.w
    }

    fn check(&self) -> Result<()> {
        let p = self.positions();
        if self.ld < self.c || (p > 0 && self.data.len() < (p - 1) * self.ld + self.c) {
            return Err(AmxError::Shape(format!(
                "nhwc map: {} values cannot hold {} × {} × {} positions of {} channels {} apart",
                self.data.len(),
                self.batch,
                self.h,
                self.w,
                self.c,
                self.ld
            )));
        }
        Ok(())
    }

    fn row(&self, p: usize) -> &'a [f32] {
        &self.data[p * self.ld..p * self.ld + self.c]
    }
}

/// A convolution's weight and bias, packed once for its backend.
pub struct Conv {
    o: usize,
    c: usize,
    kh: usize,
    kw: usize,
    padding: usize,
    /// (O, kh·kw·C), K ordered (ki, kj, c).
    weight: PackedB,
    bias: Vec<f32>,
}

impl Conv {
    /// `weight` (O, C, kh, kw) and `bias` (O) as PyTorch stores them. `affine`, a per-output-channel
    /// `scale·y + shift` after the bias (an inference BatchNorm), is folded into both: weights
    /// `scale·w`, bias `scale·b + shift` (in f32, before any bf16 rounding).
    pub fn new(
        backend: Backend,
        weight: &[f32],
        (o, c, kh, kw): (usize, usize, usize, usize),
        bias: &[f32],
        padding: usize,
        affine: Option<(&[f32], &[f32])>,
    ) -> Result<Self> {
        let k = kh * kw * c;
        if weight.len() != o * k || bias.len() != o {
            return Err(AmxError::Shape(format!(
                "nhwc conv: weight of {} and bias of {} values for a ({o}, {c}, {kh}, {kw}) kernel",
                weight.len(),
                bias.len()
            )));
        }
        if let Some((scale, shift)) = affine {
            if scale.len() != o || shift.len() != o {
                return Err(AmxError::Shape(format!(
                    "nhwc conv: affine of {} and {} values for {o} outputs",
                    scale.len(),
                    shift.len()
                )));
            }
        }
        let mut reordered = vec![0f32; o * k];
        for j in 0..o {
            let scale = affine.map_or(1.0, |(s, _)| s[j]);
            for ci in 0..c {
                for t in 0..kh * kw {
                    reordered[j * k + t * c + ci] = scale * weight[(j * c + ci) * kh * kw + t];
                }
            }
        }
        let bias = match affine {
            Some((scale, shift)) => bias
                .iter()
                .zip(scale.iter().zip(shift))
                .map(|(b, (s, t))| s * b + t)
                .collect(),
            None => bias.to_vec(),
        };
        Ok(Self {
            o,
            c,
            kh,
            kw,
            padding,
            weight: PackedB::new(backend, o, k, &reordered)?,
            bias,
        })
    }

    pub fn backend(&self) -> Backend {
        self.weight.backend()
    }

    pub fn out_channels(&self) -> usize {
        self.o
    }

    /// Output height and width for an `h` × `w` input.
    pub fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        (
            (h + 2 * self.padding + 1).saturating_sub(self.kh),
            (w + 2 * self.padding + 1).saturating_sub(self.kw),
        )
    }

    fn pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.padding == 0
    }

    /// `out` (output positions × O, row-major) ← `act(conv(x) + bias)`.
    pub fn forward(&self, x: Map, out: &mut [f32], act: Activation) -> Result<()> {
        x.check()?;
        let (oh, ow) = self.out_size(x.h, x.w);
        if x.c != self.c || x.h + 2 * self.padding < self.kh || x.w + 2 * self.padding < self.kw {
            return Err(AmxError::Shape(format!(
                "nhwc conv: a ({}, {}, {}) kernel (padding {}) on a {} × {} map of {} channels",
                self.c, self.kh, self.kw, self.padding, x.h, x.w, x.c
            )));
        }
        let m = x.batch * oh * ow;
        if out.len() != m * self.o {
            return Err(AmxError::Shape(format!(
                "nhwc conv: output of {} values for {m} positions × {} channels",
                out.len(),
                self.o
            )));
        }
        let epilogue = Epilogue::Bias(&self.bias);
        if self.pointwise() {
            amx::gemm(m, x.data, x.ld, &self.weight, out, self.o, epilogue)?;
        } else if let Some(panels) = self.weight.panels() {
            // The panel GEMM reads each tap's rows from the padded map: no patch matrix.
            with_padded(x, self.padding, |map| {
                amx::panels::conv(map, (self.kh, self.kw), panels, out, self.o, epilogue)
            });
        } else {
            self.gemm_on_patches(x, (oh, ow), out, epilogue)?;
        }
        act.apply(out);
        Ok(())
    }

    /// `out ← epilogue(patches(x) · Wᵀ)` through a gathered patch matrix (im2row): the bf16 tiles, and the
    /// `gemm` crate on the portable tier.
    fn gemm_on_patches(
        &self,
        x: Map,
        (oh, ow): (usize, usize),
        out: &mut [f32],
        epilogue: Epilogue,
    ) -> Result<()> {
        let m = x.batch * oh * ow;
        with_packed_scratch(self.backend(), [ScratchSlot::Patches], |[a]| {
            a.reshape(m, self.weight.k());
            self.im2row(x, (oh, ow), a.row_blocks_mut())?;
            amx::gemm_packed(a, &self.weight, out, self.o, epilogue)
        })
    }

    /// The patches of `x` as rows of A: row `p` (output position `p` over the batch) is, for each tap
    /// (ki, kj), the C channels of input position (oy + ki − pad, ox + kj − pad), zero outside the image.
    fn im2row(&self, x: Map, (oh, ow): (usize, usize), blocks: Vec<RowBlock>) -> Result<()> {
        let (c, k) = (self.c, self.weight.k());
        if c.is_multiple_of(32) {
            return self.im2row_by_taps(x, (oh, ow), blocks);
        }
        let fill = |mut block: RowBlock| -> Result<()> {
            // Gathered in f32, then converted by the backend's row writer while the row is in L1.
            let mut row = vec![0f32; k];
            for i in block.rows() {
                let (bi, q) = (i / (oh * ow), i % (oh * ow));
                let (oy, ox) = (q / ow, q % ow);
                for ki in 0..self.kh {
                    let iy = (oy + ki).wrapping_sub(self.padding);
                    for kj in 0..self.kw {
                        let ix = (ox + kj).wrapping_sub(self.padding);
                        let dst = &mut row[(ki * self.kw + kj) * c..][..c];
                        // Out of the image on either side: `wrapping_sub` turned negatives into huge values.
                        if iy < x.h && ix < x.w {
                            dst.copy_from_slice(x.row((bi * x.h + iy) * x.w + ix));
                        } else {
                            dst.fill(0.0);
                        }
                    }
                }
                block.write_row(i, &row)?;
            }
            Ok(())
        };
        if x.batch * oh * ow * k >= PARALLEL_MIN_VALUES {
            blocks.into_par_iter().try_for_each(fill)
        } else {
            blocks.into_iter().try_for_each(fill)
        }
    }
}

/// Runs `f` on `x` zero-padded by `pad` positions on every side, dense (rows of `x.c` channels), in this
/// thread's buffer (kept across calls; taken out of its cell while in use, so a re-entered call gets its
/// own).
fn with_padded<R>(x: Map, pad: usize, f: impl FnOnce(PaddedMap) -> R) -> R {
    thread_local! {
        static PADDED: Cell<Vec<f32>> = const { Cell::new(Vec::new()) };
    }
    let (h, w, c) = (x.h + 2 * pad, x.w + 2 * pad, x.c);
    let mut data = PADDED.with(|p| p.take());
    data.resize(x.batch * h * w * c, 0.0);
    for (b, image) in data.chunks_exact_mut(h * w * c).enumerate() {
        for (y, row) in image.chunks_exact_mut(w * c).enumerate() {
            let inside = y >= pad && y < pad + x.h;
            if !inside {
                row.fill(0.0);
                continue;
            }
            row[..pad * c].fill(0.0);
            row[(pad + x.w) * c..].fill(0.0);
            for (xx, dst) in row[pad * c..(pad + x.w) * c]
                .chunks_exact_mut(c)
                .enumerate()
            {
                dst.copy_from_slice(x.row((b * x.h + y - pad) * x.w + xx));
            }
        }
    }
    let result = f(PaddedMap {
        data: &data,
        batch: x.batch,
        h,
        w,
        c,
    });
    PADDED.with(|p| p.set(data));
    result
}

impl Conv {
    /// [`Conv::im2row`] where each tap's C channels fill whole tiles (C a multiple of 32, as in every layer of
    /// the model): each tap is converted straight from the input map into its tiles, with no f32 row copy.
    fn im2row_by_taps(
        &self,
        x: Map,
        (oh, ow): (usize, usize),
        blocks: Vec<RowBlock>,
    ) -> Result<()> {
        let c = self.c;
        let zeros = vec![0f32; c];
        let fill = |mut block: RowBlock| -> Result<()> {
            for i in block.rows() {
                let (bi, q) = (i / (oh * ow), i % (oh * ow));
                let (oy, ox) = (q / ow, q % ow);
                for ki in 0..self.kh {
                    let iy = (oy + ki).wrapping_sub(self.padding);
                    for kj in 0..self.kw {
                        let ix = (ox + kj).wrapping_sub(self.padding);
                        let src = if iy < x.h && ix < x.w {
                            x.row((bi * x.h + iy) * x.w + ix)
                        } else {
                            &zeros
                        };
                        block.write_row_segment(i, (ki * self.kw + kj) * c, src)?;
                    }
                }
            }
            Ok(())
        };
        if x.batch * oh * ow * self.weight.k() >= PARALLEL_MIN_VALUES {
            blocks.into_par_iter().try_for_each(fill)
        } else {
            blocks.into_iter().try_for_each(fill)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Where the weights are panels (the AVX2 and AVX-512 tiers), the convolution that reads the padded map
    /// tap by tap gives the patch matrix's product to the bit: maps whose width is not a multiple of a tile's
    /// rows, channels below, at and above one block of K (768), a batch of two, 3×3 and 1×3 kernels with and
    /// without padding.
    #[test]
    fn taps_from_the_padded_map_give_the_patch_products_bits() {
        if Conv::new(Backend::Fp32, &[0.0; 9], (1, 1, 3, 3), &[0.0], 1, None)
            .unwrap()
            .weight
            .panels()
            .is_none()
        {
            eprintln!(
                "skipped: no panel GEMM at the {} tier",
                crate::cpu::detect::isa()
            );
            return;
        }
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        for &(b, h, w, c, o, (kh, kw), pad) in &[
            (1, 16, 16, 64, 32, (3, 3), 1),
            (2, 5, 11, 3, 50, (3, 3), 1),
            (1, 7, 9, 800, 20, (3, 3), 1),
            (1, 4, 13, 40, 100, (1, 3), 0),
            (2, 3, 3, 8, 5, (3, 3), 0),
        ] {
            let x: Vec<f32> = (0..b * h * w * c)
                .map(|_| rng.random_range(-1.0f32..1.0))
                .collect();
            let wt: Vec<f32> = (0..o * c * kh * kw)
                .map(|_| rng.random_range(-0.2f32..0.2))
                .collect();
            let bias: Vec<f32> = (0..o).map(|_| rng.random_range(-0.5f32..0.5)).collect();
            let conv = Conv::new(Backend::Fp32, &wt, (o, c, kh, kw), &bias, pad, None).unwrap();
            let map = Map::new(&x, (b, h, w, c));
            let (oh, ow) = conv.out_size(h, w);
            let mut direct = vec![f32::NAN; b * oh * ow * o];
            conv.forward(map, &mut direct, Activation::None).unwrap();
            let mut patches = vec![f32::NAN; b * oh * ow * o];
            conv.gemm_on_patches(map, (oh, ow), &mut patches, Epilogue::Bias(&conv.bias))
                .unwrap();
            let same = direct
                .iter()
                .zip(&patches)
                .all(|(d, p)| d.to_bits() == p.to_bits());
            assert!(same, "{b}×{h}×{w}×{c} → {o}, {kh}×{kw} padding {pad}");
        }
    }

    /// The padding rows past M that `reshape` zeroes are what the GEMM multiplies but never stores; the
    /// fp32 path on a non-multiple-of-16 map checks the row bookkeeping of im2row against a direct sum.
    #[test]
    fn fp32_im2row_conv_matches_direct_sum() {
        let (b, h, w, c, o, k, pad) = (2, 5, 3, 3, 4, 3, 1);
        let x: Vec<f32> = (0..b * h * w * c)
            .map(|i| ((i * 7) % 11) as f32 - 5.0)
            .collect();
        let wt: Vec<f32> = (0..o * c * k * k)
            .map(|i| ((i * 5) % 7) as f32 - 3.0)
            .collect();
        let bias: Vec<f32> = (0..o).map(|j| j as f32).collect();
        let conv = Conv::new(Backend::Fp32, &wt, (o, c, k, k), &bias, pad, None).unwrap();
        let mut out = vec![0f32; b * h * w * o];
        conv.forward(Map::new(&x, (b, h, w, c)), &mut out, Activation::None)
            .unwrap();
        for bi in 0..b {
            for y in 0..h {
                for xx in 0..w {
                    for j in 0..o {
                        let mut s = bias[j];
                        for ci in 0..c {
                            for ki in 0..k {
                                for kj in 0..k {
                                    let (iy, ix) = (y + ki, xx + kj);
                                    if iy < pad || ix < pad || iy - pad >= h || ix - pad >= w {
                                        continue;
                                    }
                                    let v = x[((bi * h + iy - pad) * w + ix - pad) * c + ci];
                                    s += v * wt[((j * c + ci) * k + ki) * k + kj];
                                }
                            }
                        }
                        let got = out[((bi * h + y) * w + xx) * o + j];
                        assert_eq!(got, s, "({bi}, {y}, {xx}, {j})");
                    }
                }
            }
        }
    }
}
