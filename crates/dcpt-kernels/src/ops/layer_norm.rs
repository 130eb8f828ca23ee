//! LayerNorm over the last axis.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::storage::{rows_per_task, slice, tensor, with};
use crate::cpu::{simd, sum_partials};

struct LayerNormOp {
    eps: f32,
}

/// Mean and 1/std of one row (f32, as candle's composed LayerNorm).
fn row_stats(x: &[f32], eps: f32) -> (f32, f32) {
    let d = x.len() as f32;
    let mean = x.iter().sum::<f32>() / d;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d;
    (mean, 1.0 / (var + eps).sqrt())
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "dcpt-layer-norm"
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
        let (x, w, b) = (slice(xs, xl)?, slice(ws, wl)?, slice(bs, bl)?);
        let d = w.len();
        let mut out = vec![0f32; x.len()];
        let rows = rows_per_task(x.len() / d, 64) * d;
        out.par_chunks_mut(rows)
            .zip(x.par_chunks(rows))
            .for_each(|(o, x)| {
                for (o, x) in o.chunks_exact_mut(d).zip(x.chunks_exact(d)) {
                    simd::layer_norm_row(x, w, b, self.eps, o);
                }
            });
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }

    fn bwd(
        &self,
        xs: &Tensor,
        ws: &Tensor,
        bs: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = ws.elem_count();
        let eps = self.eps;
        let (dx, dw, db) = with(grad, |g| {
            with(xs, |x| {
                with(ws, |w| {
                    let mut dx = vec![0f32; x.len()];
                    let rows = rows_per_task(x.len() / d, 64) * d;
                    let partial: Vec<(Vec<f32>, Vec<f32>)> = dx
                        .par_chunks_mut(rows)
                        .zip(x.par_chunks(rows).zip(g.par_chunks(rows)))
                        .map(|(dx, (x, g))| {
                            let mut dw = vec![0f32; d];
                            let mut db = vec![0f32; d];
                            let mut xhat = vec![0f32; d];
                            for ((dx, x), g) in dx
                                .chunks_exact_mut(d)
                                .zip(x.chunks_exact(d))
                                .zip(g.chunks_exact(d))
                            {
                                let (mean, rstd) = row_stats(x, eps);
                                let (mut s1, mut s2) = (0f32, 0f32);
                                for i in 0..d {
                                    xhat[i] = (x[i] - mean) * rstd;
                                    let gh = g[i] * w[i];
                                    s1 += gh;
                                    s2 += gh * xhat[i];
                                    dw[i] += g[i] * xhat[i];
                                    db[i] += g[i];
                                }
                                let (s1, s2) = (s1 / d as f32, s2 / d as f32);
                                for i in 0..d {
                                    dx[i] = rstd * (g[i] * w[i] - s1 - xhat[i] * s2);
                                }
                            }
                            (dw, db)
                        })
                        .collect();
                    let (pw, pb): (Vec<_>, Vec<_>) = partial.into_iter().unzip();
                    (dx, sum_partials(pw, d), sum_partials(pb, d))
                })
            })
        })???;
        Ok((
            xs.track_op().then(|| tensor(dx, xs.shape())).transpose()?,
            ws.track_op().then(|| tensor(dw, ws.shape())).transpose()?,
            bs.track_op().then(|| tensor(db, bs.shape())).transpose()?,
        ))
    }
}

/// LayerNorm over the last axis.
pub fn layer_norm(xs: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    let d = weight.elem_count();
    if xs.dim(candle_core::D::Minus1)? != d || bias.elem_count() != d {
        candle_core::bail!(
            "layer_norm: input {:?} vs weight {:?}",
            xs.dims(),
            weight.dims()
        )
    }
    xs.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        LayerNormOp { eps: eps as f32 },
    )
}
