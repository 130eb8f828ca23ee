//! Linear layers as one GEMM with the bias (and, at inference, the activation or residual add) fused in, and
//! 1×1 convolutions between token sequences and square maps with the `t2f`/`f2t` transposes folded into the
//! GEMM's operand strides.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::elementwise::{gelu, prelu, residual_add};
use super::storage::{amx_err, gradient_flows, slice, tensor, with, with_features};
use crate::cpu::activation::Activation;
use crate::cpu::amx::{self, Backend, Epilogue, PackedA, PackedB};
use crate::cpu::column_sums;
use crate::cpu::gemm::{gemm, Mat, MatMut, Store, Threads};

/// A frozen weight packed once for its backend (bf16 VNNI tiles on AMX), with the f32 weight it came from.
/// When a gradient flows through the layer (bf16 training of the prompt stage, where the frozen foundation
/// passes gradients on to the prompts), dX = dY·W reads the transpose, packed on first use and kept: the
/// weight is frozen, so it never changes.
#[derive(Clone)]
pub struct PackedWeight {
    pub packed: std::sync::Arc<PackedB>,
    pub stored: Tensor,
    transposed: std::sync::Arc<std::sync::OnceLock<std::sync::Arc<PackedB>>>,
}

impl std::fmt::Debug for PackedWeight {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "PackedWeight({}, {:?})",
            self.packed.backend().name(),
            self.stored.dims()
        )
    }
}

impl PackedWeight {
    /// Packs a (N, K) weight for `backend`.
    pub fn new(backend: Backend, weight: &Tensor) -> Result<Self> {
        let (n, k) = weight.dims2()?;
        let packed =
            with(weight, |w| PackedB::new(backend, n, k, w))?.map_err(candle_core::Error::wrap)?;
        Ok(Self {
            packed: std::sync::Arc::new(packed),
            stored: weight.clone(),
            transposed: Default::default(),
        })
    }

    /// wᵀ (K × N) packed as the right-hand side of dX = dY·W (made on the first call).
    pub fn transposed(&self) -> Result<std::sync::Arc<PackedB>> {
        if let Some(t) = self.transposed.get() {
            return Ok(t.clone());
        }
        let (n, k) = self.stored.dims2()?;
        let backend = self.packed.backend();
        let t = with(&self.stored, |w| {
            PackedB::from_transposed(backend, k, n, w, k)
        })?
        .map_err(candle_core::Error::wrap)?;
        // Two threads racing here pack the same values; whichever copy lands first is kept.
        let t = self.transposed.get_or_init(|| std::sync::Arc::new(t));
        Ok(t.clone())
    }
}

