//! The fused operations: one candle custom op per operation (linear, LayerNorm, attention, convolution,
//! BatchNorm+ReLU, GELU, PReLU, residual add, the GFA prompt mix and injection), built on the slice routines
//! of [`crate::cpu`]. Candle records an op's backward only when one of its inputs tracks a gradient, so the
//! same op serves inference and training: `cpu_fwd` is the fast kernel, `bwd` the hand-written gradient, and
//! a parameter that tracks no gradient (a frozen tensor) gets none computed.
//!
//! Inference-only epilogues — the GELU, PReLU, residual add and folded BatchNorm that an op applies to its
//! output while it is hot — have no backward. The wrappers here use them only when no input tracks a
//! gradient ([`gradient_flows`]) and otherwise run the op plain followed by the differentiable op.
//!
//! Which implementation a model runs is [`Kernels`], chosen once when the model is built; each layer branches
//! on it in one place, beside its composed candle form (the reference, and what non-CPU devices run).

mod attention;
mod conv;
mod elementwise;
mod gfa;
mod linear;
mod mixed;
mod mlp;
mod norm;

pub use attention::{attention, attention_with};
pub use conv::{conv2d, conv2d_bn_relu, conv2d_prelu, BatchNormInput};
pub use elementwise::{gelu, prelu, residual_add};
pub use gfa::{inject_prompt, mix_prompts};
pub use linear::{
    linear, linear_residual, pointwise_tokens, LinearWeight, PackedWeight, TokenSide,
};
pub use mlp::{packed_mlp_residual, packed_norm_linear, Norm};
pub use norm::{batch_norm_relu, channel_stats, layer_norm, ChannelStats};

use candle_core::{CpuStorage, Device, Layout, Result, Shape, Storage, Tensor};

/// Which implementation of the model's operations runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kernels {
    /// This crate's fused CPU ops ([`crate::fused`]): one pass per operation, hand-written backward.
    Fused,
    /// candle's composed ops: the reference implementation, and the one that runs on CUDA.
    Candle,
}

impl Kernels {
    /// Fused on the CPU, candle's ops elsewhere.
    pub fn default_for(device: &Device) -> Self {
        if device.is_cpu() {
            Kernels::Fused
        } else {
            Kernels::Candle
        }
    }

    /// The fused ops are CPU kernels: refuse them for another device before a model is built.
    pub fn check_device(self, device: &Device) -> Result<()> {
        if self == Kernels::Fused && !device.is_cpu() {
            candle_core::bail!(
                "the fused kernels run on the CPU only; use `--kernels candle` on {device:?}"
            )
        }
        Ok(())
    }

    pub fn name(self) -> &'static str {
        match self {
            Kernels::Fused => "fused",
            Kernels::Candle => "candle",
        }
    }
}

impl std::fmt::Display for Kernels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Kernels {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "fused" => Ok(Kernels::Fused),
            "candle" => Ok(Kernels::Candle),
            other => Err(format!(
                "unknown kernels `{other}`: expected fused or candle"
            )),
        }
    }
}

/// The number format of the model's GEMMs on the fused kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32 throughout (the parity path).
    Fp32,
    /// bf16 GEMM inputs with f32 accumulation on AMX tiles, f32 epilogues (bias, GELU, residual, softmax,
    /// PReLU, folded BatchNorm + ReLU), for the block linears, attention, the DCP blocks' and the corner head's
    /// convolutions (`cpu::nhwc`) at inference. Frozen weights are converted and packed once, when the model is
    /// built. Where a gradient flows (training), the block linears and attention run as differentiable bf16 ops
    /// ([`mixed`]: forward, dX, dW and attention's backward on AMX; weights that train packed from their f32
    /// masters in every call): mixed-precision training; the other layers then run in f32.
    Bf16,
}

/// `--precision fp32|bf16|auto` as asked, before it meets the machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PrecisionRequest {
    Fp32,
    Bf16,
    /// bf16 where this CPU and process can run AMX and the fused kernels are used, fp32 otherwise.
    Auto,
}

impl std::str::FromStr for PrecisionRequest {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "fp32" => Ok(PrecisionRequest::Fp32),
            "bf16" => Ok(PrecisionRequest::Bf16),
            "auto" => Ok(PrecisionRequest::Auto),
            other => Err(format!(
                "unknown precision `{other}`: expected fp32, bf16 or auto"
            )),
        }
    }
}

