//! Element-wise differentiable ops: GELU, PReLU with one shared slope, and the residual addition (with an
//! optional per-sample scale for stochastic depth).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::storage::{rows_per_task, slice, tensor, values, with};
use crate::cpu::activation::{prelu as prelu_one, Activation};
use crate::cpu::simd;

struct GeluOp;

impl CustomOp1 for GeluOp {
    fn name(&self) -> &'static str {
        "dcpt-gelu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let mut out = slice(s, l)?.to_vec();
        let chunk = rows_per_task(out.len(), 1 << 14);
        out.par_chunks_mut(chunk).for_each(simd::gelu);
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, xs: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        if !xs.track_op() {
            return Ok(None);
        }
        let dx = with(grad, |g| {
            with(xs, |x| {
                let mut dx = g.to_vec();
                let chunk = rows_per_task(dx.len(), 1 << 14);
                dx.par_chunks_mut(chunk)
                    .zip(x.par_chunks(chunk))
                    .for_each(|(d, x)| simd::gelu_backward(x, d));
                dx
            })
        })??;
        Ok(Some(tensor(dx, xs.shape())?))
    }
}

/// Exact (erf) GELU.
pub fn gelu(xs: &Tensor) -> Result<Tensor> {
    xs.contiguous()?.apply_op1(GeluOp)
}

struct PReluOp;

impl CustomOp2 for PReluOp {
    fn name(&self) -> &'static str {
        "dcpt-prelu"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        a_s: &CpuStorage,
        al: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let a = slice(a_s, al)?[0];
        let out = slice(xs, xl)?.iter().map(|&v| prelu_one(v, a)).collect();
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }

    fn bwd(
        &self,
        xs: &Tensor,
        slope: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let a = values(slope)?[0];
        let (dx, da) = with(grad, |g| {
            with(xs, |x| {
                let dx = xs.track_op().then(|| {
                    x.iter()
                        .zip(g)
                        .map(|(&v, &g)| if v < 0.0 { a * g } else { g })
                        .collect::<Vec<f32>>()
                });
                let da = slope.track_op().then(|| {
                    x.iter()
                        .zip(g)
                        .map(|(&v, &g)| if v < 0.0 { v * g } else { 0.0 })
                        .sum::<f32>()
                });
                (dx, da)
            })
        })??;
        Ok((
            dx.map(|v| tensor(v, xs.shape())).transpose()?,
            da.map(|v| tensor(vec![v], slope.shape())).transpose()?,
        ))
    }
}

/// PReLU with one shared slope (a one-element tensor).
pub fn prelu(xs: &Tensor, slope: &Tensor) -> Result<Tensor> {
    if slope.elem_count() != 1 {
        candle_core::bail!("prelu: expected one shared slope, got {:?}", slope.dims())
    }
    xs.contiguous()?.apply_op2(&slope.contiguous()?, PReluOp)
}

/// PReLU with one shared slope, composed: `max(0, y) + a·min(0, y) = relu(y) − a·relu(−y)`.
pub fn prelu_composed(ys: &Tensor, slope: &Tensor) -> Result<Tensor> {
    let negative = ys.neg()?.relu()?.broadcast_mul(slope)?;
    ys.relu()? - negative
}

impl Activation {
    /// On a tensor with candle's differentiable ops (the composed path).
    pub fn apply_composed(self, ys: Tensor) -> Result<Tensor> {
        match self {
            Activation::None => Ok(ys),
            Activation::Gelu => ys.gelu_erf(),
            Activation::Relu => ys.relu(),
            Activation::PRelu(a) => prelu_composed(&ys, &Tensor::new(&[a], ys.device())?),
        }
    }
}

/// `x + s[b]·y` with one factor per sample (stochastic depth), or `x + y`.
struct ScaledAddOp {
    scales: Option<Vec<f32>>,
}

impl ScaledAddOp {
    fn scale_rows(&self, y: &[f32]) -> Vec<f32> {
        match &self.scales {
            None => y.to_vec(),
            Some(s) => {
                let per = y.len() / s.len();
                y.chunks_exact(per)
                    .zip(s)
                    .flat_map(|(c, &f)| c.iter().map(move |v| v * f))
                    .collect()
            }
        }
    }
}

impl CustomOp2 for ScaledAddOp {
    fn name(&self) -> &'static str {
        "dcpt-scaled-add"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ys: &CpuStorage,
        yl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, y) = (slice(xs, xl)?, slice(ys, yl)?);
        let out: Vec<f32> = match &self.scales {
            None => x.iter().zip(y).map(|(a, b)| a + b).collect(),
            Some(s) => {
                let per = x.len() / s.len();
                x.chunks_exact(per)
                    .zip(y.chunks_exact(per))
                    .zip(s)
                    .flat_map(|((x, y), &f)| x.iter().zip(y).map(move |(a, b)| a + f * b))
                    .collect()
            }
        };
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }

    fn bwd(
        &self,
        xs: &Tensor,
        ys: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dx = xs.track_op().then(|| grad.clone());
        let dy = if ys.track_op() {
            if self.scales.is_none() {
                Some(grad.clone())
            } else {
                Some(tensor(with(grad, |g| self.scale_rows(g))?, ys.shape())?)
            }
        } else {
            None
        };
        Ok((dx, dy))
    }
}

/// `x + y` for same-shaped tensors, or `x + s[b]·y` with `scales` (B, 1, 1) per sample.
pub fn residual_add(xs: &Tensor, ys: &Tensor, scales: Option<&Tensor>) -> Result<Tensor> {
    if xs.dims() != ys.dims() {
        candle_core::bail!("residual_add: {:?} vs {:?}", xs.dims(), ys.dims())
    }
    let scales = match scales {
        Some(s) => {
            let v = values(s)?;
            if v.len() != xs.dim(0)? {
                candle_core::bail!("residual_add: {} scales for batch {}", v.len(), xs.dim(0)?)
            }
            Some(v)
        }
        None => None,
    };
    xs.contiguous()?
        .apply_op2(&ys.contiguous()?, ScaledAddOp { scales })
}