/// A linear layer's weight as the op reads it.
#[derive(Debug, Clone, Copy)]
pub enum LinearWeight<'a> {
    /// bf16 on AMX tiles when no gradient flows, else the f32 weight it was packed from.
    Packed(&'a PackedWeight),
    /// (N, K), as checkpoints store it.
    Stored(&'a Tensor),
    /// (K, N) = wᵀ contiguous: the GEMM then reads its right-hand side row by row, which for the ViT's
    /// (320 × 3072 · 3072 × 768) `fc2` is 1.8× faster than reading w (N, K) by strides.
    Transposed(&'a Tensor),
    /// (N, K), a weight that trains, packed for the backend (bf16 on AMX: mixed precision) from its current
    /// values on every call, forward and backward (`MixedLinearOp`).
    Repacked(&'a Tensor, Backend),
}

impl LinearWeight<'_> {
    fn tensor(&self) -> &Tensor {
        match self {
            LinearWeight::Stored(t)
            | LinearWeight::Transposed(t)
            | LinearWeight::Repacked(t, _) => t,
            LinearWeight::Packed(p) => &p.stored,
        }
    }

    fn transposed(&self) -> bool {
        matches!(self, LinearWeight::Transposed(_))
    }
}

struct LinearOp {
    transposed: bool,
    act: Activation,
    /// Added to the output (inference only: no gradient reaches it).
    residual: Option<Tensor>,
}

impl LinearOp {
    /// (N, K) of the weight and its view as the GEMM's right-hand side, (K, N).
    fn weight_view<'a>(&self, w: &'a [f32], shape: &Shape) -> Result<(usize, usize, Mat<'a>)> {
        let (r, c) = shape.dims2()?;
        Ok(if self.transposed {
            (c, r, Mat::row_major(w, r, c))
        } else {
            (r, c, Mat::row_major(w, r, c).t())
        })
    }
}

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
        let (n, k, wt) = self.weight_view(w, wl.shape())?;
        let m = x.len() / k;
        let mut out = match &self.residual {
            Some(r) => with(r, |r| r.to_vec())?,
            None => vec![0f32; m * n],
        };
        if self.residual.is_some() {
            out.chunks_exact_mut(n)
                .for_each(|row| row.iter_mut().zip(b).for_each(|(o, v)| *o += v));
        } else {
            out.chunks_exact_mut(n)
                .for_each(|row| row.copy_from_slice(b));
        }
        gemm(
            MatMut::row_major(&mut out, m, n),
            Mat::row_major(x, m, k),
            wt,
            1.0,
            Store::Accumulate,
            Threads::All,
        );
        self.act.apply(&mut out);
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
        if self.act != Activation::None || self.residual.is_some() {
            candle_core::bail!("dcpt-linear: an inference-only epilogue has no backward")
        }
        let (gx, gw, gb) = with(grad, |g| {
            with(ws, |w| {
                let (n, k, wt) = self.weight_view(w, ws.shape())?;
                let m = g.len() / n;
                let gm = Mat::row_major(g, m, n);
                let gx = xs.track_op().then(|| {
                    // dx (m, k) = g (m, n) · w (n, k)
                    let mut dx = vec![0f32; m * k];
                    gemm(
                        MatMut::row_major(&mut dx, m, k),
                        gm,
                        wt.t(),
                        1.0,
                        Store::Overwrite,
                        Threads::All,
                    );
                    dx
                });
                let gw = if ws.track_op() {
                    Some(with(xs, |x| {
                        let xm = Mat::row_major(x, m, k);
                        let mut dw = vec![0f32; n * k];
                        if self.transposed {
                            // dwᵀ (k, n) = xᵀ (k, m) · g (m, n)
                            gemm(
                                MatMut::row_major(&mut dw, k, n),
                                xm.t(),
                                gm,
                                1.0,
                                Store::Overwrite,
                                Threads::All,
                            );
                        } else {
                            // dw (n, k) = gᵀ (n, m) · x (m, k)
                            gemm(
                                MatMut::row_major(&mut dw, n, k),
                                gm.t(),
                                xm,
                                1.0,
                                Store::Overwrite,
                                Threads::All,
                            );
                        }
                        dw
                    })?)
                } else {
                    None
                };
                let gb = bs.track_op().then(|| column_sums(g, n));
                Ok::<_, candle_core::Error>((gx, gw, gb))
            })
        })???;
        Ok((
            gx.map(|v| tensor(v, xs.shape())).transpose()?,
            gw.map(|v| tensor(v, ws.shape())).transpose()?,
            gb.map(|v| tensor(v, bs.shape())).transpose()?,
        ))
    }
}

fn check_linear(xs: &Tensor, weight: LinearWeight, bias: &Tensor) -> Result<usize> {
    let (r, c) = weight.tensor().dims2()?;
    let (n, k) = if weight.transposed() { (c, r) } else { (r, c) };
    if xs.rank() == 0 || xs.dim(candle_core::D::Minus1)? != k || bias.elem_count() != n {
        candle_core::bail!(
            "linear: input {:?}, weight {:?}{}, bias {:?}",
            xs.dims(),
            weight.tensor().dims(),
            if weight.transposed() {
                " (transposed)"
            } else {
                ""
            },
            bias.dims()
        )
    }
    Ok(n)
}

/// `act(x·wᵀ + b)` over the last axis: x (…, K) → (…, N). The activation is fused into the GEMM's output
/// when no gradient flows; otherwise it is a differentiable op of its own.
pub fn linear(xs: &Tensor, weight: LinearWeight, bias: &Tensor, act: Activation) -> Result<Tensor> {
    check_linear(xs, weight, bias)?;
    let grad = gradient_flows(&[xs, weight.tensor(), bias]);
    // bf16 weights: AMX with a bf16 backward where a gradient flows, the inference GEMM (epilogue fused)
    // where none does.
    match (weight, grad) {
        (LinearWeight::Packed(p), false) => return packed_linear(xs, p, bias, act, None),
        (LinearWeight::Repacked(w, backend), false) => {
            return packed_linear(xs, &PackedWeight::new(backend, w)?, bias, act, None)
        }
        (LinearWeight::Packed(p), true) => {
            let backend = p.packed.backend();
            return activation(mixed_linear(xs, &p.stored, bias, backend, Some(p))?, act);
        }
        (LinearWeight::Repacked(w, backend), true) => {
            return activation(mixed_linear(xs, w, bias, backend, None)?, act)
        }
        _ => {}
    }
    let op = LinearOp {
        transposed: weight.transposed(),
        act: if grad { Activation::None } else { act },
        residual: None,
    };
    let ys = xs
        .contiguous()?
        .apply_op3(&weight.tensor().contiguous()?, &bias.contiguous()?, op)?;
    if !grad {
        return Ok(ys);
    }
    activation(ys, act)
}

