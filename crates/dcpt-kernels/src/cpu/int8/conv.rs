//! A stride-1 convolution on position-major maps as int8 GEMMs, one a tap: for `--precision int8`, the
//! corner head's first layer (3×3, 768 → 2·256 channels on the 16 × 16 search map: 906M multiply-adds, the
//! largest product outside the ViT blocks).
//!
//! Why one GEMM a tap and not one on the patches: the codes are per position (asymmetric u8 with a scale
//! and zero point each, as a token is quantised for the linear layers), and a patch row holds nine
//! positions with nine scales, which one row's dequantisation cannot undo. So each tap `t` multiplies, for
//! every output position, the codes of the input position it sees through that tap with the tap's weights
//! (O × C, per output channel), and the taps' dequantised products add up in f32. Where a tap falls in the
//! zero padding, its row has no codes and a zero scale, and adds exactly nothing.

use super::{linear_at, Epilogue, PackedI8, QuantizedRows};
use crate::cpu::activation::Activation;
use crate::cpu::detect::{self, Isa};

/// A convolution's weights as int8 panels, one [`PackedI8`] (O × C) a tap, and its f32 bias.
pub struct Int8Conv {
    o: usize,
    c: usize,
    kh: usize,
    kw: usize,
    padding: usize,
    /// Tap `ki·kw + kj`'s weights.
    taps: Vec<PackedI8>,
    bias: Vec<f32>,
    /// What the taps after the first add to the running sum besides their products.
    no_bias: Vec<f32>,
}

