//! Differentiable fused ops for the CPU training path: candle custom ops whose forward and backward are
//! each one pass over contiguous f32 buffers (GEMMs through the same `sgemm` as the inference kernels).
//!
//! Composed candle ops give a training step hundreds of graph nodes per block, each allocating its result and
//! many dispatching tiny element-wise loops to candle's spinning thread pool; the backward of a broadcast
//! (bias, per-sample scale) adds a strided reduction. Here a linear layer, a LayerNorm, the attention core,
//! GELU, PReLU, a convolution, BatchNorm+ReLU and the residual additions are one node each, and a parameter
//! that does not track a gradient (a frozen tensor) gets no gradient computed.
//!
//! They are used when [`usable`] holds: CPU, f32, fast kernels enabled, and some input tracking a gradient
//! (without one, the inference kernels of [`crate::kernels`] run instead). Every backward is tested against
//! candle's composed ops in `tests/autograd.rs`.

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, Device, Layout, Result, Shape, Storage, Tensor,
};
use rayon::prelude::*;

use crate::kernels::{self, im2col, sgemm, simd, SendPtr};

/// Whether the fused differentiable ops may run for these tensors.
pub fn usable(ts: &[&Tensor]) -> bool {
    kernels::enabled()
        && ts
            .iter()
            .all(|t| t.device().is_cpu() && t.dtype() == candle_core::DType::F32)
}

fn slice<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("fused op called on a non-contiguous tensor"),
    }
}

/// Runs `f` on the contiguous f32 data of `t`.
fn with<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let t = t.contiguous()?;
    let (s, l) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*s else {
        candle_core::bail!("fused op called on a non-CPU tensor")
    };
    Ok(f(slice(cpu, l)?))
}

fn tensor(v: Vec<f32>, shape: &Shape) -> Result<Tensor> {
    Tensor::from_vec(v, shape.clone(), &Device::Cpu)
}

/// Sums of the columns of a row-major (rows, n) matrix.
fn column_sums(g: &[f32], n: usize) -> Vec<f32> {
    let mut acc = vec![0f32; n];
    for row in g.chunks_exact(n) {
        acc.iter_mut().zip(row).for_each(|(a, v)| *a += v);
    }
    acc
}

/// Splits `rows` rows into one contiguous range per thread (at least `min_rows` each).
fn row_chunks(rows: usize, min_rows: usize) -> usize {
    rows.div_ceil(kernels::threads()).max(min_rows).max(1)
}

// ---------------------------------------------------------------------------------------------------------
// Linear

struct LinearOp;

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "dcpt-linear"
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
        let (n, k) = wl.shape().dims2()?;
        let dims = xl.shape().dims();
        let m = x.len() / k;
        let mut out = vec![0f32; m * n];
        out.chunks_exact_mut(n).for_each(|r| r.copy_from_slice(b));
        // SAFETY: x (m, k) row-major; wᵀ read as (k, n) with strides (1, k); out (m, n).
        unsafe {
            sgemm(
                m,
                n,
                k,
                x.as_ptr(),
                k,
                1,
                w.as_ptr(),
                1,
                k,
                out.as_mut_ptr(),
                n,
                1.0,
                true,
                true,
            );
        }
        let mut shape = dims.to_vec();
        *shape.last_mut().expect("rank ≥ 1") = n;
        Ok((CpuStorage::F32(out), Shape::from(shape)))
    }

    fn bwd(
        &self,
        xs: &Tensor,
        ws: &Tensor,
        bs: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (n, k) = ws.dims2()?;
        let (gx, gw, gb) = with(grad, |g| {
            let m = g.len() / n;
            let gx = xs.track_op().then(|| {
                with(ws, |w| {
                    let mut dx = vec![0f32; m * k];
                    // dx (m, k) = g (m, n) · w (n, k)
                    unsafe {
                        sgemm(
                            m,
                            k,
                            n,
                            g.as_ptr(),
                            n,
                            1,
                            w.as_ptr(),
                            k,
                            1,
                            dx.as_mut_ptr(),
                            k,
                            1.0,
                            false,
                            true,
                        );
                    }
                    dx
                })
            });
            let gw = ws.track_op().then(|| {
                with(xs, |x| {
                    let mut dw = vec![0f32; n * k];
                    // dw (n, k) = gᵀ (n, m) · x (m, k)
                    unsafe {
                        sgemm(
                            n,
                            k,
                            m,
                            g.as_ptr(),
                            1,
                            n,
                            x.as_ptr(),
                            k,
                            1,
                            dw.as_mut_ptr(),
                            k,
                            1.0,
                            false,
                            true,
                        );
                    }
                    dw
                })
            });
            let gb = bs.track_op().then(|| column_sums(g, n));
            (gx, gw, gb)
        })?;
        Ok((
            gx.transpose()?.map(|v| tensor(v, xs.shape())).transpose()?,
            gw.transpose()?.map(|v| tensor(v, ws.shape())).transpose()?,
            gb.map(|v| tensor(v, bs.shape())).transpose()?,
        ))
    }
}

