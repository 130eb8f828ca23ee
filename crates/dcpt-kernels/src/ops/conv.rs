//! 2-D convolution (NCHW, groups 1, dilation 1) with bias as im2col + GEMM, with inference epilogues (PReLU,
//! folded BatchNorm + ReLU) and the training compositions with the differentiable PReLU and BatchNorm+ReLU.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::batch_norm::{batch_norm_relu, channel_stats, fold_batch_norm, ChannelStats};
use super::elementwise::prelu;
use super::storage::{gradient_flows, slice, tensor, values, with};
use crate::cpu::activation::Activation;
use crate::cpu::gemm::{gemm, Mat, MatMut, Store, Threads};
use crate::cpu::im2col::{col2im, im2col, ConvGeometry};
use crate::cpu::{sum_partials, threads};

struct Conv2dOp {
    stride: usize,
    padding: usize,
    /// Inference only: a per-channel `scale·y + shift` after the bias (a folded BatchNorm).
    affine: Option<(Vec<f32>, Vec<f32>)>,
    /// Inference only: applied last.
    act: Activation,
}

fn geometry(x: &Shape, w: &Shape, stride: usize, padding: usize) -> Result<ConvGeometry> {
    ConvGeometry::new(x.dims4()?, w.dims4()?, stride, padding)
}

/// Images per task: one image after another with all threads in each GEMM when the batch is smaller than
/// the thread count (inference), otherwise images split over threads with single-threaded GEMMs (training).
fn images_per_task(b: usize) -> (usize, Threads) {
    if b < threads() {
        (b.max(1), Threads::All)
    } else {
        (b.div_ceil(threads()).max(1), Threads::One)
    }
}

/// The im2col matrix of one image, or the image itself for a pointwise convolution.
fn columns<'a>(g: &ConvGeometry, image: &'a [f32], cols: &'a mut [f32]) -> &'a [f32] {
    if g.pointwise() {
        image
    } else {
        im2col(
            image,
            (g.c, g.h, g.w),
            (g.kh, g.kw),
            g.stride,
            g.padding,
            (g.oh, g.ow),
            cols,
        );
        cols
    }
}

