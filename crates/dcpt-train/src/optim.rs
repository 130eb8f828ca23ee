//! AdamW with PyTorch semantics and checkpointable state, total-norm gradient clipping and the step-decay
//! learning-rate schedule of SPEC §6.
//!
//! candle-nn has an AdamW, but its moments are private, so a run could not be resumed exactly; this one keeps
//! `(exp_avg, exp_avg_sq, step)` per parameter and saves them as safetensors. Only the parameters it was built
//! with get state — in the prompt stage that is the prompt parameters alone.

use std::collections::{BTreeSet, HashMap};
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};
use crate::io;

/// Hyper-parameters other than the learning rate, which comes per step from the schedule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-4,
        }
    }
}

/// A parameter the optimiser updates, at `lr_multiplier` times the scheduled learning rate.
#[derive(Debug, Clone)]
pub struct TrainableParam {
    pub name: String,
    pub var: Var,
    pub lr_multiplier: f64,
}

#[derive(Debug)]
struct Slot {
    name: String,
    var: Var,
    lr_multiplier: f64,
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
    /// Steps this parameter was updated in; like PyTorch, a parameter without a gradient is skipped.
    step: u64,
}

const FORMAT: &str = "dcpt-adamw-1";

/// The per-step constants of one parameter's AdamW update.
#[derive(Debug, Clone, Copy)]
struct UpdateConstants {
    beta1: f64,
    beta2: f64,
    eps: f64,
    /// 1 − lr·wd.
    decay: f64,
    /// 1 / √(1 − β2^t).
    inv_bias_correction2_sqrt: f64,
    /// lr / (1 − β1^t).
    step_size: f64,
    /// The factor the gradient is scaled by first (gradient clipping's coefficient), if any.
    grad_scale: Option<f64>,
}

/// Runs `f` on the f32 values of a CPU tensor, read in place when it is contiguous (copied otherwise).
fn with_values<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    {
        let (storage, layout) = t.storage_and_layout();
        if let (candle_core::Storage::Cpu(cpu), Some((a, b))) =
            (&*storage, layout.contiguous_offsets())
        {
            return Ok(f(&cpu.as_slice::<f32>()?[a..b]));
        }
    }
    Ok(f(&t.flatten_all()?.to_vec1::<f32>()?))
}

/// The AdamW update of one parameter in candle's ops (any device and float type).
fn composed_update(slot: &mut Slot, grad: &Tensor, k: UpdateConstants) -> Result<()> {
    let grad = &match k.grad_scale {
        Some(s) => grad.affine(s, 0.0)?,
        None => grad.clone(),
    };
    let param = slot.var.as_tensor().detach().affine(k.decay, 0.0)?;
    slot.exp_avg = (slot.exp_avg.affine(k.beta1, 0.0)? + grad.affine(1.0 - k.beta1, 0.0)?)?;
    slot.exp_avg_sq =
        (slot.exp_avg_sq.affine(k.beta2, 0.0)? + grad.sqr()?.affine(1.0 - k.beta2, 0.0)?)?;
    let denom = slot
        .exp_avg_sq
        .sqrt()?
        .affine(k.inv_bias_correction2_sqrt, k.eps)?;
    let update = slot.exp_avg.div(&denom)?.affine(k.step_size, 0.0)?;
    slot.var.set(&(param - update)?)?;
    Ok(())
}

/// Runs `f` on the f32 values of a contiguous CPU tensor, mutably and in place (through candle's in-place op,
/// which holds the storage's write lock while `f` runs). Nesting calls for distinct tensors gives `f` several
/// mutable slices at once.
fn with_values_mut<R>(t: &Tensor, f: impl FnOnce(&mut [f32]) -> R) -> Result<R> {
    use std::cell::RefCell;
    struct InPlace<F, R> {
        f: RefCell<Option<F>>,
        out: RefCell<Option<R>>,
    }
    impl<F: FnOnce(&mut [f32]) -> R, R> candle_core::InplaceOp1 for InPlace<F, R> {
        fn name(&self) -> &'static str {
            "dcpt-adamw-in-place"
        }
        fn cpu_fwd(
            &self,
            storage: &mut candle_core::CpuStorage,
            layout: &candle_core::Layout,
        ) -> candle_core::Result<()> {
            let Some((a, b)) = layout.contiguous_offsets() else {
                candle_core::bail!("in-place update of a non-contiguous tensor")
            };
            let candle_core::CpuStorage::F32(values) = storage else {
                candle_core::bail!("in-place update of a non-f32 tensor")
            };
            let f = self
                .f
                .borrow_mut()
                .take()
                .expect("the in-place op runs once");
            *self.out.borrow_mut() = Some(f(&mut values[a..b]));
            Ok(())
        }
    }
    let op = InPlace {
        f: RefCell::new(Some(f)),
        out: RefCell::new(None),
    };
    t.inplace_op1(&op)?;
    Ok(op.out.into_inner().expect("the in-place op ran"))
}