impl Int8Conv {
    /// `weight` (O, C, kh, kw) and `bias` (O) as PyTorch stores them, with `affine` (a per-output-channel
    /// `scale·y + shift` after the bias: an inference BatchNorm) folded in before quantisation, as
    /// [`nhwc::Conv::new`](crate::cpu::nhwc::Conv::new) folds it. A non-finite weight is an error naming its
    /// place.
    pub fn new(
        weight: &[f32],
        (o, c, kh, kw): (usize, usize, usize, usize),
        bias: &[f32],
        padding: usize,
        affine: Option<(&[f32], &[f32])>,
    ) -> Result<Self, String> {
        if weight.len() != o * c * kh * kw || bias.len() != o || kh == 0 || kw == 0 {
            return Err(format!(
                "int8 conv: weight of {} and bias of {} values for a ({o}, {c}, {kh}, {kw}) kernel",
                weight.len(),
                bias.len()
            ));
        }
        if let Some((scale, shift)) = affine {
            if scale.len() != o || shift.len() != o {
                return Err(format!(
                    "int8 conv: affine of {} and {} values for {o} outputs",
                    scale.len(),
                    shift.len()
                ));
            }
        }
        let scale = |j: usize| affine.map_or(1.0, |(s, _)| s[j]);
        let taps = (0..kh * kw)
            .map(|t| {
                let w: Vec<f32> = (0..o * c)
                    .map(|e| {
                        let (j, ci) = (e / c, e % c);
                        scale(j) * weight[(j * c + ci) * kh * kw + t]
                    })
                    .collect();
                PackedI8::new(o, c, &w).map_err(|e| format!("tap {t}: {e}"))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let bias = (0..o)
            .map(|j| match affine {
                Some((s, shift)) => s[j] * bias[j] + shift[j],
                None => bias[j],
            })
            .collect();
        Ok(Self {
            o,
            c,
            kh,
            kw,
            padding,
            taps,
            bias,
            no_bias: vec![0.0; o],
        })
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

    /// `out = act(conv(x) + bias)` for `x` the (b·h·w × C) positions of `b` images, dense and
    /// position-major, into `out` (b·oh·ow × O), on this machine's tier.
    pub fn forward(
        &self,
        x: &[f32],
        dims: (usize, usize, usize),
        out: &mut [f32],
        act: Activation,
    ) -> Result<(), String> {
        self.forward_at(detect::isa(), x, dims, out, act)
    }

    pub fn forward_at(
        &self,
        tier: Isa,
        x: &[f32],
        (b, h, w): (usize, usize, usize),
        out: &mut [f32],
        act: Activation,
    ) -> Result<(), String> {
        let (oh, ow) = self.out_size(h, w);
        let m = b * oh * ow;
        if x.len() != b * h * w * self.c || out.len() != m * self.o {
            return Err(format!(
                "int8 conv: {} inputs for {b} × {h} × {w} positions of {} channels, output of {} for \
                 {m} positions × {}",
                x.len(),
                self.c,
                out.len(),
                self.o
            ));
        }
        let codes = QuantizedRows::quantize(x, b * h * w, self.c);
        // The running sum goes back and forth between `out` and `other`, the last tap's landing in `out`.
        let mut other = vec![0f32; if self.taps.len() > 1 { m * self.o } else { 0 }];
        let into_out = |t: usize| (self.taps.len() - 1 - t).is_multiple_of(2);
        for (t, weight) in self.taps.iter().enumerate() {
            let (ki, kj) = (t / self.kw, t % self.kw);
            let rows = codes.gather(m, |i| {
                let (bi, q) = (i / (oh * ow), i % (oh * ow));
                // Out of the image on either side: `wrapping_sub` turned negatives into huge values.
                let iy = (q / ow + ki).wrapping_sub(self.padding);
                let ix = (q % ow + kj).wrapping_sub(self.padding);
                (iy < h && ix < w).then_some((bi * h + iy) * w + ix)
            });
            let (dst, src) = if into_out(t) {
                (&mut *out, &other[..])
            } else {
                (&mut other[..], &*out)
            };
            let epilogue = if t == 0 {
                Epilogue::Bias(&self.bias)
            } else {
                Epilogue::BiasResidual {
                    bias: &self.no_bias,
                    residual: src,
                }
            };
            linear_at(tier, &rows, weight, dst, epilogue);
        }
        act.apply(out);
        Ok(())
    }
}

impl QuantizedRows {
    /// `m` rows, row `i` a copy of this one's row `source(i)`, or where that is `None` a row that
    /// contributes nothing to a product (no codes, scale 0).
    pub(crate) fn gather(&self, m: usize, source: impl Fn(usize) -> Option<usize>) -> Self {
        let mut rows = Self::new(m, self.k);
        let kp = self.kp;
        for i in 0..m {
            match source(i) {
                Some(r) => {
                    rows.data[i * kp..(i + 1) * kp]
                        .copy_from_slice(&self.data[r * kp..(r + 1) * kp]);
                    rows.scale[i] = self.scale[r];
                    rows.zero[i] = self.zero[r];
                }
                None => {
                    rows.scale[i] = 0.0;
                    rows.zero[i] = 0;
                }
            }
        }
        rows
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random(len: usize, seed: u64, range: f32) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..len).map(|_| rng.random_range(-range..range)).collect()
    }

    /// The convolution in f64 on the f32 inputs: `act(Σ w·x + bias)` with zero padding.
    #[allow(clippy::too_many_arguments)]
    fn reference(
        x: &[f32],
        (b, h, w, c): (usize, usize, usize, usize),
        weight: &[f32],
        (o, kh, kw): (usize, usize, usize),
        bias: &[f32],
        pad: usize,
        (oh, ow): (usize, usize),
    ) -> Vec<f64> {
        let mut out = vec![0f64; b * oh * ow * o];
        for bi in 0..b {
            for oy in 0..oh {
                for ox in 0..ow {
                    for j in 0..o {
                        let mut s = bias[j] as f64;
                        for ki in 0..kh {
                            for kj in 0..kw {
                                let (iy, ix) =
                                    ((oy + ki).wrapping_sub(pad), (ox + kj).wrapping_sub(pad));
                                if iy >= h || ix >= w {
                                    continue;
                                }
                                for ci in 0..c {
                                    s += weight[((j * c + ci) * kh + ki) * kw + kj] as f64
                                        * x[((bi * h + iy) * w + ix) * c + ci] as f64;
                                }
                            }
                        }
                        out[((bi * oh + oy) * ow + ox) * o + j] = s.max(0.0);
                    }
                }
            }
        }
        out
    }

    /// Against the f64 convolution, within what the codes' rounding allows: each product's error is at most
    /// half a step of the input's code and of the weight's, summed over the taps' terms. Shapes with
    /// padding on every side, a 1×3 kernel without padding, two images, C not a multiple of the code group.
    #[test]
    fn matches_the_convolution_within_the_rounding_of_its_codes() {
        for (seed, (b, h, w, c), (o, kh, kw), pad) in [
            (1, (1, 16, 16, 64), (40, 3, 3), 1),
            (2, (2, 5, 7, 13), (9, 3, 3), 1),
            (3, (1, 4, 9, 30), (17, 1, 3), 0),
        ] {
            let x = random(b * h * w * c, seed, 1.0);
            let weight = random(o * c * kh * kw, seed + 10, 0.2);
            let bias = random(o, seed + 20, 0.5);
            let conv = Int8Conv::new(&weight, (o, c, kh, kw), &bias, pad, None).unwrap();
            let (oh, ow) = conv.out_size(h, w);
            let want = reference(&x, (b, h, w, c), &weight, (o, kh, kw), &bias, pad, (oh, ow));
            // Half a code step of x (range 2 over 255 steps) times |w| ≤ 0.2, plus half a weight step
            // (0.2 over 63) times |x| ≤ 1, for every term of the sum.
            let terms = (c * kh * kw) as f64;
            let bound = terms * (0.5 * 2.0 / 255.0 * 0.2 + 0.5 * 0.2 / 63.0 * 1.0);
            for tier in Isa::ALL.into_iter().filter(|&t| t <= detect::isa()) {
                let mut out = vec![f32::NAN; b * oh * ow * o];
                conv.forward_at(tier, &x, (b, h, w), &mut out, Activation::Relu)
                    .unwrap();
                let worst = out
                    .iter()
                    .zip(&want)
                    .map(|(&g, &e)| (g as f64 - e).abs())
                    .fold(0.0, f64::max);
                assert!(
                    worst <= bound,
                    "{tier}, {b}×{h}×{w}×{c} → {o} ({kh}×{kw}, pad {pad}): error {worst} > {bound}"
                );
                // Not trivially within: a tap dropped or read from the wrong position moves the outputs by
                // about their own size; the codes' errors stay a small fraction of it.
                let rms = |v: &mut dyn Iterator<Item = f64>| {
                    let (s, n) = v.fold((0.0, 0usize), |(s, n), e| (s + e * e, n + 1));
                    (s / n as f64).sqrt()
                };
                let error = rms(&mut out.iter().zip(&want).map(|(&g, &e)| g as f64 - e));
                let size = rms(&mut want.iter().copied());
                assert!(
                    error < 0.02 * size,
                    "{tier}: rms error {error} of rms {size}"
                );
            }
        }
    }

    /// The folded BatchNorm is applied as `nhwc::Conv` applies it, and shapes that do not fit are errors.
    #[test]
    fn folds_the_affine_and_refuses_wrong_shapes() {
        let (o, c) = (3, 4);
        let weight = random(o * c * 9, 5, 0.3);
        let bias = random(o, 6, 0.3);
        let (scale, shift) = (vec![2.0, -1.0, 0.5], vec![0.1, 0.2, -0.3]);
        let folded: Vec<f32> = (0..o * c * 9)
            .map(|e| weight[e] * scale[e / (c * 9)])
            .collect();
        let folded_bias: Vec<f32> = (0..o).map(|j| scale[j] * bias[j] + shift[j]).collect();
        let with_affine =
            Int8Conv::new(&weight, (o, c, 3, 3), &bias, 1, Some((&scale, &shift))).unwrap();
        let by_hand = Int8Conv::new(&folded, (o, c, 3, 3), &folded_bias, 1, None).unwrap();
        let x = random(5 * 5 * c, 7, 1.0);
        let (mut a, mut b) = (vec![0f32; 25 * o], vec![0f32; 25 * o]);
        with_affine
            .forward(&x, (1, 5, 5), &mut a, Activation::None)
            .unwrap();
        by_hand
            .forward(&x, (1, 5, 5), &mut b, Activation::None)
            .unwrap();
        assert_eq!(a, b);
        assert!(Int8Conv::new(&weight, (o, c, 3, 2), &bias, 1, None).is_err());
        assert!(with_affine
            .forward(&x[1..], (1, 5, 5), &mut a, Activation::None)
            .is_err());
    }
}