impl PrecisionRequest {
    /// The precision to build with. `amx` is whether AMX can run here ([`crate::cpu::amx::available`], or
    /// `Err(reason)`); passed in so that the choice on a CPU without AMX is testable on one with it.
    pub fn resolve(
        self,
        kernels: Kernels,
        amx: std::result::Result<(), &str>,
    ) -> Result<Precision> {
        match (self, kernels, amx) {
            (PrecisionRequest::Fp32, _, _) => Ok(Precision::Fp32),
            (PrecisionRequest::Auto, Kernels::Fused, Ok(())) => Ok(Precision::Bf16),
            (PrecisionRequest::Auto, _, _) => Ok(Precision::Fp32),
            (PrecisionRequest::Bf16, Kernels::Candle, _) => candle_core::bail!(
                "--precision bf16 runs on the fused kernels' AMX backend; it cannot be combined with --kernels candle"
            ),
            (PrecisionRequest::Bf16, Kernels::Fused, Err(reason)) => {
                candle_core::bail!("--precision bf16 needs AMX, which cannot run here: {reason}")
            }
            (PrecisionRequest::Bf16, Kernels::Fused, Ok(())) => Ok(Precision::Bf16),
        }
    }

    /// [`Self::resolve`] on this machine.
    pub fn resolve_here(self, kernels: Kernels) -> Result<Precision> {
        let amx = match crate::cpu::amx::unavailable_reason() {
            None => Ok(()),
            Some(reason) => Err(reason),
        };
        self.resolve(kernels, amx)
    }
}

impl Precision {
    pub fn name(self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Bf16 => "bf16",
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How the model's layers compute: the implementation and, on the fused one, the GEMMs' number format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ModelOptions {
    pub kernels: Kernels,
    pub precision: Precision,
}

impl From<Kernels> for ModelOptions {
    /// `kernels` in f32.
    fn from(kernels: Kernels) -> Self {
        Self::fp32(kernels)
    }
}

impl From<Precision> for PrecisionRequest {
    /// The request that resolves to `precision` where it can run (and fails where bf16 cannot).
    fn from(precision: Precision) -> Self {
        match precision {
            Precision::Fp32 => PrecisionRequest::Fp32,
            Precision::Bf16 => PrecisionRequest::Bf16,
        }
    }
}

impl ModelOptions {
    /// `kernels` in f32.
    pub fn fp32(kernels: Kernels) -> Self {
        Self {
            kernels,
            precision: Precision::Fp32,
        }
    }

    pub fn check_device(self, device: &Device) -> Result<()> {
        self.kernels.check_device(device)?;
        if self.precision == Precision::Bf16 && self.kernels != Kernels::Fused {
            candle_core::bail!("bf16 precision needs the fused kernels")
        }
        Ok(())
    }
}

/// Whether any of these tensors tracks a gradient, so that an op on them must be differentiable.
pub fn gradient_flows(ts: &[&Tensor]) -> bool {
    ts.iter().any(|t| t.track_op())
}

/// What happens to each output element of a linear layer or convolution after its bias.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Activation {
    None,
    /// Exact (erf) GELU, as PyTorch's `nn.GELU()`.
    Gelu,
    Relu,
    /// PReLU with one shared slope.
    PRelu(f32),
}

impl Activation {
    /// In place, on a CPU buffer (the fused ops' epilogue).
    pub(crate) fn apply(self, xs: &mut [f32]) {
        use rayon::prelude::*;
        let apply = |c: &mut [f32]| match self {
            Activation::None => {}
            Activation::Gelu => crate::cpu::simd::gelu(c),
            Activation::PRelu(a) => c
                .iter_mut()
                .for_each(|x| *x = if *x < 0.0 { a * *x } else { *x }),
            Activation::Relu => c.iter_mut().for_each(|x| *x = x.max(0.0)),
        };
        if self == Activation::None {
            return;
        }
        // Below ~32k elements waking the pool costs more than the pass itself (the DCP maps are 16k).
        let chunk = xs.len().div_ceil(crate::cpu::threads()).max(1 << 15);
        xs.par_chunks_mut(chunk).for_each(apply);
    }

    /// On a tensor with candle's differentiable ops (the composed path).
    pub fn apply_composed(self, ys: Tensor) -> Result<Tensor> {
        match self {
            Activation::None => Ok(ys),
            Activation::Gelu => ys.gelu_erf(),
            Activation::Relu => ys.relu(),
            Activation::PRelu(a) => {
                let negative = (ys.neg()?.relu()? * a as f64)?;
                ys.relu()? - negative
            }
        }
    }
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
pub(crate) fn with<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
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
pub(crate) fn values(t: &Tensor) -> Result<Vec<f32>> {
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
pub(crate) fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + (-v).exp())
}
