//! BatchNorm + ReLU over (B, C, H, W) with given per-channel statistics, the batch statistics it normalises
//! with in training, and the folding of running statistics into a per-channel affine map for inference.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::storage::{slice, tensor, with};
use crate::cpu::activation::relu;

/// Per-channel statistics a BatchNorm normalises with.
#[derive(Debug, Clone)]
pub struct ChannelStats {
    pub mean: Vec<f32>,
    /// Biased variance (what the normalisation divides by).
    pub var: Vec<f32>,
}

/// Mean and biased variance per channel of a (B, C, H, W) tensor.
pub fn channel_stats(xs: &Tensor) -> Result<ChannelStats> {
    let (b, c, h, w) = xs.dims4()?;
    let p = h * w;
    with(xs, |x| {
        let n = (b * p) as f64;
        let mut mean = vec![0f64; c];
        let mut var = vec![0f64; c];
        for image in x.chunks_exact(c * p) {
            for (ci, plane) in image.chunks_exact(p).enumerate() {
                mean[ci] += plane.iter().map(|&v| v as f64).sum::<f64>();
            }
        }
        mean.iter_mut().for_each(|m| *m /= n);
        for image in x.chunks_exact(c * p) {
            for (ci, plane) in image.chunks_exact(p).enumerate() {
                let m = mean[ci];
                var[ci] += plane.iter().map(|&v| (v as f64 - m).powi(2)).sum::<f64>();
            }
        }
        ChannelStats {
            mean: mean.iter().map(|&m| m as f32).collect(),
            var: var.iter().map(|&v| (v / n) as f32).collect(),
        }
    })
}

struct BatchNormReluOp {
    stats: ChannelStats,
    eps: f32,
    /// The statistics are the batch's own, so the gradient flows through them too.
    batch_stats: bool,
}

impl BatchNormReluOp {
    fn rstd(&self) -> Vec<f32> {
        self.stats
            .var
            .iter()
            .map(|v| 1.0 / (v + self.eps).sqrt())
            .collect()
    }
}

impl CustomOp3 for BatchNormReluOp {
    fn name(&self) -> &'static str {
        "dcpt-batch-norm-relu"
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
        let (_, c, h, w) = xl.shape().dims4()?;
        let p = h * w;
        let (x, wt, bias) = (slice(xs, xl)?, slice(ws, wl)?, slice(bs, bl)?);
        let rstd = self.rstd();
        let mut out = vec![0f32; x.len()];
        for (o, x) in out.chunks_exact_mut(c * p).zip(x.chunks_exact(c * p)) {
            for ci in 0..c {
                let scale = rstd[ci] * wt[ci];
                let shift = bias[ci] - self.stats.mean[ci] * scale;
                o[ci * p..(ci + 1) * p]
                    .iter_mut()
                    .zip(&x[ci * p..(ci + 1) * p])
                    .for_each(|(o, &v)| *o = relu(v * scale + shift));
            }
        }
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }

    fn bwd(
        &self,
        xs: &Tensor,
        ws: &Tensor,
        bs: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, c, h, w) = xs.dims4()?;
        let p = h * w;
        let n = (b * p) as f32;
        let rstd = self.rstd();
        let mean = &self.stats.mean;
        let (dx, dw, db) = with(grad, |g| {
            with(xs, |x| {
                with(res, |y| {
                    with(ws, |wt| {
                        // Σ g·[y>0] and Σ g·[y>0]·x̂ per channel.
                        let mut sum_g = vec![0f32; c];
                        let mut sum_gx = vec![0f32; c];
                        for bi in 0..b {
                            for ci in 0..c {
                                let r = (bi * c + ci) * p..(bi * c + ci + 1) * p;
                                let (mut s1, mut s2) = (0f32, 0f32);
                                for ((&g, &x), &y) in
                                    g[r.clone()].iter().zip(&x[r.clone()]).zip(&y[r])
                                {
                                    if y > 0.0 {
                                        s1 += g;
                                        s2 += g * (x - mean[ci]) * rstd[ci];
                                    }
                                }
                                sum_g[ci] += s1;
                                sum_gx[ci] += s2;
                            }
                        }
                        let dx = xs.track_op().then(|| {
                            let mut dx = vec![0f32; x.len()];
                            for bi in 0..b {
                                for ci in 0..c {
                                    let r = (bi * c + ci) * p..(bi * c + ci + 1) * p;
                                    let k = wt[ci] * rstd[ci];
                                    let (mg, mgx) = (sum_g[ci] / n, sum_gx[ci] / n);
                                    for (((d, &g), &x), &y) in dx[r.clone()]
                                        .iter_mut()
                                        .zip(&g[r.clone()])
                                        .zip(&x[r.clone()])
                                        .zip(&y[r])
                                    {
                                        let gm = if y > 0.0 { g } else { 0.0 };
                                        *d = if self.batch_stats {
                                            let xhat = (x - mean[ci]) * rstd[ci];
                                            k * (gm - mg - xhat * mgx)
                                        } else {
                                            k * gm
                                        };
                                    }
                                }
                            }
                            dx
                        });
                        (dx, sum_gx, sum_g)
                    })
                })
            })
        })????;
        Ok((
            dx.map(|v| tensor(v, xs.shape())).transpose()?,
            ws.track_op().then(|| tensor(dw, ws.shape())).transpose()?,
            bs.track_op().then(|| tensor(db, bs.shape())).transpose()?,
        ))
    }
}

/// `relu(BN(x))` on (B, C, H, W) with the given per-channel statistics; `batch_stats` says they were computed
/// from `xs` itself (training mode), so that the gradient accounts for them.
pub fn batch_norm_relu(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stats: ChannelStats,
    eps: f64,
    batch_stats: bool,
) -> Result<Tensor> {
    let c = xs.dim(1)?;
    if weight.elem_count() != c
        || bias.elem_count() != c
        || stats.mean.len() != c
        || stats.var.len() != c
    {
        candle_core::bail!(
            "batch_norm_relu: {c} channels but weight {:?}",
            weight.dims()
        )
    }
    xs.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        BatchNormReluOp {
            stats,
            eps: eps as f32,
            batch_stats,
        },
    )
}

/// The inference BatchNorm `w·(y − mean)/√(var + eps) + b` as the per-channel affine map `scale·y + shift`
/// that a convolution applies in its epilogue: `scale = w/√(var + eps)`, `shift = b − mean·scale`.
pub fn fold_batch_norm(
    weight: &[f32],
    bias: &[f32],
    mean: &[f32],
    var: &[f32],
    eps: f32,
) -> (Vec<f32>, Vec<f32>) {
    let scale: Vec<f32> = weight
        .iter()
        .zip(var)
        .map(|(w, v)| w / (v + eps).sqrt())
        .collect();
    let shift = bias
        .iter()
        .zip(mean)
        .zip(&scale)
        .map(|((b, m), k)| b - m * k)
        .collect();
    (scale, shift)
}