impl CustomOp3 for Conv2dOp {
    fn name(&self) -> &'static str {
        "dcpt-conv2d"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = geometry(xl.shape(), wl.shape(), self.stride, self.padding)?;
        let (x, wt, bias) = (slice(xs, xl)?, slice(ws, wl)?, slice(bs, bl)?);
        let (p, ckk) = (g.positions(), g.patch_len());
        let mut out = vec![0f32; g.b * g.output_len()];
        let (per, gemm_threads) = images_per_task(g.b);
        let weight = Mat::row_major(wt, g.o, ckk);
        out.par_chunks_mut(per * g.output_len())
            .zip(x.par_chunks(per * g.image_len()))
            .for_each(|(out, x)| {
                let mut cols = vec![0f32; if g.pointwise() { 0 } else { ckk * p }];
                for (dst, image) in out
                    .chunks_exact_mut(g.output_len())
                    .zip(x.chunks_exact(g.image_len()))
                {
                    let rhs = Mat::row_major(columns(&g, image, &mut cols), ckk, p);
                    dst.chunks_exact_mut(p)
                        .zip(bias)
                        .for_each(|(r, &v)| r.fill(v));
                    gemm(
                        MatMut::row_major(dst, g.o, p),
                        weight,
                        rhs,
                        1.0,
                        Store::Accumulate,
                        gemm_threads,
                    );
                    if let Some((scale, shift)) = &self.affine {
                        dst.chunks_exact_mut(p)
                            .zip(scale.iter().zip(shift))
                            .for_each(|(row, (&k, &m))| {
                                row.iter_mut().for_each(|v| *v = *v * k + m)
                            });
                    }
                }
            });
        self.act.apply(&mut out);
        Ok((CpuStorage::F32(out), Shape::from((g.b, g.o, g.oh, g.ow))))
    }

    fn bwd(
        &self,
        xs: &Tensor,
        ws: &Tensor,
        bs: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        if self.affine.is_some() || self.act != Activation::None {
            candle_core::bail!("dcpt-conv2d: an inference-only epilogue has no backward")
        }
        let g = geometry(xs.shape(), ws.shape(), self.stride, self.padding)?;
        let (p, ckk, chw) = (g.positions(), g.patch_len(), g.image_len());
        let (want_x, want_w, want_b) = (xs.track_op(), ws.track_op(), bs.track_op());
        let (dx, dw, db) = with(grad, |gr| {
            with(xs, |x| {
                with(ws, |wt| {
                    let weight = Mat::row_major(wt, g.o, ckk);
                    let mut dx = vec![0f32; if want_x { g.b * chw } else { 0 }];
                    let (per, gemm_threads) = images_per_task(g.b);
                    let tasks: Vec<(usize, &mut [f32])> = if want_x {
                        dx.chunks_mut(per * chw).enumerate().collect()
                    } else {
                        (0..g.b.div_ceil(per)).map(|t| (t, &mut [][..])).collect()
                    };
                    let partial: Vec<(Vec<f32>, Vec<f32>)> = tasks
                        .into_par_iter()
                        .map(|(t, dx)| {
                            let mut dw = vec![0f32; if want_w { g.o * ckk } else { 0 }];
                            let mut db = vec![0f32; if want_b { g.o } else { 0 }];
                            let mut cols = vec![0f32; if g.pointwise() { 0 } else { ckk * p }];
                            let mut dcols =
                                vec![0f32; if g.pointwise() || !want_x { 0 } else { ckk * p }];
                            let first = t * per;
                            for bi in first..(first + per).min(g.b) {
                                let image = &x[bi * chw..(bi + 1) * chw];
                                let gi = Mat::row_major(
                                    &gr[bi * g.output_len()..][..g.output_len()],
                                    g.o,
                                    p,
                                );
                                if want_b {
                                    let rows =
                                        gr[bi * g.output_len()..][..g.output_len()].chunks_exact(p);
                                    db.iter_mut()
                                        .zip(rows)
                                        .for_each(|(a, r)| *a += r.iter().sum::<f32>());
                                }
                                if want_w {
                                    let rhs = Mat::row_major(columns(&g, image, &mut cols), ckk, p);
                                    // dw (o, ckk) += g (o, p) · colsᵀ (p, ckk)
                                    let dwm = MatMut::row_major(&mut dw, g.o, ckk);
                                    gemm(dwm, gi, rhs.t(), 1.0, Store::Accumulate, gemm_threads);
                                }
                                if want_x {
                                    let local = bi - first;
                                    let dst = &mut dx[local * chw..(local + 1) * chw];
                                    // dcols (ckk, p) = wᵀ (ckk, o) · g (o, p), straight into dx when pointwise
                                    if g.pointwise() {
                                        let d = MatMut::row_major(dst, ckk, p);
                                        gemm(
                                            d,
                                            weight.t(),
                                            gi,
                                            1.0,
                                            Store::Overwrite,
                                            gemm_threads,
                                        );
                                    } else {
                                        let d = MatMut::row_major(&mut dcols, ckk, p);
                                        gemm(
                                            d,
                                            weight.t(),
                                            gi,
                                            1.0,
                                            Store::Overwrite,
                                            gemm_threads,
                                        );
                                        col2im(&dcols, &g, dst);
                                    }
                                }
                            }
                            (dw, db)
                        })
                        .collect();
                    let (pw, pb): (Vec<_>, Vec<_>) = partial.into_iter().unzip();
                    let dw = sum_partials(pw, if want_w { g.o * ckk } else { 0 });
                    let db = sum_partials(pb, if want_b { g.o } else { 0 });
                    (dx, dw, db)
                })
            })
        })???;
        Ok((
            want_x.then(|| tensor(dx, xs.shape())).transpose()?,
            want_w.then(|| tensor(dw, ws.shape())).transpose()?,
            want_b.then(|| tensor(db, bs.shape())).transpose()?,
        ))
    }
}

fn apply(xs: &Tensor, weight: &Tensor, bias: &Tensor, op: Conv2dOp) -> Result<Tensor> {
    let g = geometry(xs.shape(), weight.shape(), op.stride, op.padding)?;
    if bias.elem_count() != g.o {
        candle_core::bail!(
            "conv2d: bias {:?} vs kernel {:?}",
            bias.dims(),
            weight.dims()
        )
    }
    xs.contiguous()?
        .apply_op3(&weight.contiguous()?, &bias.contiguous()?, op)
}

/// `conv(x) + b`, differentiable.
pub fn conv2d(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let op = Conv2dOp {
        stride,
        padding,
        affine: None,
        act: Activation::None,
    };
    apply(xs, weight, bias, op)
}

/// `prelu(conv(x) + b)` with one shared slope: the PReLU in the convolution's epilogue when no gradient
/// flows, the differentiable op after it otherwise.
pub fn conv2d_prelu(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    slope: &Tensor,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    if gradient_flows(&[xs, weight, bias, slope]) {
        let ys = conv2d(xs, weight, bias, stride, padding)?;
        return prelu(&ys, slope);
    }
    let a = match values(slope)?[..] {
        [a] => a,
        _ => candle_core::bail!("prelu: expected one shared slope, got {:?}", slope.dims()),
    };
    let op = Conv2dOp {
        stride,
        padding,
        affine: None,
        act: Activation::PRelu(a),
    };
    apply(xs, weight, bias, op)
}