/// `x·wᵀ + b` over the last axis: x (…, K), w (N, K), b (N,).
pub fn linear(xs: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let (_, k) = weight.dims2()?;
    if xs.dim(candle_core::D::Minus1)? != k {
        candle_core::bail!(
            "linear: input {:?} vs weight {:?}",
            xs.dims(),
            weight.dims()
        )
    }
    xs.contiguous()?
        .apply_op3(&weight.contiguous()?, &bias.contiguous()?, LinearOp)
}

// ---------------------------------------------------------------------------------------------------------
// LayerNorm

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
        let rows = row_chunks(x.len() / d, 64) * d;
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
                    let rows = row_chunks(x.len() / d, 64) * d;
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
                    let mut dw = vec![0f32; d];
                    let mut db = vec![0f32; d];
                    for (pw, pb) in partial {
                        dw.iter_mut().zip(&pw).for_each(|(a, v)| *a += v);
                        db.iter_mut().zip(&pb).for_each(|(a, v)| *a += v);
                    }
                    (dx, dw, db)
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

// ---------------------------------------------------------------------------------------------------------
// Attention core

struct AttentionOp {
    heads: usize,
    scale: f32,
}

impl CustomOp1 for AttentionOp {
    fn name(&self) -> &'static str {
        "dcpt-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = slice(s, l)?;
        let (b, n, d3) = l.shape().dims3()?;
        let d = d3 / 3;
        let hd = d / self.heads;
        let mut out = vec![0f32; b * n * d];
        let dst = SendPtr(out.as_mut_ptr());
        (0..b * self.heads).into_par_iter().for_each_init(
            || vec![0f32; n * n],
            |scores, task| {
                let (bi, h) = (task / self.heads, task % self.heads);
                let base = &src[bi * n * d3..(bi + 1) * n * d3];
                let (q, k, v) = (
                    base[h * hd..].as_ptr(),
                    base[d + h * hd..].as_ptr(),
                    base[2 * d + h * hd..].as_ptr(),
                );
                // SAFETY: as in `kernels::attention`; each task writes its own column block of out.
                unsafe {
                    probabilities(n, hd, d3, q, k, self.scale, scores);
                    sgemm(
                        n,
                        hd,
                        n,
                        scores.as_ptr(),
                        n,
                        1,
                        v,
                        d3,
                        1,
                        dst.get().add(bi * n * d + h * hd),
                        d,
                        1.0,
                        false,
                        false,
                    );
                }
            },
        );
        Ok((CpuStorage::F32(out), Shape::from((b, n, d))))
    }

    fn bwd(&self, qkv: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        if !qkv.track_op() {
            return Ok(None);
        }
        let (b, n, d3) = qkv.dims3()?;
        let d = d3 / 3;
        let hd = d / self.heads;
        let (heads, scale) = (self.heads, self.scale);
        let dqkv = with(grad, |g| {
            with(qkv, |src| {
                let mut dqkv = vec![0f32; b * n * d3];
                let dst = SendPtr(dqkv.as_mut_ptr());
                (0..b * heads).into_par_iter().for_each_init(
                    || (vec![0f32; n * n], vec![0f32; n * n]),
                    |(p, dp), task| {
                        let (bi, h) = (task / heads, task % heads);
                        let base = &src[bi * n * d3..(bi + 1) * n * d3];
                        let (q, k, v) = (
                            base[h * hd..].as_ptr(),
                            base[d + h * hd..].as_ptr(),
                            base[2 * d + h * hd..].as_ptr(),
                        );
                        let go = g[bi * n * d + h * hd..].as_ptr();
                        // SAFETY: every operand lies in its buffer as the strides say; each task writes only
                        // its own head's q, k and v columns of dqkv.
                        unsafe {
                            let out = dst.get().add(bi * n * d3);
                            let (dq, dk, dv) = (
                                out.add(h * hd),
                                out.add(d + h * hd),
                                out.add(2 * d + h * hd),
                            );
                            probabilities(n, hd, d3, q, k, scale, p);
                            // dv (n, hd) = pᵀ (n, n) · dO (n, hd)
                            sgemm(
                                n,
                                hd,
                                n,
                                p.as_ptr(),
                                1,
                                n,
                                go,
                                d,
                                1,
                                dv,
                                d3,
                                1.0,
                                false,
                                false,
                            );
                            // dp (n, n) = dO (n, hd) · vᵀ (hd, n)
                            sgemm(
                                n,
                                n,
                                hd,
                                go,
                                d,
                                1,
                                v,
                                1,
                                d3,
                                dp.as_mut_ptr(),
                                n,
                                1.0,
                                false,
                                false,
                            );
                            // ds = p ⊙ (dp − Σ_j dp·p), stored in dp
                            for (dpr, pr) in dp.chunks_exact_mut(n).zip(p.chunks_exact(n)) {
                                let dot: f32 = dpr.iter().zip(pr.iter()).map(|(a, b)| a * b).sum();
                                dpr.iter_mut()
                                    .zip(pr.iter())
                                    .for_each(|(a, b)| *a = b * (*a - dot));
                            }
                            // dq (n, hd) = scale · ds (n, n) · k (n, hd)
                            sgemm(
                                n,
                                hd,
                                n,
                                dp.as_ptr(),
                                n,
                                1,
                                k,
                                d3,
                                1,
                                dq,
                                d3,
                                scale,
                                false,
                                false,
                            );
                            // dk (n, hd) = scale · dsᵀ (n, n) · q (n, hd)
                            sgemm(
                                n,
                                hd,
                                n,
                                dp.as_ptr(),
                                1,
                                n,
                                q,
                                d3,
                                1,
                                dk,
                                d3,
                                scale,
                                false,
                                false,
                            );
                        }
                    },
                );
                dqkv
            })
        })??;
        Ok(Some(tensor(dqkv, qkv.shape())?))
    }
}

