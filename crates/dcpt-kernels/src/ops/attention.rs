//! Multi-head self-attention core, read straight out of the `qkv` projection: qkv (B, N, 3·D) laid out as
//! (3, heads, D/heads) per token → softmax(q·kᵀ·scale)·v with heads concatenated, (B, N, D). Heads are read in
//! place by strides (no permute or contiguous copies); each (sample, head) is one task.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

use super::storage::{amx_err, slice, tensor, with};
use crate::compute::Precision;
use crate::cpu::amx;
use crate::cpu::gemm::{gemm, Mat, MatMut, Store, Threads};
use crate::cpu::scratch::SendPtr;
use crate::cpu::simd;

struct AttentionOp {
    heads: usize,
    scale: f32,
    softmax: SoftmaxForm,
}

/// How the f32 forward forms softmax(scale·q·kᵀ)·v.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SoftmaxForm {
    /// Each row of probabilities normalised, with the exact-bits exp ([`simd::softmax`]): the f32 path.
    Normalised,
    /// The rows' numerators with the FMA exp ([`simd::softmax_numerators`]), each output row of p·v
    /// divided by its sum afterwards (head_dim multiplies a row instead of N): for the int8 path, whose
    /// q, k and v carry quantisation errors far above the last bit these change. 0.65 against 0.91 ns a
    /// score on one thread (AVX2, AMD EPYC Zen 3).
    Numerators,
}

/// Where one head's q, k and v sit in a sample's (N, 3·D) block.
#[derive(Clone, Copy)]
struct HeadLayout {
    n: usize,
    d: usize,
    hd: usize,
}

impl HeadLayout {
    fn new(shape: &Shape, heads: usize) -> Result<(usize, Self)> {
        let (b, n, d3) = shape.dims3()?;
        let d = d3 / 3;
        if d * 3 != d3 || heads == 0 || d % heads != 0 {
            candle_core::bail!("attention: qkv width {d3} does not split into 3 × {heads} heads")
        }
        Ok((
            b,
            Self {
                n,
                d,
                hd: d / heads,
            },
        ))
    }

    /// Part `part` (0 q, 1 k, 2 v) of head `h`: (N, hd) rows 3·D apart.
    fn part<'a>(&self, sample: &'a [f32], part: usize, h: usize) -> Mat<'a> {
        Mat::strided(
            &sample[part * self.d + h * self.hd..],
            self.n,
            self.hd,
            3 * self.d,
            1,
        )
    }

    /// Row-wise softmax of `scale·q·kᵀ` into `p` (N, N).
    fn probabilities(&self, sample: &[f32], h: usize, scale: f32, p: &mut [f32]) {
        let n = self.n;
        gemm(
            MatMut::row_major(p, n, n),
            self.part(sample, 0, h),
            self.part(sample, 1, h).t(),
            scale,
            Store::Overwrite,
            Threads::One,
        );
        p.chunks_exact_mut(n).for_each(simd::softmax);
    }

    /// The numerators of [`Self::probabilities`] into `p` (N, N) and each row's 1 / sum into `inv_sums`.
    fn numerators(
        &self,
        sample: &[f32],
        h: usize,
        scale: f32,
        p: &mut [f32],
        inv_sums: &mut [f32],
    ) {
        let n = self.n;
        gemm(
            MatMut::row_major(p, n, n),
            self.part(sample, 0, h),
            self.part(sample, 1, h).t(),
            1.0,
            Store::Overwrite,
            Threads::One,
        );
        for (row, inv) in p.chunks_exact_mut(n).zip(inv_sums.iter_mut()) {
            *inv = 1.0 / simd::softmax_numerators(row, scale);
        }
    }
}

