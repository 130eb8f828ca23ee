//! Sigmoid-gated element-wise ops, each one pass with its backward: the interpolation of two tensors by one
//! gate, `(1 − σ(l))·a + σ(l)·b`, and the addition of a token sequence into a range of another, each token
//! weighed by its own gate. (The model's GFA steps of SPEC §2 are these two: the prompt↔prompt mix and the
//! per-token prompt↔base injection.)

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use super::storage::{sigmoid, slice, tensor, values, with};

/// `(1 − g)·a + g·b` with `g = σ(logit)`, one scalar logit.
struct SigmoidMixOp;

impl CustomOp3 for SigmoidMixOp {
    fn name(&self) -> &'static str {
        "dcpt-sigmoid-mix"
    }

    fn cpu_fwd(
        &self,
        ps: &CpuStorage,
        pl: &Layout,
        qs: &CpuStorage,
        ql: &Layout,
        ls: &CpuStorage,
        ll: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (p, q, l) = (slice(ps, pl)?, slice(qs, ql)?, slice(ls, ll)?);
        let g = sigmoid(l[0]);
        let out = p
            .iter()
            .zip(q)
            .map(|(p, q)| (1.0 - g) * p + g * q)
            .collect();
        Ok((CpuStorage::F32(out), pl.shape().clone()))
    }

    fn bwd(
        &self,
        prompt: &Tensor,
        previous: &Tensor,
        logit: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = sigmoid(values(logit)?[0]);
        let (dp, dq, dl) = with(grad, |gr| {
            let dp = prompt
                .track_op()
                .then(|| gr.iter().map(|v| (1.0 - g) * v).collect::<Vec<f32>>());
            let dq = previous
                .track_op()
                .then(|| gr.iter().map(|v| g * v).collect::<Vec<f32>>());
            let dl = if logit.track_op() {
                // d/dl = g(1 − g) · Σ grad·(p_prev − p)
                let s = with(prompt, |p| {
                    with(previous, |q| {
                        gr.iter()
                            .zip(p.iter().zip(q))
                            .map(|(g, (p, q))| (g * (q - p)) as f64)
                            .sum::<f64>()
                    })
                })??;
                Some((s * (g * (1.0 - g)) as f64) as f32)
            } else {
                None
            };
            Ok::<_, candle_core::Error>((dp, dq, dl))
        })??;
        Ok((
            dp.map(|v| tensor(v, prompt.shape())).transpose()?,
            dq.map(|v| tensor(v, previous.shape())).transpose()?,
            dl.map(|v| tensor(vec![v], logit.shape())).transpose()?,
        ))
    }
}

/// `(1 − σ(logit))·prompt + σ(logit)·previous` for same-shaped tensors and a one-element logit.
pub fn sigmoid_mix(prompt: &Tensor, previous: &Tensor, logit: &Tensor) -> Result<Tensor> {
    if prompt.dims() != previous.dims() || logit.elem_count() != 1 {
        candle_core::bail!(
            "sigmoid_mix: prompt {:?}, previous {:?}, logit {:?}",
            prompt.dims(),
            previous.dims(),
            logit.dims()
        )
    }
    prompt
        .contiguous()?
        .apply_op3(&previous.contiguous()?, &logit.contiguous()?, SigmoidMixOp)
}

/// `h[:, Lz + t] += f_t · x[:, t]` on (B, Lz + Lx, D) tokens, `f_t = σ(logit_t)` (gated) or 1.
struct GatedAddOp {
    lz: usize,
}