/// Row-wise softmax of `scale·q·kᵀ` for one head into `p` (n, n).
///
/// # Safety
/// q and k address n rows of hd values, `stride` apart.
unsafe fn probabilities(
    n: usize,
    hd: usize,
    stride: usize,
    q: *const f32,
    k: *const f32,
    scale: f32,
    p: &mut [f32],
) {
    sgemm(
        n,
        n,
        hd,
        q,
        stride,
        1,
        k,
        1,
        stride,
        p.as_mut_ptr(),
        n,
        scale,
        false,
        false,
    );
    p.chunks_exact_mut(n).for_each(simd::softmax);
}

/// Multi-head attention core on the `qkv` projection (B, N, 3·D) → (B, N, D), heads concatenated.
pub fn attention(qkv: &Tensor, heads: usize, scale: f32) -> Result<Tensor> {
    let (_, _, d3) = qkv.dims3()?;
    if d3 % 3 != 0 || (d3 / 3) % heads != 0 {
        candle_core::bail!("attention: qkv width {d3} does not split into 3 × {heads} heads")
    }
    qkv.contiguous()?.apply_op1(AttentionOp { heads, scale })
}

// ---------------------------------------------------------------------------------------------------------
// Element-wise: GELU, PReLU, residual additions

struct GeluOp;