/// The AdamW update of one f32 CPU parameter in one pass, in place: the parameter and both moments are
/// rewritten where they lie, so a step allocates nothing (fresh outputs cost the foundation 3 × 376 MB of page
/// faults and a copy into the variable each step). The operations are the composed form's, in its order and in
/// f32 (candle's `affine(mul, add)` is `x·mul + add` with both cast to f32, `grad_scale` included), so that
/// both give the same bits.
fn fused_update(slot: &mut Slot, grad: &Tensor, k: UpdateConstants) -> Result<()> {
    use rayon::prelude::*;
    let f = |x: f64| x as f32;
    let (b1, one_b1, b2, one_b2) = (f(k.beta1), f(1.0 - k.beta1), f(k.beta2), f(1.0 - k.beta2));
    let (decay, inv_bc2, eps, step) = (
        f(k.decay),
        f(k.inv_bias_correction2_sqrt),
        f(k.eps),
        f(k.step_size),
    );
    let scale = k.grad_scale.map(f);
    let grad = grad.contiguous()?;
    // The moments are this optimiser's own storage (see `AdamW::new` and `load`); the variable is written in
    // place as `Var::set` would.
    with_values_mut(&slot.exp_avg, |m| {
        with_values_mut(&slot.exp_avg_sq, |v| {
            with_values_mut(slot.var.as_tensor(), |p| {
                with_values(&grad, |g| {
                    if [m.len(), v.len(), g.len()] != [p.len(); 3] {
                        return Err(TrainError::Usage(format!(
                            "`{}`: parameter, gradient and moments have {}, {}, {} and {} values",
                            slot.name,
                            p.len(),
                            g.len(),
                            m.len(),
                            v.len()
                        )));
                    }
                    const CHUNK: usize = 1 << 14;
                    p.par_chunks_mut(CHUNK)
                        .zip(m.par_chunks_mut(CHUNK))
                        .zip(v.par_chunks_mut(CHUNK))
                        .zip(g.par_chunks(CHUNK))
                        .for_each(|(((p, m), v), g)| {
                            // One loop per case, so that neither carries a branch per element.
                            let update = |p: &mut f32, m: &mut f32, v: &mut f32, g: f32| {
                                let param = *p * decay + 0.0;
                                let mi = (*m * b1 + 0.0) + (g * one_b1 + 0.0);
                                let vi = (*v * b2 + 0.0) + ((g * g) * one_b2 + 0.0);
                                let denom = vi.sqrt() * inv_bc2 + eps;
                                *p = param - ((mi / denom) * step + 0.0);
                                *m = mi;
                                *v = vi;
                            };
                            let rows = p.iter_mut().zip(m).zip(v).zip(g);
                            match scale {
                                Some(s) => {
                                    rows.for_each(|(((p, m), v), &g)| update(p, m, v, g * s + 0.0))
                                }
                                None => rows.for_each(|(((p, m), v), &g)| update(p, m, v, g)),
                            }
                        });
                    Ok(())
                })
            })
        })
    })?????;
    Ok(())
}

/// Decoupled-weight-decay Adam (`torch.optim.AdamW`, non-amsgrad): per parameter with gradient `g` and
/// `lr = base_lr · multiplier`: `p ← p·(1 − lr·wd)`, `m ← β1·m + (1−β1)·g`, `v ← β2·v + (1−β2)·g²`,
/// `p ← p − lr/(1−β1^t) · m / (√v/√(1−β2^t) + ε)`.
#[derive(Debug)]
pub struct AdamW {
    config: AdamWConfig,
    slots: Vec<Slot>,
}

impl AdamW {
    pub fn new(params: Vec<TrainableParam>, config: AdamWConfig) -> Result<Self> {
        let mut seen = BTreeSet::new();
        let mut slots = Vec::with_capacity(params.len());
        for p in params {
            if !seen.insert(p.name.clone()) {
                return Err(TrainError::Usage(format!(
                    "parameter `{}` given to the optimiser twice",
                    p.name
                )));
            }
            if !p.var.dtype().is_float() {
                return Err(TrainError::Usage(format!(
                    "parameter `{}` has dtype {:?}; only floating-point tensors can be trained",
                    p.name,
                    p.var.dtype()
                )));
            }
            let exp_avg = p.var.as_tensor().zeros_like()?;
            let exp_avg_sq = p.var.as_tensor().zeros_like()?;
            slots.push(Slot {
                name: p.name,
                var: p.var,
                lr_multiplier: p.lr_multiplier,
                exp_avg,
                exp_avg_sq,
                step: 0,
            });
        }
        Ok(Self { config, slots })
    }