/// [`linear`] composed of candle's differentiable ops: the reference, and what other devices run.
pub fn linear_composed(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    act: Activation,
) -> Result<Tensor> {
    act.apply_composed(xs.broadcast_matmul(&weight.t()?)?.broadcast_add(bias)?)
}

/// `act(ys)` as a differentiable op of its own (the fused epilogues have no backward).
fn activation(ys: Tensor, act: Activation) -> Result<Tensor> {
    match act {
        Activation::None => Ok(ys),
        Activation::Gelu => gelu(&ys),
        Activation::Relu => ys.relu(),
        Activation::PRelu(a) => prelu(&ys, &Tensor::new(&[a], ys.device())?),
    }
}

/// `residual + x·wᵀ + b`: at inference the GEMM accumulates straight into a copy of the residual stream.
pub fn linear_residual(
    xs: &Tensor,
    weight: LinearWeight,
    bias: &Tensor,
    residual: &Tensor,
) -> Result<Tensor> {
    let n = check_linear(xs, weight, bias)?;
    let mut expect = xs.dims().to_vec();
    *expect.last_mut().expect("rank checked") = n;
    if residual.dims() != expect {
        candle_core::bail!(
            "linear: residual {:?} does not match output {expect:?}",
            residual.dims()
        )
    }
    if gradient_flows(&[xs, weight.tensor(), bias, residual]) {
        let ys = linear(xs, weight, bias, Activation::None)?;
        return residual_add(residual, &ys, None);
    }
    match weight {
        LinearWeight::Packed(p) => {
            return packed_linear(xs, p, bias, Activation::None, Some(residual))
        }
        LinearWeight::Repacked(w, backend) => {
            let p = PackedWeight::new(backend, w)?;
            return packed_linear(xs, &p, bias, Activation::None, Some(residual));
        }
        _ => {}
    }
    let op = LinearOp {
        transposed: weight.transposed(),
        act: Activation::None,
        residual: Some(residual.contiguous()?),
    };
    xs.contiguous()?
        .apply_op3(&weight.tensor().contiguous()?, &bias.contiguous()?, op)
}

/// `act(x·wᵀ + b) (+ residual)` on the AMX bf16 backend: x converted to bf16 as it is packed, f32
/// accumulation, bias, GELU and residual applied in f32 on each output block. Inference only.
fn packed_linear(
    xs: &Tensor,
    weight: &PackedWeight,
    bias: &Tensor,
    act: Activation,
    residual: Option<&Tensor>,
) -> Result<Tensor> {
    let (n, k) = (weight.packed.n(), weight.packed.k());
    let xs = xs.contiguous()?;
    let m = xs.elem_count() / k;
    let mut out = vec![0f32; m * n];
    let residual = residual.map(|r| r.contiguous()).transpose()?;
    // The residual's values (copied out: the epilogue reads them while the GEMM writes `out`).
    let residual_values = residual
        .as_ref()
        .map(|r| with(r, |r| r.to_vec()))
        .transpose()?;
    with(&xs, |x| {
        with(bias, |b| {
            let epilogue = match (&residual_values, act) {
                (Some(r), _) => amx::Epilogue::BiasResidual {
                    bias: b,
                    residual: r,
                    ld: n,
                },
                (None, Activation::Gelu) => amx::Epilogue::BiasGelu(b),
                (None, _) => amx::Epilogue::Bias(b),
            };
            amx::gemm(m, x, k, &weight.packed, &mut out, n, epilogue)
                .map_err(candle_core::Error::wrap)
        })
    })???;
    if residual.is_none() && !matches!(act, Activation::None | Activation::Gelu) {
        act.apply(&mut out);
    }
    let mut shape = xs.dims().to_vec();
    *shape.last_mut().expect("rank checked") = n;
    tensor(out, shape)
}

