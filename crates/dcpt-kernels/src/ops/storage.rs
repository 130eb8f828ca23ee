//! What every op shares: reading the f32 values of a CPU tensor, making one, and the small rules the
//! wrappers apply (does a gradient flow, how rows split over threads).

use candle_core::{CpuStorage, Device, Layout, Result, Shape, Storage, Tensor};

use crate::cpu::amx::AmxError;

/// Whether any of these tensors tracks a gradient, so that an op on them must be differentiable.
pub fn gradient_flows(ts: &[&Tensor]) -> bool {
    ts.iter().any(|t| t.track_op())
}

/// The f32 values of an op input in its layout's contiguous range.
pub(crate) fn slice<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("fused op called on a non-contiguous tensor"),
    }
}

/// Runs `f` on the contiguous f32 values of a CPU tensor.
pub fn with<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let t = t.contiguous()?;
    let (s, l) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*s else {
        candle_core::bail!(
            "fused op called on a non-CPU tensor (build the model with `Kernels::Candle`)"
        )
    };
    Ok(f(slice(cpu, l)?))
}

/// The f32 values of a small CPU tensor (a gate logit, a slope), copied out.
pub fn values(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

/// The shape of a linear layer's output: the input's shape with its last dimension (the features) set to `n`.
pub(crate) fn with_features(input: &Shape, n: usize) -> Shape {
    let mut dims = input.dims().to_vec();
    *dims.last_mut().expect("rank checked by the wrapper") = n;
    Shape::from(dims)
}

pub(crate) fn tensor(v: Vec<f32>, shape: impl Into<Shape>) -> Result<Tensor> {
    Tensor::from_vec(v, shape.into(), &Device::Cpu)
}

/// Splits `rows` rows into one contiguous range per thread (at least `min_rows` each).
pub(crate) fn rows_per_task(rows: usize, min_rows: usize) -> usize {
    rows.div_ceil(crate::cpu::threads()).max(min_rows).max(1)
}

/// The logistic sigmoid.
pub fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + (-v).exp())
}

/// An AMX backend error as a candle error.
pub(crate) fn amx_err(e: AmxError) -> candle_core::Error {
    candle_core::Error::wrap(e)
}