impl CustomOp1 for AttentionOp {
    fn name(&self) -> &'static str {
        "dcpt-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = slice(s, l)?;
        let (b, hl) = HeadLayout::new(l.shape(), self.heads)?;
        let HeadLayout { n, d, hd } = hl;
        let mut out = vec![0f32; b * n * d];
        let dst = SendPtr(out.as_mut_ptr());
        (0..b * self.heads).into_par_iter().for_each_init(
            || (vec![0f32; n * n], vec![0f32; n]),
            |(p, inv_sums), task| {
                let (bi, h) = (task / self.heads, task % self.heads);
                let sample = &src[bi * n * 3 * d..(bi + 1) * n * 3 * d];
                match self.softmax {
                    SoftmaxForm::Normalised => hl.probabilities(sample, h, self.scale, p),
                    SoftmaxForm::Numerators => hl.numerators(sample, h, self.scale, p, inv_sums),
                }
                let head_out = dst.get().wrapping_add(bi * n * d + h * hd);
                // SAFETY: each task writes its own (N, hd) column block of its sample's rows of `out`.
                let o = unsafe { MatMut::from_raw(head_out, n, hd, d) };
                gemm(
                    o,
                    Mat::row_major(p, n, n),
                    hl.part(sample, 2, h),
                    1.0,
                    Store::Overwrite,
                    Threads::One,
                );
                if self.softmax == SoftmaxForm::Numerators {
                    for (r, &inv) in inv_sums.iter().enumerate() {
                        // SAFETY: as above: row r of this task's column block.
                        let row =
                            unsafe { std::slice::from_raw_parts_mut(head_out.add(r * d), hd) };
                        row.iter_mut().for_each(|v| *v *= inv);
                    }
                }
            },
        );
        Ok((CpuStorage::F32(out), Shape::from((b, n, d))))
    }

    fn bwd(&self, qkv: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        if !qkv.track_op() {
            return Ok(None);
        }
        let (b, hl) = HeadLayout::new(qkv.shape(), self.heads)?;
        let HeadLayout { n, d, hd } = hl;
        let (heads, scale) = (self.heads, self.scale);
        let dqkv = with(grad, |g| {
            with(qkv, |src| {
                let mut dqkv = vec![0f32; b * n * 3 * d];
                let dst = SendPtr(dqkv.as_mut_ptr());
                (0..b * heads).into_par_iter().for_each_init(
                    || (vec![0f32; n * n], vec![0f32; n * n]),
                    |(p, dp), task| {
                        let (bi, h) = (task / heads, task % heads);
                        let sample = &src[bi * n * 3 * d..(bi + 1) * n * 3 * d];
                        let go = Mat::strided(&g[bi * n * d + h * hd..], n, hd, d, 1);
                        // SAFETY: each task writes only its own head's q, k and v columns of its sample.
                        let part_out = |part: usize| unsafe {
                            MatMut::from_raw(
                                dst.get().add(bi * n * 3 * d + part * d + h * hd),
                                n,
                                hd,
                                3 * d,
                            )
                        };
                        hl.probabilities(sample, h, scale, p);
                        let pm = Mat::row_major(p, n, n);
                        // dv (n, hd) = pᵀ (n, n) · dO (n, hd)
                        gemm(part_out(2), pm.t(), go, 1.0, Store::Overwrite, Threads::One);
                        // dp (n, n) = dO (n, hd) · vᵀ (hd, n)
                        let v = hl.part(sample, 2, h);
                        gemm(
                            MatMut::row_major(dp, n, n),
                            go,
                            v.t(),
                            1.0,
                            Store::Overwrite,
                            Threads::One,
                        );
                        // ds = p ⊙ (dp − Σ_j dp·p), stored in dp
                        for (dpr, pr) in dp.chunks_exact_mut(n).zip(p.chunks_exact(n)) {
                            let dot: f32 = dpr.iter().zip(pr.iter()).map(|(a, b)| a * b).sum();
                            dpr.iter_mut()
                                .zip(pr.iter())
                                .for_each(|(a, b)| *a = b * (*a - dot));
                        }
                        let ds = Mat::row_major(dp, n, n);
                        // dq = scale · ds · k,  dk = scale · dsᵀ · q
                        gemm(
                            part_out(0),
                            ds,
                            hl.part(sample, 1, h),
                            scale,
                            Store::Overwrite,
                            Threads::One,
                        );
                        gemm(
                            part_out(1),
                            ds.t(),
                            hl.part(sample, 0, h),
                            scale,
                            Store::Overwrite,
                            Threads::One,
                        );
                    },
                );
                dqkv
            })
        })??;
        Ok(Some(tensor(dqkv, qkv.shape())?))
    }
}

/// Multi-head attention core on the `qkv` projection (B, N, 3·D) → (B, N, D), heads concatenated, in f32.
pub fn attention(qkv: &Tensor, heads: usize, scale: f32) -> Result<Tensor> {
    attention_f32(qkv, heads, scale, SoftmaxForm::Normalised)
}

fn attention_f32(qkv: &Tensor, heads: usize, scale: f32, softmax: SoftmaxForm) -> Result<Tensor> {
    HeadLayout::new(qkv.shape(), heads)?;
    qkv.contiguous()?.apply_op1(AttentionOp {
        heads,
        scale,
        softmax,
    })
}