    pub fn config(&self) -> &AdamWConfig {
        &self.config
    }

    pub fn len(&self) -> usize {
        self.slots.len()
    }

    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// Names of the parameters with optimiser state, in the order gradients are given.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.slots.iter().map(|s| s.name.as_str())
    }

    /// The number of elements the optimiser trains.
    pub fn trainable_elements(&self) -> usize {
        self.slots.iter().map(|s| s.var.elem_count()).sum()
    }

    pub fn var(&self, index: usize) -> Option<&Var> {
        self.slots.get(index).map(|s| &s.var)
    }

    /// The gradients of the optimiser's parameters, aligned with [`AdamW::names`].
    pub fn gradients(&self, grads: &GradStore) -> Vec<Option<Tensor>> {
        self.slots
            .iter()
            .map(|s| grads.get(s.var.as_tensor()).cloned())
            .collect()
    }

    /// One update with gradients aligned with [`AdamW::names`]; `None` leaves that parameter and its state alone.
    pub fn step(&mut self, grads: &[Option<Tensor>], base_lr: f64) -> Result<()> {
        self.step_with_grad_scale(grads, base_lr, 1.0)
    }

    /// [`AdamW::step`] on the gradients scaled by `grad_scale` (the coefficient of [`clip_coefficient`]), with
    /// the scaling done inside the update: the same bits as scaling them first (`clip_grad_norm`), without
    /// writing a scaled copy of every gradient.
    pub fn step_with_grad_scale(
        &mut self,
        grads: &[Option<Tensor>],
        base_lr: f64,
        grad_scale: f64,
    ) -> Result<()> {
        if grads.len() != self.slots.len() {
            return Err(TrainError::Usage(format!(
                "optimiser step got {} gradients for {} parameters",
                grads.len(),
                self.slots.len()
            )));
        }
        let AdamWConfig {
            beta1,
            beta2,
            eps,
            weight_decay,
        } = self.config;
        for (slot, grad) in self.slots.iter_mut().zip(grads) {
            let Some(grad) = grad else { continue };
            let grad = grad.detach();
            slot.step += 1;
            let lr = base_lr * slot.lr_multiplier;
            let bias_correction1 = 1.0 - beta1.powi(slot.step as i32);
            let bias_correction2_sqrt = (1.0 - beta2.powi(slot.step as i32)).sqrt();

            let k = UpdateConstants {
                beta1,
                beta2,
                eps,
                decay: 1.0 - lr * weight_decay,
                inv_bias_correction2_sqrt: 1.0 / bias_correction2_sqrt,
                step_size: lr / bias_correction1,
                grad_scale: (grad_scale != 1.0).then_some(grad_scale),
            };
            // One fused pass over f32 CPU values; the composed form (the reference, and what CUDA runs)
            // allocates a tensor per operation, which for the foundation's 94M parameters was ~1 s a step.
            if slot.var.device().is_cpu() && slot.var.dtype() == DType::F32 {
                fused_update(slot, &grad, k)?;
            } else {
                composed_update(slot, &grad, k)?;
            }
        }
        Ok(())
    }

    /// `exp_avg.<name>` and `exp_avg_sq.<name>` for every parameter: copies, since the optimiser updates its
    /// own in place.
    pub fn state_tensors(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::with_capacity(2 * self.slots.len());
        for s in &self.slots {
            out.insert(format!("exp_avg.{}", s.name), s.exp_avg.copy()?);
            out.insert(format!("exp_avg_sq.{}", s.name), s.exp_avg_sq.copy()?);
        }
        Ok(out)
    }

    /// Per-parameter step counts.
    pub fn steps(&self) -> HashMap<String, u64> {
        self.slots
            .iter()
            .map(|s| (s.name.clone(), s.step))
            .collect()
    }

    /// Writes the state atomically as safetensors; the step counts and hyper-parameters go into the metadata.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut meta = HashMap::new();
        meta.insert("format".to_string(), FORMAT.to_string());
        meta.insert(
            "config".to_string(),
            serde_json::to_string(&self.config)
                .map_err(|e| TrainError::checkpoint(path, e.to_string()))?,
        );
        let steps: std::collections::BTreeMap<_, _> = self.steps().into_iter().collect();
        meta.insert(
            "steps".to_string(),
            serde_json::to_string(&steps)
                .map_err(|e| TrainError::checkpoint(path, e.to_string()))?,
        );
        Ok(dcpt_io::save_safetensors(
            path,
            &self.state_tensors()?,
            Some(meta),
        )?)
    }

    /// Restores state written by [`AdamW::save`] for exactly this set of parameters.
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let device = self
            .slots
            .first()
            .map(|s| s.var.device().clone())
            .unwrap_or(Device::Cpu);
        let (tensors, meta) = io::load_safetensors(path, &device)?;
        if meta.get("format").map(String::as_str) != Some(FORMAT) {
            return Err(TrainError::checkpoint(
                path,
                format!("not an optimiser state file (format is not {FORMAT})"),
            ));
        }
        let steps: HashMap<String, u64> = meta
            .get("steps")
            .ok_or_else(|| TrainError::checkpoint(path, "metadata lacks `steps`"))
            .and_then(|s| {
                serde_json::from_str(s)
                    .map_err(|e| TrainError::checkpoint(path, format!("bad `steps`: {e}")))
            })?;
        let saved: BTreeSet<&str> = steps.keys().map(String::as_str).collect();
        let ours: BTreeSet<&str> = self.names().collect();
        if saved != ours {
            let missing: Vec<_> = ours.difference(&saved).copied().collect();
            let extra: Vec<_> = saved.difference(&ours).copied().collect();
            return Err(TrainError::checkpoint(
                path,
                format!(
                    "optimiser state is for other parameters: {} missing [{}], {} unexpected [{}]",
                    missing.len(),
                    missing.join(", "),
                    extra.len(),
                    extra.join(", ")
                ),
            ));
        }
        for slot in &mut self.slots {
            let take = |prefix: &str| -> Result<Tensor> {
                let key = format!("{prefix}.{}", slot.name);
                let t = tensors.get(&key).ok_or_else(|| {
                    TrainError::checkpoint(path, format!("missing tensor `{key}`"))
                })?;
                if t.dims() != slot.var.dims() {
                    return Err(TrainError::checkpoint(
                        path,
                        format!(
                            "`{key}` has shape {:?}, the parameter has {:?}",
                            t.dims(),
                            slot.var.dims()
                        ),
                    ));
                }
                // A copy: the moments are updated in place and must own their storage.
                Ok(t.to_dtype(slot.var.dtype())?.copy()?)
            };
            slot.exp_avg = take("exp_avg")?;
            slot.exp_avg_sq = take("exp_avg_sq")?;
            slot.step = steps[&slot.name];
        }
        Ok(())
    }
}