/// The BatchNorm that follows a convolution in [`conv2d_bn_relu`].
#[derive(Debug, Clone, Copy)]
pub struct BatchNormInput<'a> {
    pub weight: &'a Tensor,
    pub bias: &'a Tensor,
    pub running_mean: &'a Tensor,
    pub running_var: &'a Tensor,
    pub eps: f64,
    /// Normalise with the batch's own statistics (training mode) rather than the running ones.
    pub batch_stats: bool,
}

/// `relu(BN(conv(x) + b))`. With running statistics and no gradient the BatchNorm folds into a per-channel
/// affine map in the convolution's epilogue; otherwise the differentiable BatchNorm+ReLU op follows the
/// convolution. Returns the batch statistics it normalised with, when they were the batch's (for the caller's
/// running-statistics update).
pub fn conv2d_bn_relu(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    padding: usize,
    bn: BatchNormInput,
) -> Result<(Tensor, Option<ChannelStats>)> {
    if !bn.batch_stats && !gradient_flows(&[xs, weight, bias, bn.weight, bn.bias]) {
        let (w, b) = (values(bn.weight)?, values(bn.bias)?);
        let (mean, var) = (values(bn.running_mean)?, values(bn.running_var)?);
        let (scale, shift) = fold_batch_norm(&w, &b, &mean, &var, bn.eps as f32);
        let op = Conv2dOp {
            stride,
            padding,
            affine: Some((scale, shift)),
            act: Activation::Relu,
        };
        return Ok((apply(xs, weight, bias, op)?, None));
    }
    let ys = conv2d(xs, weight, bias, stride, padding)?;
    let (stats, batch) = if bn.batch_stats {
        (channel_stats(&ys)?, true)
    } else {
        let running = ChannelStats {
            mean: values(bn.running_mean)?,
            var: values(bn.running_var)?,
        };
        (running, false)
    };
    let out = batch_norm_relu(&ys, bn.weight, bn.bias, stats.clone(), bn.eps, batch)?;
    Ok((out, batch.then_some(stats)))
}

/// A stride-1 k×k convolution as shifted views + one matmul, for the composed path when gradients flow:
/// every piece (pad, narrow, stack, matmul) has a GEMM-speed backward, whereas candle's conv2d backward
/// computes the input gradient with a direct transposed-convolution loop that dominates a training step.
pub fn conv2d_unfolded(xs: &Tensor, weight: &Tensor, padding: usize) -> Result<Tensor> {
    let (b, c, h, w) = xs.dims4()?;
    let (o, _, k, _) = weight.dims4()?;
    let (out_h, out_w) = (h + 2 * padding + 1 - k, w + 2 * padding + 1 - k);
    let padded = xs
        .pad_with_zeros(2, padding, padding)?
        .pad_with_zeros(3, padding, padding)?;
    let mut shifted = Vec::with_capacity(k * k);
    for dy in 0..k {
        for dx in 0..k {
            shifted.push(padded.narrow(2, dy, out_h)?.narrow(3, dx, out_w)?);
        }
    }
    // (B, C, k·k, oh, ow): the column index c·k·k + dy·k + dx matches the kernel's (C, k, k) layout.
    let columns = Tensor::stack(&shifted, 2)?.reshape((b, c * k * k, out_h * out_w))?;
    weight
        .reshape((o, c * k * k))?
        .broadcast_left(b)?
        .matmul(&columns)?
        .reshape((b, o, out_h, out_w))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn unfolded_convolution_matches_candle_and_its_gradients() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 5, 7, 6), &dev).unwrap()).unwrap();
        let w = Var::from_tensor(&Tensor::randn(0f32, 1.0, (4, 5, 3, 3), &dev).unwrap()).unwrap();
        let ours = conv2d_unfolded(&x, &w, 1).unwrap();
        let theirs = x.conv2d(&w, 1, 1, 1, 1).unwrap();
        let diff = |a: &Tensor, b: &Tensor| {
            (a - b)
                .unwrap()
                .abs()
                .unwrap()
                .flatten_all()
                .unwrap()
                .max(0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        assert!(diff(&ours, &theirs) < 1e-4);
        let g1 = ours.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = theirs.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        assert!(diff(g1.get(&x).unwrap(), g2.get(&x).unwrap()) < 1e-3);
        assert!(diff(g1.get(&w).unwrap(), g2.get(&w).unwrap()) < 1e-3);
    }
}