/// Softmax over the last dimension (candle's fused kernel has no backward).
pub fn softmax_last_dim(xs: &Tensor) -> Result<Tensor> {
    if xs.track_op() {
        candle_nn::ops::softmax(xs, D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(&xs.contiguous()?)
    }
}

/// [`attention`] composed of candle's differentiable ops: the reference, and what other devices run.
/// `(b, n, d)` are the tokens' dimensions, qkv (B, N, 3·D).
pub fn attention_composed(
    qkv: &Tensor,
    heads: usize,
    scale: f64,
    (b, n, d): (usize, usize, usize),
) -> Result<Tensor> {
    let head_dim = d / heads;
    // (B, N, 3, heads, hd) → (3, B, heads, N, hd)
    let qkv = qkv
        .reshape((b, n, 3, heads, head_dim))?
        .permute((2, 0, 3, 1, 4))?;
    let q = (qkv.get(0)? * scale)?.contiguous()?;
    let k = qkv.get(1)?.contiguous()?;
    let v = qkv.get(2)?.contiguous()?;
    let scores = q.matmul(&k.t()?)?;
    let weights = softmax_last_dim(&scores)?;
    weights.matmul(&v)?.transpose(1, 2)?.reshape((b, n, d))
}

/// [`attention`] in `precision`: bf16 runs q·kᵀ and p·v on the AMX tiles (softmax in f32); where a gradient
/// flows, as an op whose backward is on the tiles too (`MixedAttentionOp`).
pub fn attention_with(
    qkv: &Tensor,
    heads: usize,
    scale: f32,
    precision: Precision,
) -> Result<Tensor> {
    // int8 keeps attention's products in f32 (`Precision::Int8`), int8-bf16 runs them as bf16 does.
    match (precision, qkv.track_op()) {
        (Precision::Fp32, _) => return attention(qkv, heads, scale),
        // Inference only (int8 weights are frozen); a tracked qkv keeps the form its backward recomputes.
        (Precision::Int8 | Precision::Int8Bf16, true) => return attention(qkv, heads, scale),
        (Precision::Int8, false) => {
            return attention_f32(qkv, heads, scale, SoftmaxForm::Numerators)
        }
        (Precision::Bf16, _) | (Precision::Int8Bf16, false) => {}
    }
    if qkv.track_op() {
        HeadLayout::new(qkv.shape(), heads)?;
        return qkv
            .contiguous()?
            .apply_op1(MixedAttentionOp::new(heads, scale));
    }
    let (b, hl) = HeadLayout::new(qkv.shape(), heads)?;
    let mut out = vec![0f32; b * hl.n * hl.d];
    with(qkv, |src| {
        amx::attention(b, hl.n, heads, hl.hd, scale, src, &mut out)
    })?
    .map_err(candle_core::Error::wrap)?;
    tensor(out, (b, hl.n, hl.d))
}

/// Attention in bf16 with a backward: [`amx::attention_train`] forward, [`amx::attention_backward`] backward.
struct MixedAttentionOp {
    heads: usize,
    scale: f32,
    /// The forward's softmax probabilities, for the backward (candle keeps the op until the graph is dropped;
    /// a second backward over the same graph reads them again).
    probs: std::sync::Mutex<Vec<f32>>,
}

impl MixedAttentionOp {
    fn new(heads: usize, scale: f32) -> Self {
        Self {
            heads,
            scale,
            probs: Default::default(),
        }
    }
}

impl MixedAttentionOp {
    /// (batch, tokens, width) of a (B, N, 3·D) qkv.
    fn dims(&self, shape: &Shape) -> Result<(usize, usize, usize)> {
        let (b, n, d3) = shape.dims3()?;
        let d = d3 / 3;
        if d * 3 != d3 || self.heads == 0 || d % self.heads != 0 {
            candle_core::bail!(
                "attention: qkv width {d3} does not split into 3 × {} heads",
                self.heads
            )
        }
        Ok((b, n, d))
    }
}

impl CustomOp1 for MixedAttentionOp {
    fn name(&self) -> &'static str {
        "dcpt-attention-bf16"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = slice(s, l)?;
        let (b, n, d) = self.dims(l.shape())?;
        let mut out = vec![0f32; b * n * d];
        let mut probs = vec![0f32; b * self.heads * n * n];
        amx::attention_train(
            b,
            n,
            self.heads,
            d / self.heads,
            self.scale,
            src,
            &mut out,
            &mut probs,
        )
        .map_err(amx_err)?;
        *self
            .probs
            .lock()
            .map_err(|_| candle_core::Error::msg("attention: poisoned lock"))? = probs;
        Ok((CpuStorage::F32(out), Shape::from((b, n, d))))
    }

    fn bwd(&self, qkv: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        if !qkv.track_op() {
            return Ok(None);
        }
        let (b, n, d) = self.dims(qkv.shape())?;
        let probs = self
            .probs
            .lock()
            .map_err(|_| candle_core::Error::msg("attention: poisoned lock"))?;
        let dqkv = with(grad, |g| {
            with(qkv, |src| {
                let mut dqkv = vec![0f32; src.len()];
                amx::attention_backward(
                    b,
                    n,
                    self.heads,
                    d / self.heads,
                    src,
                    &probs,
                    self.scale,
                    g,
                    &mut dqkv,
                )
                .map_err(amx_err)?;
                Ok::<_, candle_core::Error>(dqkv)
            })
        })???;
        Ok(Some(tensor(dqkv, qkv.shape())?))
    }
}