/// Scales the gradients so their joint L2 norm is at most `max_norm` (`torch.nn.utils.clip_grad_norm_`:
/// coefficient `max_norm / (norm + 1e-6)`, capped at 1) and returns the norm before clipping. A non-finite
/// norm is returned as is and the gradients are left untouched, for the caller to stop on.
pub fn clip_grad_norm(grads: &mut [Option<Tensor>], max_norm: f64) -> Result<f64> {
    let (total, coef) = clip_coefficient(grads, max_norm)?;
    if coef != 1.0 {
        for g in grads.iter_mut().flatten() {
            *g = g.affine(coef, 0.0)?;
        }
    }
    Ok(total)
}

/// The clipping of [`clip_grad_norm`] without applying it: the joint norm before clipping and the coefficient
/// to scale the gradients by (1 when the norm is within `max_norm` or not finite), for
/// [`AdamW::step_with_grad_scale`].
pub fn clip_coefficient(grads: &[Option<Tensor>], max_norm: f64) -> Result<(f64, f64)> {
    let total = total_norm(grads)?;
    let coef = max_norm / (total + 1e-6);
    Ok((
        total,
        if total.is_finite() && coef < 1.0 {
            coef
        } else {
            1.0
        },
    ))
}

/// Joint L2 norm of the gradients present, accumulated in f32 on their device with one transfer at the end.
pub fn total_norm(grads: &[Option<Tensor>]) -> Result<f64> {
    use rayon::prelude::*;
    let present: Vec<&Tensor> = grads.iter().flatten().collect();
    // Each tensor's Σg² as candle's `g.sqr()?.sum_all()` gives it, to the bit: read in place, one tensor per
    // task, where this CPU sums in the order `sum_of_squares_in_candle_order` follows; by candle elsewhere.
    let fused = candle_sums_with_avx2();
    let squares: Vec<Tensor> = present
        .par_iter()
        .map(|g| -> Result<Tensor> {
            if fused && g.device().is_cpu() && g.dtype() == DType::F32 {
                let sum = with_values(g, sum_of_squares_in_candle_order)?;
                Ok(Tensor::new(sum, g.device())?)
            } else {
                Ok(g.to_dtype(DType::F32)?.sqr()?.sum_all()?)
            }
        })
        .collect::<Result<_>>()?;
    if squares.is_empty() {
        return Ok(0.0);
    }
    let sum = Tensor::stack(&squares, 0)?.sum_all()?.to_scalar::<f32>()?;
    Ok((sum as f64).sqrt())
}