impl CustomOp1 for GeluOp {
    fn name(&self) -> &'static str {
        "dcpt-gelu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let mut out = slice(s, l)?.to_vec();
        let chunk = row_chunks(out.len(), 1 << 14);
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
                let chunk = row_chunks(dx.len(), 1 << 14);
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
        let out = slice(xs, xl)?
            .iter()
            .map(|&v| if v < 0.0 { a * v } else { v })
            .collect();
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }

    fn bwd(
        &self,
        xs: &Tensor,
        slope: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let a = slope.flatten_all()?.to_vec1::<f32>()?[0];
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
            let v = s.flatten_all()?.to_vec1::<f32>()?;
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

// ---------------------------------------------------------------------------------------------------------
// Convolution

struct Conv2dOp {
    stride: usize,
    padding: usize,
}

struct ConvGeometry {
    b: usize,
    c: usize,
    h: usize,
    w: usize,
    o: usize,
    kh: usize,
    kw: usize,
    oh: usize,
    ow: usize,
}

impl ConvGeometry {
    fn new(x: &Shape, wt: &Shape, stride: usize, padding: usize) -> Result<Self> {
        let (b, c, h, w) = x.dims4()?;
        let (o, wc, kh, kw) = wt.dims4()?;
        if wc != c || stride == 0 || h + 2 * padding < kh || w + 2 * padding < kw {
            candle_core::bail!("conv2d: input {:?} vs kernel {:?}", x.dims(), wt.dims())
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
        })
    }

    fn pointwise(&self, stride: usize, padding: usize) -> bool {
        self.kh == 1 && self.kw == 1 && stride == 1 && padding == 0
    }
}