// bf16 mixed-precision training: the differentiable form of the AMX linear layer (attention's is in
// `attention.rs`). The f32 values stay the masters (weights, activations, gradients, the optimiser's state); only GEMM inputs are
// rounded to bf16, as they are packed, and every product accumulates in f32. Bias, softmax and their
// gradients, and the column sums of db, are f32.
//
// A weight that trains is packed from its current values in every call, forward and backward, so that an
// optimiser step can never leave a stale bf16 copy behind (packing is O(N·K), the GEMMs O(M·N·K)). A frozen
// weight (`PackedWeight`, packed when the model is built) brings its forward pack, and packs its transpose
// for dX once, on the first backward: frozen tensors are never written (see the crate's notes).

/// `x·wᵀ + b` in bf16 with a backward: dX = dY·W and dW = dYᵀ·X on the AMX tiles too.
struct MixedLinearOp {
    /// What the per-call packs are made for (bf16 tiles on AMX).
    backend: Backend,
    /// The frozen weight's packs; `None` for a weight that trains (packed per call).
    frozen: Option<PackedWeight>,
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
                fresh = PackedB::from_rows(self.backend, n, k, w, k).map_err(amx_err)?;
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
        let backend = self.backend;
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
                        let wt = PackedB::from_transposed(backend, k, n, w, k)?;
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
                    let a = PackedA::from_transposed(backend, n, m, g, n)?;
                    let b = PackedB::from_transposed(backend, k, m, x, k)?;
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
fn mixed_linear(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    backend: Backend,
    frozen: Option<&PackedWeight>,
) -> Result<Tensor> {
    xs.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        MixedLinearOp {
            backend,
            frozen: frozen.cloned(),
        },
    )
}

// The composed forms of the token ↔ map layouts that `pointwise_tokens` folds into its GEMM.

/// `t2f`: tokens (B, N, C) → map (B, C, s, s) with `map[b, c, r, col] = tokens[b, r·s + col, c]`.
pub fn tokens_to_map(tokens: &Tensor) -> Result<Tensor> {
    let (b, n, c) = tokens.dims3()?;
    let s = (n as f64).sqrt().round() as usize;
    if s * s != n {
        candle_core::bail!("t2f needs a square token count, got {n}");
    }
    tokens.transpose(1, 2)?.reshape((b, c, s, s))
}

/// `f2t`: the inverse of [`tokens_to_map`].
pub fn map_to_tokens(map: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = map.dims4()?;
    map.reshape((b, c, h * w))?.transpose(1, 2)
}

/// Layout of the tokens side of a 1×1 convolution between a token sequence and a square map.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TokenSide {
    /// tokens (B, P, C) in → map (B, O, s, s) out: `t2f` fused into the convolution.
    Input,
    /// map (B, C, s, s) in → tokens (B, P, O) out: `f2t` fused into the convolution.
    Output,
}

struct PointwiseTokensOp {
    side: TokenSide,
    /// Images, positions per image, input channels, output channels.
    dims: (usize, usize, usize, usize),
    out_shape: Shape,
}