/// Whether candle's f32 `sum_all` on this CPU is its AVX `vec_sum` (x86 with AVX2), whose order
/// [`sum_of_squares_in_candle_order`] follows.
fn candle_sums_with_avx2() -> bool {
    #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
    {
        std::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(any(target_arch = "x86", target_arch = "x86_64")))]
    {
        false
    }
}

/// Σx² in the order of candle 0.11's AVX `vec_sum` over `x.sqr()` (each square rounded to f32 first): 32 lane
/// sums over the 32-aligned prefix (lane = index mod 32), folded as its four 8-wide registers are
/// (0+1, 2+3, then 0+2; within the register l + (l+4), then (0+1) + (2+3)), then the tail added in
/// sequence. Reading the gradient once instead of writing and re-reading its squares; clipping then sees the
/// norm candle's ops would give (`total_norm_matches_candle_bit_for_bit`), so training results do not move.
fn sum_of_squares_in_candle_order(x: &[f32]) -> f32 {
    let aligned = x.len() & !31;
    let mut lanes = [0f32; 32];
    for chunk in x[..aligned].chunks_exact(32) {
        for (lane, v) in lanes.iter_mut().zip(chunk) {
            *lane += v * v;
        }
    }
    let mut reg = [0f32; 8];
    for (l, r) in reg.iter_mut().enumerate() {
        *r = (lanes[l] + lanes[8 + l]) + (lanes[16 + l] + lanes[24 + l]);
    }
    let t: [f32; 4] = std::array::from_fn(|l| reg[l] + reg[l + 4]);
    let mut sum = (t[0] + t[1]) + (t[2] + t[3]);
    for v in &x[aligned..] {
        sum += v * v;
    }
    sum
}

/// Step decay: `base_lr` until `drop_epoch` (0-based), then `base_lr · gamma` (SPEC §6: ×0.1 at epoch 240 of
/// 300 for the foundation, 48 of 60 for the prompts; PyTorch's StepLR stepped after each epoch gives the same).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepDecay {
    pub base_lr: f64,
    pub drop_epoch: usize,
    pub gamma: f64,
}

impl StepDecay {
    /// Learning rate of 0-based `epoch`.
    pub fn lr(&self, epoch: usize) -> f64 {
        if epoch >= self.drop_epoch {
            self.base_lr * self.gamma
        } else {
            self.base_lr
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn var(values: &[f32]) -> Var {
        Var::from_tensor(&Tensor::new(values, &Device::Cpu).unwrap()).unwrap()
    }

    /// A seeded stream of values in ±0.5 times powers of ten over `decades` decades around 1, where the order
    /// of f32 operations shows in the result.
    fn mixed_magnitudes(seed: u64, decades: u64) -> impl FnMut() -> f32 {
        let mut state = seed;
        move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5)
                * 10f32.powi((state % decades) as i32 - (decades / 2) as i32)
        }
    }

    /// Scalar AdamW in f64 as the reference: the same recursion written out by hand.
    fn adamw_reference(p0: f64, grads: &[f64], lr: f64, c: AdamWConfig) -> f64 {
        let (mut p, mut m, mut v) = (p0, 0.0, 0.0);
        for (t, g) in grads.iter().enumerate() {
            let t = (t + 1) as i32;
            p *= 1.0 - lr * c.weight_decay;
            m = c.beta1 * m + (1.0 - c.beta1) * g;
            v = c.beta2 * v + (1.0 - c.beta2) * g * g;
            let denom = (v / (1.0 - c.beta2.powi(t))).sqrt() + c.eps;
            p -= lr / (1.0 - c.beta1.powi(t)) * m / denom;
        }
        p
    }