impl GatedAddOp {
    fn forward(
        &self,
        h: &[f32],
        hl: &Layout,
        p: &[f32],
        gate: Option<&[f32]>,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, n, d) = hl.shape().dims3()?;
        let lx = n - self.lz;
        let mut out = h.to_vec();
        for bi in 0..b {
            for t in 0..lx {
                let f = gate.map_or(1.0, |g| sigmoid(g[t]));
                let dst = &mut out[(bi * n + self.lz + t) * d..][..d];
                let src = &p[(bi * lx + t) * d..][..d];
                dst.iter_mut().zip(src).for_each(|(o, q)| *o += f * q);
            }
        }
        Ok((CpuStorage::F32(out), hl.shape().clone()))
    }

    /// Gradients of the prompt and the gate logits (when asked for).
    fn backward(
        &self,
        h: &Tensor,
        prompt: &Tensor,
        logits: Option<&Tensor>,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, n, d) = h.dims3()?;
        let lx = n - self.lz;
        let gate = logits.map(values).transpose()?;
        let want_l = logits.is_some_and(|l| l.track_op());
        let (dp, dl) = with(grad, |g| {
            let search = |bi: usize, t: usize| &g[(bi * n + self.lz + t) * d..][..d];
            let dp = prompt.track_op().then(|| {
                let mut dp = vec![0f32; b * lx * d];
                for bi in 0..b {
                    for t in 0..lx {
                        let f = gate.as_ref().map_or(1.0, |l| sigmoid(l[t]));
                        dp[(bi * lx + t) * d..][..d]
                            .iter_mut()
                            .zip(search(bi, t))
                            .for_each(|(o, g)| *o = f * g);
                    }
                }
                dp
            });
            let dl = match (&gate, want_l) {
                (Some(l), true) => Some(with(prompt, |p| {
                    (0..lx)
                        .map(|t| {
                            let s: f64 = (0..b)
                                .map(|bi| {
                                    search(bi, t)
                                        .iter()
                                        .zip(&p[(bi * lx + t) * d..][..d])
                                        .map(|(g, p)| (g * p) as f64)
                                        .sum::<f64>()
                                })
                                .sum();
                            let f = sigmoid(l[t]);
                            (s * (f * (1.0 - f)) as f64) as f32
                        })
                        .collect::<Vec<f32>>()
                })?),
                _ => None,
            };
            Ok::<_, candle_core::Error>((dp, dl))
        })??;
        Ok((
            h.track_op().then(|| grad.clone()),
            dp.map(|v| tensor(v, prompt.shape())).transpose()?,
            match (dl, logits) {
                (Some(v), Some(l)) => Some(tensor(v, l.shape())?),
                _ => None,
            },
        ))
    }
}

impl CustomOp2 for GatedAddOp {
    fn name(&self) -> &'static str {
        "dcpt-add-tokens"
    }

    fn cpu_fwd(
        &self,
        hs: &CpuStorage,
        hl: &Layout,
        ps: &CpuStorage,
        pl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.forward(slice(hs, hl)?, hl, slice(ps, pl)?, None)
    }

    fn bwd(
        &self,
        h: &Tensor,
        prompt: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dh, dp, _) = self.backward(h, prompt, None, grad)?;
        Ok((dh, dp))
    }
}

impl CustomOp3 for GatedAddOp {
    fn name(&self) -> &'static str {
        "dcpt-add-gated-tokens"
    }

    fn cpu_fwd(
        &self,
        hs: &CpuStorage,
        hl: &Layout,
        ps: &CpuStorage,
        pl: &Layout,
        ls: &CpuStorage,
        ll: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.forward(slice(hs, hl)?, hl, slice(ps, pl)?, Some(slice(ls, ll)?))
    }

    fn bwd(
        &self,
        h: &Tensor,
        prompt: &Tensor,
        logits: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        self.backward(h, prompt, Some(logits), grad)
    }
}

/// Adds `prompt` (B, Lx, D) to the tokens of h (B, Lz + Lx, D) after the first `lz`, token t weighed by
/// `σ(logit_t)` when `gate_logits` (Lx,) are given.
pub fn add_gated_tokens(
    h: &Tensor,
    lz: usize,
    prompt: &Tensor,
    gate_logits: Option<&Tensor>,
) -> Result<Tensor> {
    let (b, n, d) = h.dims3()?;
    let lx = n.saturating_sub(lz);
    if prompt.dims() != [b, lx, d] || gate_logits.is_some_and(|l| l.elem_count() != lx) {
        candle_core::bail!(
            "add_gated_tokens: tokens {:?} (template {lz}) vs prompt {:?}, gate {:?}",
            h.dims(),
            prompt.dims(),
            gate_logits.map(|l| l.dims().to_vec())
        )
    }
    let (h, prompt) = (h.contiguous()?, prompt.contiguous()?);
    let op = GatedAddOp { lz };
    match gate_logits {
        Some(l) => h.apply_op3(&prompt, &l.contiguous()?, op),
        None => h.apply_op2(&prompt, op),
    }
}