impl CustomOp3 for PointwiseTokensOp {
    fn name(&self) -> &'static str {
        "dcpt-pointwise-tokens"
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
        let (x, w, bias) = (slice(xs, xl)?, slice(ws, wl)?, slice(bs, bl)?);
        let (b, p, c, o) = self.dims;
        let wm = Mat::row_major(w, o, c);
        let mut out = vec![0f32; b * o * p];
        for (src, dst) in x.chunks_exact(p * c).zip(out.chunks_exact_mut(o * p)) {
            match self.side {
                TokenSide::Input => {
                    // map (O, P) = W (O, C) · tokensᵀ (C, P)
                    dst.chunks_exact_mut(p)
                        .zip(bias)
                        .for_each(|(row, &v)| row.fill(v));
                    let tokens_t = Mat::row_major(src, p, c).t();
                    gemm(
                        MatMut::row_major(dst, o, p),
                        wm,
                        tokens_t,
                        1.0,
                        Store::Accumulate,
                        Threads::All,
                    );
                }
                TokenSide::Output => {
                    // tokens (P, O) = mapᵀ (P, C) · Wᵀ (C, O)
                    dst.chunks_exact_mut(o)
                        .for_each(|row| row.copy_from_slice(bias));
                    let map_t = Mat::row_major(src, c, p).t();
                    gemm(
                        MatMut::row_major(dst, p, o),
                        map_t,
                        wm.t(),
                        1.0,
                        Store::Accumulate,
                        Threads::All,
                    );
                }
            }
        }
        Ok((CpuStorage::F32(out), self.out_shape.clone()))
    }

    fn bwd(
        &self,
        xs: &Tensor,
        ws: &Tensor,
        bs: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, p, c, o) = self.dims;
        let (want_x, want_w, want_b) = (xs.track_op(), ws.track_op(), bs.track_op());
        let (dx, dw, db) = with(grad, |g| {
            with(xs, |x| {
                with(ws, |w| {
                    let wm = Mat::row_major(w, o, c);
                    let mut dx = vec![0f32; if want_x { b * p * c } else { 0 }];
                    let mut dw = vec![0f32; if want_w { o * c } else { 0 }];
                    let mut db = vec![0f32; if want_b { o } else { 0 }];
                    for bi in 0..b {
                        let gi = &g[bi * o * p..(bi + 1) * o * p];
                        let xi = &x[bi * p * c..(bi + 1) * p * c];
                        // The gradient as (O, P) and the input as (C, P), whichever side is tokens.
                        let (gm, xm) = match self.side {
                            TokenSide::Input => {
                                (Mat::row_major(gi, o, p), Mat::row_major(xi, p, c).t())
                            }
                            TokenSide::Output => {
                                (Mat::row_major(gi, p, o).t(), Mat::row_major(xi, c, p))
                            }
                        };
                        if want_x {
                            let dst = &mut dx[bi * p * c..(bi + 1) * p * c];
                            // dx as (C, P) = Wᵀ (C, O) · g (O, P)
                            match self.side {
                                TokenSide::Input => gemm(
                                    MatMut::row_major(dst, p, c),
                                    gm.t(),
                                    wm,
                                    1.0,
                                    Store::Overwrite,
                                    Threads::All,
                                ),
                                TokenSide::Output => gemm(
                                    MatMut::row_major(dst, c, p),
                                    wm.t(),
                                    gm,
                                    1.0,
                                    Store::Overwrite,
                                    Threads::All,
                                ),
                            }
                        }
                        if want_w {
                            // dW (O, C) += g (O, P) · xᵀ (P, C)
                            gemm(
                                MatMut::row_major(&mut dw, o, c),
                                gm,
                                xm.t(),
                                1.0,
                                Store::Accumulate,
                                Threads::All,
                            );
                        }
                        if want_b {
                            match self.side {
                                TokenSide::Input => db
                                    .iter_mut()
                                    .zip(gi.chunks_exact(p))
                                    .for_each(|(a, r)| *a += r.iter().sum::<f32>()),
                                TokenSide::Output => db
                                    .iter_mut()
                                    .zip(column_sums(gi, o))
                                    .for_each(|(a, v)| *a += v),
                            }
                        }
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

/// A 1×1 convolution (weight (O, C, 1, 1), bias (O,)) whose input or output is in token layout, so that the
/// `t2f` / `f2t` transposes cost nothing.
pub fn pointwise_tokens(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    side: TokenSide,
) -> Result<Tensor> {
    let (o, c, kh, kw) = weight.dims4()?;
    if kh != 1 || kw != 1 || bias.elem_count() != o {
        candle_core::bail!(
            "pointwise_tokens needs a 1×1 kernel and {o} biases, got {:?} and {:?}",
            weight.dims(),
            bias.dims()
        )
    }
    let (dims, out_shape) = match side {
        TokenSide::Input => {
            let (b, p, ch) = xs.dims3()?;
            let s = (p as f64).sqrt().round() as usize;
            if ch != c || s * s != p {
                candle_core::bail!(
                    "pointwise_tokens: tokens {:?} vs weight with {c} inputs",
                    xs.dims()
                )
            }
            ((b, p, c, o), Shape::from((b, o, s, s)))
        }
        TokenSide::Output => {
            let (b, ch, h, w) = xs.dims4()?;
            if ch != c {
                candle_core::bail!(
                    "pointwise_tokens: map {:?} vs weight with {c} inputs",
                    xs.dims()
                )
            }
            ((b, h * w, c, o), Shape::from((b, h * w, o)))
        }
    };
    xs.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        PointwiseTokensOp {
            side,
            dims,
            out_shape,
        },
    )
}