    /// The fused CPU update (in place) gives the composed form's bits, over several steps (moments, bias
    /// corrections and a gradient scale included), on values that exercise rounding (random magnitudes, zeros,
    /// negative zeros).
    #[test]
    fn fused_update_matches_the_composed_form_bit_for_bit() {
        let n = 40_000; // more than one parallel chunk
        let mut next = mixed_magnitudes(12345, 7);
        let mut p0: Vec<f32> = (0..n).map(|_| next()).collect();
        p0[0] = 0.0;
        p0[1] = -0.0;
        let make = |values: &[f32]| {
            let t = Tensor::from_vec(values.to_vec(), (200, n / 200), &Device::Cpu).unwrap();
            Slot {
                name: "w".into(),
                var: Var::from_tensor(&t).unwrap(),
                lr_multiplier: 1.0,
                exp_avg: t.zeros_like().unwrap(),
                exp_avg_sq: t.zeros_like().unwrap(),
                step: 0,
            }
        };
        let (mut fused, mut composed) = (make(&p0), make(&p0));
        for t in 1..=3 {
            let mut g: Vec<f32> = (0..n).map(|_| next()).collect();
            g[2] = 0.0;
            let g = Tensor::from_vec(g, (200, n / 200), &Device::Cpu).unwrap();
            let (b1, b2): (f64, f64) = (0.9, 0.999);
            let k = UpdateConstants {
                beta1: b1,
                beta2: b2,
                eps: 1e-8,
                decay: 1.0 - 4e-4 * 1e-4,
                inv_bias_correction2_sqrt: 1.0 / (1.0 - b2.powi(t)).sqrt(),
                step_size: 4e-4 / (1.0 - b1.powi(t)),
                // Step 2 also scales the gradient, as clipping does.
                grad_scale: (t == 2).then_some(0.37),
            };
            fused_update(&mut fused, &g, k).unwrap();
            composed_update(&mut composed, &g, k).unwrap();
        }
        let bits = |t: &Tensor| -> Vec<u32> {
            t.flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .into_iter()
                .map(f32::to_bits)
                .collect()
        };
        assert_eq!(bits(fused.var.as_tensor()), bits(composed.var.as_tensor()));
        assert_eq!(bits(&fused.exp_avg), bits(&composed.exp_avg));
        assert_eq!(bits(&fused.exp_avg_sq), bits(&composed.exp_avg_sq));
        assert_ne!(
            bits(fused.var.as_tensor()),
            bits(&Tensor::new(p0.as_slice(), &Device::Cpu).unwrap())
        );
    }

    #[test]
    fn adamw_matches_scalar_recursion_with_multipliers() {
        let c = AdamWConfig::default();
        let a = var(&[1.0, -2.0]);
        let b = var(&[0.5]);
        let mut opt = AdamW::new(
            vec![
                TrainableParam {
                    name: "a".into(),
                    var: a.clone(),
                    lr_multiplier: 1.0,
                },
                TrainableParam {
                    name: "b".into(),
                    var: b.clone(),
                    lr_multiplier: 0.1,
                },
            ],
            c,
        )
        .unwrap();
        let ga = [[0.3f32, -1.5], [0.1, 0.2], [-0.4, 2.0]];
        let gb = [0.01f32, -0.02, 0.03];
        for i in 0..3 {
            let grads = vec![
                Some(Tensor::new(&ga[i], &Device::Cpu).unwrap()),
                Some(Tensor::new(&gb[i..i + 1], &Device::Cpu).unwrap()),
            ];
            opt.step(&grads, 4e-4).unwrap();
        }
        let got_a = a.as_tensor().to_vec1::<f32>().unwrap();
        let want_a0 = adamw_reference(1.0, &ga.map(|g| g[0] as f64), 4e-4, c);
        let want_a1 = adamw_reference(-2.0, &ga.map(|g| g[1] as f64), 4e-4, c);
        let want_b = adamw_reference(0.5, &gb.map(|g| g as f64), 4e-5, c);
        assert!(
            (got_a[0] as f64 - want_a0).abs() < 1e-7,
            "{} vs {want_a0}",
            got_a[0]
        );
        assert!(
            (got_a[1] as f64 - want_a1).abs() < 1e-7,
            "{} vs {want_a1}",
            got_a[1]
        );
        let got_b = b.as_tensor().to_vec1::<f32>().unwrap()[0] as f64;
        assert!((got_b - want_b).abs() < 1e-7, "{got_b} vs {want_b}");
        // The first Adam step moves each element by about lr against its gradient's sign.
        assert!(want_a0 < 1.0 && want_a1 < -2.0 + 3.0 * 4e-4);
    }

    #[test]
    fn missing_gradient_skips_parameter_and_state() {
        let a = var(&[1.0]);
        let mut opt = AdamW::new(
            vec![TrainableParam {
                name: "a".into(),
                var: a.clone(),
                lr_multiplier: 1.0,
            }],
            AdamWConfig::default(),
        )
        .unwrap();
        opt.step(&[None], 1e-3).unwrap();
        assert_eq!(a.as_tensor().to_vec1::<f32>().unwrap(), [1.0]);
        assert_eq!(opt.steps()["a"], 0);
        assert!(opt.step(&[], 1e-3).is_err());
    }