/// Images per task so that every thread gets work.
fn images_per_task(b: usize) -> usize {
    b.div_ceil(kernels::threads()).max(1)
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
        let g = ConvGeometry::new(xl.shape(), wl.shape(), self.stride, self.padding)?;
        let (x, wt, bias) = (slice(xs, xl)?, slice(ws, wl)?, slice(bs, bl)?);
        let (p, ckk, chw) = (g.oh * g.ow, g.c * g.kh * g.kw, g.c * g.h * g.w);
        let pointwise = g.pointwise(self.stride, self.padding);
        let mut out = vec![0f32; g.b * g.o * p];
        let per = images_per_task(g.b);
        out.par_chunks_mut(per * g.o * p)
            .zip(x.par_chunks(per * chw))
            .for_each(|(out, x)| {
                let mut cols = if pointwise {
                    Vec::new()
                } else {
                    vec![0f32; ckk * p]
                };
                for (dst, image) in out.chunks_exact_mut(g.o * p).zip(x.chunks_exact(chw)) {
                    let rhs = if pointwise {
                        image
                    } else {
                        im2col(
                            image,
                            (g.c, g.h, g.w),
                            (g.kh, g.kw),
                            self.stride,
                            self.padding,
                            (g.oh, g.ow),
                            &mut cols,
                        );
                        &cols[..]
                    };
                    dst.chunks_exact_mut(p)
                        .zip(bias)
                        .for_each(|(r, &v)| r.fill(v));
                    // SAFETY: weight (o, ckk), rhs (ckk, p), dst (o, p), all row-major.
                    unsafe {
                        sgemm(
                            g.o,
                            p,
                            ckk,
                            wt.as_ptr(),
                            ckk,
                            1,
                            rhs.as_ptr(),
                            p,
                            1,
                            dst.as_mut_ptr(),
                            p,
                            1.0,
                            true,
                            false,
                        );
                    }
                }
            });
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
        let g = ConvGeometry::new(xs.shape(), ws.shape(), self.stride, self.padding)?;
        let (p, ckk, chw) = (g.oh * g.ow, g.c * g.kh * g.kw, g.c * g.h * g.w);
        let pointwise = g.pointwise(self.stride, self.padding);
        let (want_x, want_w, want_b) = (xs.track_op(), ws.track_op(), bs.track_op());
        let (stride, padding) = (self.stride, self.padding);
        let (dx, dw, db) = with(grad, |gr| {
            with(xs, |x| {
                with(ws, |wt| {
                    let mut dx = vec![0f32; if want_x { g.b * chw } else { 0 }];
                    let per = images_per_task(g.b);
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
                            let mut cols = vec![0f32; if pointwise { 0 } else { ckk * p }];
                            let mut dcols =
                                vec![0f32; if pointwise || !want_x { 0 } else { ckk * p }];
                            let first = t * per;
                            for bi in first..(first + per).min(g.b) {
                                let image = &x[bi * chw..(bi + 1) * chw];
                                let gi = &gr[bi * g.o * p..(bi + 1) * g.o * p];
                                if want_b {
                                    db.iter_mut()
                                        .zip(gi.chunks_exact(p))
                                        .for_each(|(a, r)| *a += r.iter().sum::<f32>());
                                }
                                if want_w {
                                    let rhs = if pointwise {
                                        image
                                    } else {
                                        im2col(
                                            image,
                                            (g.c, g.h, g.w),
                                            (g.kh, g.kw),
                                            stride,
                                            padding,
                                            (g.oh, g.ow),
                                            &mut cols,
                                        );
                                        &cols[..]
                                    };
                                    // dw (o, ckk) += g (o, p) · colsᵀ (p, ckk)
                                    unsafe {
                                        sgemm(
                                            g.o,
                                            ckk,
                                            p,
                                            gi.as_ptr(),
                                            p,
                                            1,
                                            rhs.as_ptr(),
                                            1,
                                            p,
                                            dw.as_mut_ptr(),
                                            ckk,
                                            1.0,
                                            true,
                                            false,
                                        );
                                    }
                                }
                                if want_x {
                                    let local = bi - first;
                                    let dst = &mut dx[local * chw..(local + 1) * chw];
                                    let target = if pointwise {
                                        &mut dst[..]
                                    } else {
                                        &mut dcols[..]
                                    };
                                    // dcols (ckk, p) = wᵀ (ckk, o) · g (o, p)
                                    unsafe {
                                        sgemm(
                                            ckk,
                                            p,
                                            g.o,
                                            wt.as_ptr(),
                                            1,
                                            ckk,
                                            gi.as_ptr(),
                                            p,
                                            1,
                                            target.as_mut_ptr(),
                                            p,
                                            1.0,
                                            false,
                                            false,
                                        );
                                    }
                                    if !pointwise {
                                        col2im(&dcols, &g, stride, padding, dst);
                                    }
                                }
                            }
                            (dw, db)
                        })
                        .collect();
                    let mut dw = vec![0f32; if want_w { g.o * ckk } else { 0 }];
                    let mut db = vec![0f32; if want_b { g.o } else { 0 }];
                    for (pw, pb) in partial {
                        dw.iter_mut().zip(&pw).for_each(|(a, v)| *a += v);
                        db.iter_mut().zip(&pb).for_each(|(a, v)| *a += v);
                    }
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

/// The adjoint of `im2col`: adds each column entry back onto the pixel it was read from.
fn col2im(cols: &[f32], g: &ConvGeometry, stride: usize, padding: usize, image: &mut [f32]) {
    let p = g.oh * g.ow;
    image.fill(0.0);
    for ci in 0..g.c {
        let plane = &mut image[ci * g.h * g.w..(ci + 1) * g.h * g.w];
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let row = &cols[((ci * g.kh + ki) * g.kw + kj) * p..][..p];
                for oy in 0..g.oh {
                    let iy = (oy * stride + ki) as isize - padding as isize;
                    if iy < 0 || iy >= g.h as isize {
                        continue;
                    }
                    let dst = &mut plane[iy as usize * g.w..(iy as usize + 1) * g.w];
                    let src = &row[oy * g.ow..(oy + 1) * g.ow];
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

/// 2-D convolution (NCHW, groups 1, dilation 1) with bias.
pub fn conv2d(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    ConvGeometry::new(xs.shape(), weight.shape(), stride, padding)?;
    if bias.elem_count() != weight.dim(0)? {
        candle_core::bail!(
            "conv2d: bias {:?} vs kernel {:?}",
            bias.dims(),
            weight.dims()
        )
    }
    xs.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        Conv2dOp { stride, padding },
    )
}

// ---------------------------------------------------------------------------------------------------------
// BatchNorm + ReLU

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
                    .for_each(|(o, &v)| *o = (v * scale + shift).max(0.0));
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
