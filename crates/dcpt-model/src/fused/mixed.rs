//! bf16 mixed-precision training: the differentiable forms of the AMX linear layer and attention. The f32
//! values stay the masters (weights, activations, gradients, the optimiser's state); only GEMM inputs are
//! rounded to bf16, as they are packed, and every product accumulates in f32. Bias, softmax and their
//! gradients, and the column sums of db, are f32.
//!
//! A weight that trains is packed from its current values in every call, forward and backward, so that an
//! optimiser step can never leave a stale bf16 copy behind (packing is O(N·K), the GEMMs O(M·N·K)). A frozen
//! weight ([`PackedWeight`], packed when the model is built) brings its forward pack, and packs its transpose
//! for dX once, on the first backward: frozen tensors are never written (see the crate's notes).

use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Tensor};

use super::linear::PackedWeight;
use super::{slice, tensor, with, with_features};
use crate::cpu::amx::{self, Backend, Epilogue, PackedA, PackedB};
use crate::cpu::column_sums;

fn amx_err(e: amx::AmxError) -> candle_core::Error {
    candle_core::Error::wrap(e)
}

/// `x·wᵀ + b` in bf16 with a backward: dX = dY·W and dW = dYᵀ·X on the AMX tiles too.
pub(super) struct MixedLinearOp {
    /// The frozen weight's packs; `None` for a weight that trains (packed per call).
    pub(super) frozen: Option<PackedWeight>,
}

impl CustomOp3 for MixedLinearOp {
    fn name(&self) -> &'static str {
        "dcpt-linear-bf16"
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
        let m = x.len() / k;
        let fresh;
        let packed = match &self.frozen {
            Some(p) => &*p.packed,
            None => {
                fresh = PackedB::from_rows(Backend::AmxBf16, n, k, w, k).map_err(amx_err)?;
                &fresh
            }
        };
        let mut out = vec![0f32; m * n];
        amx::gemm(m, x, k, packed, &mut out, n, Epilogue::Bias(b)).map_err(amx_err)?;
        Ok((CpuStorage::F32(out), with_features(xl.shape(), n)))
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
        let bf16 = Backend::AmxBf16;
        let (gx, gw, gb) = with(grad, |g| {
            let m = g.len() / n;
            let gx = if xs.track_op() {
                // dx (m, k) = g (m, n) · w (n, k): the right-hand side "out × in" is wᵀ (k, n).
                let mut dx = vec![0f32; m * k];
                match &self.frozen {
                    Some(p) => {
                        let wt = p.transposed()?;
                        amx::gemm(m, g, n, &wt, &mut dx, k, Epilogue::None)
                    }
                    None => with(ws, |w| {
                        let wt = PackedB::from_transposed(bf16, k, n, w, k)?;
                        amx::gemm(m, g, n, &wt, &mut dx, k, Epilogue::None)
                    })?,
                }
                .map_err(amx_err)?;
                Some(dx)
            } else {
                None
            };
            let gw = if ws.track_op() {
                // dw (n, k) = gᵀ (n, m) · x (m, k): A = gᵀ, and the right-hand side (k, m) is xᵀ.
                let dw = with(xs, |x| {
                    let a = PackedA::from_transposed(bf16, n, m, g, n)?;
                    let b = PackedB::from_transposed(bf16, k, m, x, k)?;
                    let mut dw = vec![0f32; n * k];
                    amx::gemm_packed(&a, &b, &mut dw, k, Epilogue::None)?;
                    Ok::<_, amx::AmxError>(dw)
                })?
                .map_err(amx_err)?;
                Some(dw)
            } else {
                None
            };
            let gb = bs.track_op().then(|| column_sums(g, n));
            Ok::<_, candle_core::Error>((gx, gw, gb))
        })??;
        Ok((
            gx.map(|v| tensor(v, xs.shape())).transpose()?,
            gw.map(|v| tensor(v, ws.shape())).transpose()?,
            gb.map(|v| tensor(v, bs.shape())).transpose()?,
        ))
    }
}

/// [`MixedLinearOp`] on contiguous operands (shapes checked by the caller).
pub(super) fn linear(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    frozen: Option<&PackedWeight>,
) -> Result<Tensor> {
    xs.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        MixedLinearOp {
            frozen: frozen.cloned(),
        },
    )
}

/// Attention in bf16 with a backward: [`amx::attention_train`] forward, [`amx::attention_backward`] backward.
pub(super) struct MixedAttentionOp {
    heads: usize,
    scale: f32,
    /// The forward's softmax probabilities, for the backward (candle keeps the op until the graph is dropped;
    /// a second backward over the same graph reads them again).
    probs: std::sync::Mutex<Vec<f32>>,
}

impl MixedAttentionOp {
    pub(super) fn new(heads: usize, scale: f32) -> Self {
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