    #[test]
    fn state_round_trips_and_continues_identically() {
        let dir = tempfile::tempdir().unwrap();
        let make = |v: &Var| {
            AdamW::new(
                vec![TrainableParam {
                    name: "w".into(),
                    var: v.clone(),
                    lr_multiplier: 1.0,
                }],
                AdamWConfig::default(),
            )
            .unwrap()
        };
        let grad = |i: usize| {
            vec![Some(
                Tensor::new(&[0.1f32 * i as f32 - 0.2, 0.3], &Device::Cpu).unwrap(),
            )]
        };
        let straight = var(&[0.2, 0.4]);
        let mut opt = make(&straight);
        for i in 0..4 {
            opt.step(&grad(i), 1e-2).unwrap();
        }
        let first = var(&[0.2, 0.4]);
        let mut opt1 = make(&first);
        for i in 0..2 {
            opt1.step(&grad(i), 1e-2).unwrap();
        }
        let path = dir.path().join("optim.safetensors");
        opt1.save(&path).unwrap();
        let resumed = Var::from_tensor(&first.as_tensor().copy().unwrap()).unwrap();
        // The state handed out is a snapshot: later in-place steps do not change it.
        let snapshot = opt1.state_tensors().unwrap().remove("exp_avg.w").unwrap();
        let before = snapshot.to_vec1::<f32>().unwrap();
        let mut continued = make(&Var::from_tensor(&first.as_tensor().copy().unwrap()).unwrap());
        continued.load(&path).unwrap();
        continued.step(&grad(7), 1e-2).unwrap();
        opt1.step(&grad(7), 1e-2).unwrap();
        assert_eq!(snapshot.to_vec1::<f32>().unwrap(), before);
        let after = opt1.state_tensors().unwrap()["exp_avg.w"]
            .to_vec1::<f32>()
            .unwrap();
        assert_ne!(after, before);
        // Loading copies the file's tensors: two optimisers loaded from one file step independently.
        assert_eq!(
            continued.state_tensors().unwrap()["exp_avg.w"]
                .to_vec1::<f32>()
                .unwrap(),
            after
        );
        let mut opt2 = make(&resumed);
        opt2.load(&path).unwrap();
        assert_eq!(opt2.steps()["w"], 2);
        for i in 2..4 {
            opt2.step(&grad(i), 1e-2).unwrap();
        }
        assert_eq!(
            resumed.as_tensor().to_vec1::<f32>().unwrap(),
            straight.as_tensor().to_vec1::<f32>().unwrap()
        );

        let other = AdamW::new(
            vec![TrainableParam {
                name: "other".into(),
                var: var(&[0.0, 0.0]),
                lr_multiplier: 1.0,
            }],
            AdamWConfig::default(),
        );
        let err = other.unwrap().load(&path).unwrap_err().to_string();
        assert!(
            err.contains("missing [other]") && err.contains("unexpected [w]"),
            "{err}"
        );
    }

    /// Scaling inside the update gives the bits of clipping first, on the fused (f32 CPU) and the composed
    /// (f64) path; a coefficient of 1 leaves the gradients alone.
    #[test]
    fn grad_scale_in_the_step_equals_clipping_first() {
        for dtype in [DType::F32, DType::F64] {
            let values = [0.7f32, -1.3, 2.9, 1e-3, -0.0, 4.5];
            let g = [0.5f32, -7.0, 3.25, 1e-4, 2.0, -0.125];
            let run = |fold: bool, max_norm: f64| {
                let p = Var::from_tensor(
                    &Tensor::new(&values, &Device::Cpu)
                        .unwrap()
                        .to_dtype(dtype)
                        .unwrap(),
                )
                .unwrap();
                let mut opt = AdamW::new(
                    vec![TrainableParam {
                        name: "p".into(),
                        var: p.clone(),
                        lr_multiplier: 1.0,
                    }],
                    AdamWConfig::default(),
                )
                .unwrap();
                for step in 0..3 {
                    let g = Tensor::new(&g, &Device::Cpu)
                        .unwrap()
                        .affine(1.0 + step as f64, 0.0)
                        .unwrap()
                        .to_dtype(dtype)
                        .unwrap();
                    let mut grads = vec![Some(g)];
                    if fold {
                        let (_, coef) = clip_coefficient(&grads, max_norm).unwrap();
                        opt.step_with_grad_scale(&grads, 1e-2, coef).unwrap();
                    } else {
                        clip_grad_norm(&mut grads, max_norm).unwrap();
                        opt.step(&grads, 1e-2).unwrap();
                    }
                }
                p.as_tensor()
                    .to_dtype(DType::F64)
                    .unwrap()
                    .to_vec1::<f64>()
                    .unwrap()
                    .into_iter()
                    .map(f64::to_bits)
                    .collect::<Vec<_>>()
            };
            for max_norm in [0.1, 1e9] {
                assert_eq!(
                    run(true, max_norm),
                    run(false, max_norm),
                    "{dtype:?} {max_norm}"
                );
            }
            assert_ne!(run(true, 0.1), run(true, 1e9));
        }
    }

    /// The in-place Σg² equals candle's `sqr().sum_all()` bit for bit, on lengths around the 32-lane blocks
    /// and on values of mixed magnitude (where the order of additions shows).
    #[test]
    fn total_norm_matches_candle_bit_for_bit() {
        let mut next = mixed_magnitudes(99, 9);
        let grads: Vec<Option<Tensor>> = [0usize, 1, 31, 32, 33, 95, 1000, 40_000]
            .into_iter()
            .map(|n| {
                let v: Vec<f32> = (0..n).map(|_| next()).collect();
                Some(Tensor::from_vec(v, n, &Device::Cpu).unwrap())
            })
            .chain([None])
            .collect();
        let composed = |gs: &[Option<Tensor>]| -> f64 {
            let squares: Vec<Tensor> = gs
                .iter()
                .flatten()
                .map(|g| g.sqr().unwrap().sum_all().unwrap())
                .collect();
            if squares.is_empty() {
                return 0.0;
            }
            let sum = Tensor::stack(&squares, 0)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            (sum as f64).sqrt()
        };
        for g in &grads {
            let one = std::slice::from_ref(g);
            assert_eq!(
                total_norm(one).unwrap().to_bits(),
                composed(one).to_bits(),
                "{:?}",
                g.as_ref().map(|g| g.dims().to_vec())
            );
        }
        assert_eq!(
            total_norm(&grads).unwrap().to_bits(),
            composed(&grads).to_bits()
        );
        // A strided (non-contiguous) gradient is read through a copy and gives the same norm.
        let m = Tensor::from_vec(
            (0..600).map(|_| next()).collect::<Vec<_>>(),
            (20, 30),
            &Device::Cpu,
        )
        .unwrap()
        .t()
        .unwrap();
        let strided = [Some(m.clone())];
        assert_eq!(
            total_norm(&strided).unwrap().to_bits(),
            composed(&[Some(m.contiguous().unwrap())]).to_bits()
        );
    }

    #[test]
    fn clipping_follows_torch() {
        // Norm of (3, 4) and (12,) is 13.
        let mut grads = vec![
            Some(Tensor::new(&[3.0f32, 4.0], &Device::Cpu).unwrap()),
            None,
            Some(Tensor::new(&[12.0f32], &Device::Cpu).unwrap()),
        ];
        let total = clip_grad_norm(&mut grads, 0.1).unwrap();
        assert!((total - 13.0).abs() < 1e-5);
        let coef = 0.1 / (13.0 + 1e-6);
        let g0 = grads[0].as_ref().unwrap().to_vec1::<f32>().unwrap();
        assert!(
            (g0[0] as f64 - 3.0 * coef).abs() < 1e-8 && (g0[1] as f64 - 4.0 * coef).abs() < 1e-8
        );
        assert!((total_norm(&grads).unwrap() - 0.1).abs() < 1e-6);
        // Below the limit nothing changes.
        let mut small = vec![Some(Tensor::new(&[0.01f32], &Device::Cpu).unwrap())];
        clip_grad_norm(&mut small, 0.1).unwrap();
        assert_eq!(small[0].as_ref().unwrap().to_vec1::<f32>().unwrap(), [0.01]);
        // A non-finite norm is reported, not hidden.
        let mut bad = vec![Some(Tensor::new(&[f32::NAN], &Device::Cpu).unwrap())];
        assert!(clip_grad_norm(&mut bad, 0.1).unwrap().is_nan());
    }

    #[test]
    fn step_decay_drops_once() {
        let s = StepDecay {
            base_lr: 4e-4,
            drop_epoch: 240,
            gamma: 0.1,
        };
        assert_eq!(s.lr(0), 4e-4);
        assert_eq!(s.lr(239), 4e-4);
        assert!((s.lr(240) - 4e-5).abs() < 1e-18);
        assert!((s.lr(299) - 4e-5).abs() < 1e-18);
    }
}
