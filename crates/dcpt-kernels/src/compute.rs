//! Where and how the model computes — the device, the implementation of its operations and the number
//! format of its matrix products — resolved once, from what the caller asked for and what this machine can
//! run. A program that embeds the crates builds a [`Compute`] with [`Compute::resolve`] and passes it to the
//! model; nothing below it asks the machine again.

use candle_core::{Device, Result};

use crate::cpu::detect::{Backend, Bf16Unit};

/// `f()` run from where `device`'s work is best started: on the CPU, a worker of the thread pool with the
/// other workers kept awake ([`crate::cpu::on_pool`]: each parallel operation inside then splits its work with
/// the calling worker at once, instead of waking the pool from outside and waiting); elsewhere in place (a
/// CUDA stream is fed from the caller's thread). The model's forwards run this way, and `dcpt train` runs each
/// pass (forward, loss, backward) and optimiser step so.
pub fn run_on_device<R: Send>(device: &Device, f: impl FnOnce() -> R + Send) -> R {
    if device.is_cpu() {
        crate::cpu::on_pool(f)
    } else {
        f()
    }
}

/// Which implementation of the model's operations runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kernels {
    /// This crate's fused CPU ops ([`crate::ops`]): one pass per operation, hand-written backward.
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
    /// bf16 GEMM inputs with f32 accumulation on the process's bf16 unit (AMX tiles, or the AVX-512 BF16 dot
    /// products: [`crate::cpu::detect::bf16_unit`]), f32 epilogues (bias, GELU, residual, softmax, PReLU,
    /// folded BatchNorm + ReLU), for the block linears, attention, the DCP blocks' and the corner head's
    /// convolutions (`cpu::nhwc`) at inference. Frozen weights are converted and packed once, when the model is
    /// built. Where a gradient flows (training), the block linears and attention run as differentiable bf16 ops
    /// ([`crate::ops::linear`], [`crate::ops::attention`]: forward, dX, dW and attention's backward in bf16;
    /// weights that train packed from their f32 masters in every call): mixed-precision training; the other
    /// layers then run in f32.
    Bf16,
    /// Inference only: the ViT blocks' linear layers (qkv, attention projection, fc1, fc2: 54 of the paper
    /// model's 62 GFLOP) as int8 GEMMs with int32 accumulation ([`crate::cpu::int8`]): weights per output
    /// channel, symmetric, quantised and packed once when the model is frozen; activations per token, at
    /// run time; scales, bias, GELU and residual in f32. Everything else (patch embedding, attention's
    /// softmax(q·kᵀ)·v, LayerNorm, DCP blocks, corner head) runs in f32 as in [`Precision::Fp32`], except
    /// that fc1's GELU and attention's exp use fused multiply-adds (a few units in the last place of f32,
    /// far below the int8 codes' rounding; `simd::gelu_fma_at`, `ops::attention_with`). Needs AVX2.
    Int8,
    /// Inference only: the ViT blocks' linear layers in int8 as in [`Precision::Int8`]; attention's q·kᵀ and
    /// p·v, the patch embedding and the corner head's convolutions on the bf16 unit as in [`Precision::Bf16`];
    /// the DCP blocks ([`Self::dcp_backend`]), LayerNorm, softmax, gates and epilogues in f32. On a CPU with
    /// the AVX-512 BF16 dot products the int8 GEMMs are faster than the bf16 ones, and those other products
    /// faster in bf16 than in f32. Needs AVX2 and a bf16 unit.
    #[serde(rename = "int8-bf16")]
    Int8Bf16,
}

/// `--precision fp32|bf16|int8|int8-bf16|auto` as asked, before it meets the machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PrecisionRequest {
    Fp32,
    Bf16,
    Int8,
    Int8Bf16,
    /// The fastest format this machine runs on the fused kernels, among those whose cost in accuracy is
    /// measured and bounded (README): bf16 where AMX runs; for inference, int8-bf16 where the bf16 unit is the
    /// AVX-512 BF16 dot products (AMD EPYC Zen 5: faster than int8 and than bf16) and int8 on other CPUs with
    /// AVX2 (the effect of each on the tracker's success is within ±1 point, `scripts/precision_shift.py`);
    /// for training, bf16 also on the dot products (Zen 5: a step 1.36–1.39× faster than fp32); fp32
    /// otherwise, on candle's kernels, and for training on CPUs with neither bf16 unit.
    Auto,
}

impl std::str::FromStr for PrecisionRequest {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "fp32" => Ok(PrecisionRequest::Fp32),
            "bf16" => Ok(PrecisionRequest::Bf16),
            "int8" => Ok(PrecisionRequest::Int8),
            "int8-bf16" => Ok(PrecisionRequest::Int8Bf16),
            "auto" => Ok(PrecisionRequest::Auto),
            other => Err(format!(
                "unknown precision `{other}`: expected fp32, bf16, int8, int8-bf16 or auto"
            )),
        }
    }
}

/// What a model is resolved for: `auto` picks int8 only where nothing trains (its GEMMs have no backward).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Workload {
    /// Tracking, evaluation, profiling, export: frozen weights.
    Inference,
    /// A training run, or its resumption.
    Training,
}

/// What this machine and process let the fused kernels run, as [`PrecisionRequest::resolve`] reads it;
/// a value rather than a query, so that the choice on every kind of CPU is testable on any one of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Machine<'a> {
    /// What runs the bf16 GEMMs ([`crate::cpu::detect::bf16_unit`]), or why nothing can.
    pub bf16: std::result::Result<Bf16Unit, &'a str>,
    /// The instruction-set tier of dcpt's own routines ([`crate::cpu::detect::isa`], after `DCPT_CPU`).
    pub tier: crate::cpu::detect::Isa,
}

impl Machine<'static> {
    /// This machine and process (the `DCPT_CPU` cap and `DCPT_NO_AMX` included).
    pub fn here() -> Self {
        Self {
            bf16: crate::cpu::detect::bf16_unit(),
            tier: crate::cpu::detect::isa(),
        }
    }
}

impl PrecisionRequest {
    /// The precision to build with, for `workload` on `kernels` on `machine`. An explicit format that cannot
    /// run there is an error that says why; `auto` never is.
    pub fn resolve(
        self,
        workload: Workload,
        kernels: Kernels,
        machine: Machine<'_>,
    ) -> std::result::Result<Precision, ComputeError> {
        use crate::cpu::detect::Isa;
        match (self, kernels) {
            (PrecisionRequest::Fp32, _) => Ok(Precision::Fp32),
            (PrecisionRequest::Auto, Kernels::Fused) if machine.bf16 == Ok(Bf16Unit::AmxTiles) => {
                Ok(Precision::Bf16)
            }
            (PrecisionRequest::Auto, Kernels::Fused)
                if workload == Workload::Training && machine.bf16.is_ok() =>
            {
                Ok(Precision::Bf16)
            }
            (PrecisionRequest::Auto, Kernels::Fused)
                if workload == Workload::Inference
                    && machine.bf16 == Ok(Bf16Unit::Avx512Bf16)
                    && machine.tier >= Isa::Avx2 =>
            {
                Ok(Precision::Int8Bf16)
            }
            (PrecisionRequest::Auto, Kernels::Fused)
                if workload == Workload::Inference && machine.tier >= Isa::Avx2 =>
            {
                Ok(Precision::Int8)
            }
            (PrecisionRequest::Auto, _) => Ok(Precision::Fp32),
            (PrecisionRequest::Bf16, Kernels::Candle) => Err(ComputeError(
                "--precision bf16 runs on the fused kernels' bf16 backend (AMX or AVX-512 BF16); it cannot be combined with --kernels candle"
                    .into(),
            )),
            (PrecisionRequest::Bf16, Kernels::Fused) => match machine.bf16 {
                Ok(_) => Ok(Precision::Bf16),
                Err(reason) => Err(ComputeError(format!(
                    "--precision bf16 needs AMX or AVX512_BF16, neither of which can run here: {reason}"
                ))),
            },
            (PrecisionRequest::Int8, _) => Self::resolve_int8(kernels, machine.tier),
            (PrecisionRequest::Int8Bf16, _) => {
                Self::check_int8_gemm("int8-bf16", kernels, machine.tier)?;
                match machine.bf16 {
                    Ok(_) => Ok(Precision::Int8Bf16),
                    Err(reason) => Err(ComputeError(format!(
                        "--precision int8-bf16 runs its layers other than the int8 linears on AMX or AVX512_BF16, neither of which can run here: {reason}; --precision int8 keeps them in f32"
                    ))),
                }
            }
        }
    }

    /// [`Self::resolve`] on this machine and process ([`Machine::here`]).
    pub fn resolve_here(
        self,
        workload: Workload,
        kernels: Kernels,
    ) -> std::result::Result<Precision, ComputeError> {
        self.resolve(workload, kernels, Machine::here())
    }

    /// `--precision int8` on `kernels` at the instruction-set tier `tier`: the int8 GEMM is a fused CPU
    /// kernel with an AVX2 form and none below it (a scalar int8 GEMM would be slower than the f32 path).
    /// Passed the tier so that the refusal is testable on any machine.
    pub fn resolve_int8(
        kernels: Kernels,
        tier: crate::cpu::detect::Isa,
    ) -> std::result::Result<Precision, ComputeError> {
        Self::check_int8_gemm("int8", kernels, tier).map(|()| Precision::Int8)
    }

    /// Whether the int8 GEMM of `--precision {flag}` (int8 or int8-bf16) runs on `kernels` at `tier`; the
    /// refusal names the flag.
    fn check_int8_gemm(
        flag: &str,
        kernels: Kernels,
        tier: crate::cpu::detect::Isa,
    ) -> std::result::Result<(), ComputeError> {
        use crate::cpu::detect::{cpu_isa, Isa, CPU_CAP_ENV};
        if kernels != Kernels::Fused {
            return Err(ComputeError(format!(
                "--precision {flag} runs on the fused CPU kernels' int8 GEMM; it cannot be combined with --kernels candle (or a CUDA device)"
            )));
        }
        if tier < Isa::Avx2 {
            let why = if cpu_isa() >= Isa::Avx2 {
                format!("{CPU_CAP_ENV} caps this process at the {tier} tier")
            } else {
                "this CPU has no AVX2 with FMA".to_string()
            };
            return Err(ComputeError(format!(
                "--precision {flag} needs AVX2 (its GEMM uses vpmaddubsw), which cannot run here: {why}"
            )));
        }
        Ok(())
    }
}

/// A compute request that this machine or build cannot run, with the reason: our own error, so a refusal is one
/// plain message (a candle error carries a backtrace when `RUST_BACKTRACE` is set).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct ComputeError(pub String);

impl From<candle_core::Error> for ComputeError {
    /// The candle error's message without its backtrace.
    fn from(e: candle_core::Error) -> Self {
        match e {
            candle_core::Error::WithBacktrace { inner, .. } => Self(inner.to_string()),
            other => Self(other.to_string()),
        }
    }
}

impl Precision {
    /// The engine that runs the GEMMs in this precision: bf16 on the bf16 unit, f32 on the fp32 GEMMs.
    /// In int8 the layers that are not int8 (everything but the ViT blocks' linears) run in f32, so their
    /// backend is f32, and in int8-bf16 on the bf16 unit; the int8 linears take their weights from the
    /// freeze step, not from a backend.
    /// The one mapping from the resolved choice to the kernels; a precision that names bf16 has been checked
    /// against the machine by [`PrecisionRequest::resolve`].
    pub fn backend(self) -> Backend {
        match self {
            Precision::Fp32 => Backend::Fp32,
            Precision::Bf16 => Backend::Bf16,
            Precision::Int8 => Backend::Fp32,
            Precision::Int8Bf16 => Backend::Bf16,
        }
    }

    /// The engine of the DCP blocks' convolutions: [`Self::backend`], except in int8-bf16, where they stay
    /// f32. Measured on the AMD EPYC Zen 5 (`forward -- --breakdown-only`, three alternations): the twelve
    /// blocks take 5.5–5.6 ms in f32 against 6.6–7.3 ms on the AVX-512 BF16 dot products, whose 32 × 32
    /// blocks fit the 32- and 64-channel maps poorly, while attention and the head run 1.4× and 1.9× faster
    /// in bf16. (bf16 itself keeps them in bf16: that precision is one format throughout, as gated.)
    pub fn dcp_backend(self) -> Backend {
        match self {
            Precision::Int8Bf16 => Backend::Fp32,
            other => other.backend(),
        }
    }

    /// Whether the ViT blocks' linear layers are int8 GEMMs (inference only: they have no backward).
    pub fn int8_linears(self) -> bool {
        matches!(self, Precision::Int8 | Precision::Int8Bf16)
    }

    /// What runs this precision's products on the fused kernels in this process, for logs and benches: the
    /// bf16 unit and the SIMD tier (`avx512-bf16 at the avx512 tier`), which set its speed.
    pub fn runs_on(self) -> String {
        let tier = crate::cpu::detect::isa();
        match (self, crate::cpu::detect::bf16_unit()) {
            (Precision::Bf16, Ok(unit)) => format!("{} at the {tier} tier", unit.name()),
            (Precision::Int8Bf16, Ok(unit)) => {
                format!("the {tier} tier, its bf16 layers on {}", unit.name())
            }
            _ => format!("the {tier} tier"),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Bf16 => "bf16",
            Precision::Int8 => "int8",
            Precision::Int8Bf16 => "int8-bf16",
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
            Precision::Int8 => PrecisionRequest::Int8,
            Precision::Int8Bf16 => PrecisionRequest::Int8Bf16,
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

    /// The engine the packed GEMMs of these options run on.
    pub fn backend(self) -> Backend {
        self.precision.backend()
    }

    pub fn check_device(self, device: &Device) -> Result<()> {
        self.kernels.check_device(device)?;
        if self.precision != Precision::Fp32 && self.kernels != Kernels::Fused {
            candle_core::bail!("{} precision needs the fused kernels", self.precision)
        }
        Ok(())
    }
}

/// What the caller asked for, before it meets the machine (`--device`, `--kernels`, `--precision`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ComputeRequest {
    /// `cpu`, `cuda` or `cuda:N`.
    pub device: String,
    /// `None`: fused on the CPU, candle's ops elsewhere.
    pub kernels: Option<Kernels>,
    pub precision: PrecisionRequest,
}

impl Default for ComputeRequest {
    /// The CPU, its default kernels, `auto` precision.
    fn default() -> Self {
        Self {
            device: "cpu".into(),
            kernels: None,
            precision: PrecisionRequest::Auto,
        }
    }
}

/// The resolved choice: the device, and the kernels and precision the model is built with.
#[derive(Debug, Clone)]
pub struct Compute {
    pub device: Device,
    pub kernels: Kernels,
    pub precision: Precision,
}

impl Compute {
    /// Resolves `request` on this machine for inference (a training run resolves its precision with
    /// [`Workload::Training`]): the device must exist in this build, the fused kernels run on the CPU only, and
    /// `auto` precision is bf16 where AMX runs the fused kernels, int8-bf16 on the AVX-512 BF16 dot products,
    /// int8 where the CPU has AVX2, fp32 otherwise ([`PrecisionRequest::Auto`]). An impossible request is an
    /// error that says why.
    pub fn resolve(request: &ComputeRequest) -> std::result::Result<Self, ComputeError> {
        crate::cpu::detect::check_cpu_cap().map_err(ComputeError)?;
        let device = parse_device(&request.device)?;
        let kernels = request
            .kernels
            .unwrap_or_else(|| Kernels::default_for(&device));
        kernels.check_device(&device)?;
        let precision = request
            .precision
            .resolve_here(Workload::Inference, kernels)?;
        Ok(Self {
            device,
            kernels,
            precision,
        })
    }

    /// The parity path: the CPU, the fused kernels, f32.
    pub fn cpu_fp32() -> Self {
        Self {
            device: Device::Cpu,
            kernels: Kernels::Fused,
            precision: Precision::Fp32,
        }
    }

    /// How the model's layers compute (the part a layer is built with).
    pub fn options(&self) -> ModelOptions {
        ModelOptions {
            kernels: self.kernels,
            precision: self.precision,
        }
    }

    /// `cpu, fused kernels, bf16`: for messages and result manifests.
    pub fn describe(&self) -> String {
        let device = if self.device.is_cpu() {
            "cpu".to_string()
        } else {
            format!("{:?}", self.device.location())
        };
        format!(
            "{device}, {} kernels, {}",
            self.kernels.name(),
            self.precision.name()
        )
    }
}

/// The device named by `spec`: `cpu`, `cuda` or `cuda:N`. CUDA in a build without it is an error that says
/// how to rebuild.
pub fn parse_device(spec: &str) -> Result<Device> {
    let spec = spec.trim();
    if spec == "cpu" {
        return Ok(Device::Cpu);
    }
    let bad =
        || candle_core::Error::Msg(format!("bad device `{spec}`: expected cpu, cuda or cuda:N"));
    let ordinal = match spec.strip_prefix("cuda") {
        Some("") => 0,
        Some(rest) => rest
            .strip_prefix(':')
            .and_then(|n| n.parse().ok())
            .ok_or_else(bad)?,
        None => return Err(bad()),
    };
    if !candle_core::utils::cuda_is_available() {
        candle_core::bail!(
            "device `{spec}` asked for, but this binary was built without CUDA: rebuild with `--features cuda`"
        );
    }
    Device::new_cuda(ordinal)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_parse_or_say_why_not() {
        assert!(parse_device(" cpu ").unwrap().is_cpu());
        let e = parse_device("gpu").unwrap_err().to_string();
        assert!(e.contains("expected cpu, cuda or cuda:N"), "{e}");
        let e = parse_device("cuda:x").unwrap_err().to_string();
        assert!(e.contains("bad device `cuda:x`"), "{e}");
        if !candle_core::utils::cuda_is_available() {
            let e = parse_device("cuda:1").unwrap_err().to_string();
            assert!(e.contains("--features cuda"), "{e}");
        }
    }

    #[test]
    fn the_cpu_resolves_to_fused_and_fp32_is_kept() {
        let c = Compute::resolve(&ComputeRequest {
            precision: PrecisionRequest::Fp32,
            ..Default::default()
        })
        .unwrap();
        assert_eq!((c.kernels, c.precision), (Kernels::Fused, Precision::Fp32));
        assert_eq!(c.describe(), "cpu, fused kernels, fp32");
        let c = Compute::resolve(&ComputeRequest {
            kernels: Some(Kernels::Candle),
            ..Default::default()
        })
        .unwrap();
        // auto on candle's kernels is fp32 whatever the CPU.
        assert_eq!((c.kernels, c.precision), (Kernels::Candle, Precision::Fp32));
    }

    /// `auto` on every kind of machine: bf16 where AMX runs; for inference int8-bf16 on the AVX-512 BF16 dot
    /// products and int8 from AVX2 up elsewhere (without AMX), never for training; for training bf16 on the
    /// dot products too; fp32 below AVX2 and on candle's kernels. Never an error.
    #[test]
    fn auto_picks_the_fastest_bounded_format() {
        use crate::cpu::detect::Isa::{Amx, Avx2, Avx512, Portable};
        use Kernels::{Candle, Fused};
        use Precision::{Bf16, Fp32, Int8, Int8Bf16};
        use Workload::{Inference, Training};
        let no_amx = Err("no AMX here");
        let tiles = Ok(Bf16Unit::AmxTiles);
        let dots = Ok(Bf16Unit::Avx512Bf16);
        let cases = [
            (Inference, Fused, tiles, Amx, Bf16),
            (Training, Fused, tiles, Amx, Bf16),
            (Inference, Fused, dots, Avx512, Int8Bf16),
            (Training, Fused, dots, Avx512, Bf16),
            (Inference, Fused, no_amx, Amx, Int8),
            (Inference, Fused, no_amx, Avx512, Int8),
            (Inference, Fused, no_amx, Avx2, Int8),
            (Inference, Fused, no_amx, Portable, Fp32),
            (Training, Fused, no_amx, Avx512, Fp32),
            (Training, Fused, no_amx, Avx2, Fp32),
            (Inference, Candle, tiles, Amx, Fp32),
            (Inference, Candle, no_amx, Avx2, Fp32),
            (Training, Candle, no_amx, Avx2, Fp32),
        ];
        for (workload, kernels, bf16, tier, expected) in cases {
            let machine = Machine { bf16, tier };
            assert_eq!(
                PrecisionRequest::Auto.resolve(workload, kernels, machine),
                Ok(expected),
                "{workload:?} on {kernels} with {machine:?}"
            );
            // An explicit fp32 is fp32 everywhere.
            assert_eq!(
                PrecisionRequest::Fp32.resolve(workload, kernels, machine),
                Ok(Fp32)
            );
        }
        // An explicit int8 follows the tier, whatever `auto` would pick.
        let machine = Machine {
            bf16: tiles,
            tier: Portable,
        };
        let e = PrecisionRequest::Int8
            .resolve(Inference, Fused, machine)
            .unwrap_err();
        assert!(e.0.contains("needs AVX2"), "{e}");
    }

    /// int8 resolves on the fused kernels at AVX2 and above; below (a CPU without it, or `DCPT_CPU=portable`)
    /// and on candle's kernels it is refused with the reason.
    #[test]
    fn int8_needs_avx2_and_the_fused_kernels() {
        use crate::cpu::detect::Isa;
        assert_eq!("int8".parse(), Ok(PrecisionRequest::Int8));
        for tier in [Isa::Avx2, Isa::Avx512, Isa::Amx] {
            assert_eq!(
                PrecisionRequest::resolve_int8(Kernels::Fused, tier),
                Ok(Precision::Int8)
            );
        }
        let e = PrecisionRequest::resolve_int8(Kernels::Fused, Isa::Portable).unwrap_err();
        assert!(e.0.contains("--precision int8 needs AVX2"), "{e}");
        assert!(e.0.contains("cannot run here"), "{e}");
        let e = PrecisionRequest::resolve_int8(Kernels::Candle, Isa::Avx2).unwrap_err();
        assert!(e.0.contains("--kernels candle"), "{e}");
        assert_eq!(
            PrecisionRequest::from(Precision::Int8),
            PrecisionRequest::Int8
        );
        assert_eq!(Precision::Int8.backend(), Backend::Fp32);
    }

    /// int8-bf16 needs what int8 needs and a bf16 unit: each refusal names its own reason, and the format
    /// runs its non-int8 layers on the bf16 backend. Neither int8 form trains.
    #[test]
    fn int8_bf16_needs_avx2_and_a_bf16_unit() {
        use crate::cpu::detect::Isa::{Amx, Avx2, Avx512, Portable};
        use Precision::{Bf16, Fp32, Int8, Int8Bf16};
        use Workload::{Inference, Training};
        assert_eq!("int8-bf16".parse(), Ok(PrecisionRequest::Int8Bf16));
        let e = "int8bf16".parse::<PrecisionRequest>().unwrap_err();
        assert!(e.contains("int8, int8-bf16 or auto"), "{e}");
        let resolve = |bf16, tier| {
            PrecisionRequest::Int8Bf16.resolve(Inference, Kernels::Fused, Machine { bf16, tier })
        };
        assert_eq!(
            resolve(Ok(Bf16Unit::Avx512Bf16), Avx512),
            Ok(Precision::Int8Bf16)
        );
        assert_eq!(
            resolve(Ok(Bf16Unit::AmxTiles), Amx),
            Ok(Precision::Int8Bf16)
        );
        let e = resolve(Err("no AMX and no AVX512_BF16 on this CPU"), Avx2).unwrap_err();
        assert!(e.0.contains("--precision int8-bf16 runs its layers"), "{e}");
        assert!(e.0.contains("no AMX and no AVX512_BF16 on this CPU"), "{e}");
        assert!(e.0.contains("--precision int8 keeps them in f32"), "{e}");
        let e = resolve(Ok(Bf16Unit::AmxTiles), Portable).unwrap_err();
        assert!(e.0.contains("--precision int8-bf16 needs AVX2"), "{e}");
        let e = PrecisionRequest::Int8Bf16
            .resolve(
                Inference,
                Kernels::Candle,
                Machine {
                    bf16: Ok(Bf16Unit::AmxTiles),
                    tier: Amx,
                },
            )
            .unwrap_err();
        assert!(e.0.contains("--kernels candle"), "{e}");
        // Resolving is not refusing to train: that is the trainer's (`int8_linears`), checked there.
        assert_eq!(
            PrecisionRequest::Int8Bf16.resolve(
                Training,
                Kernels::Fused,
                Machine {
                    bf16: Ok(Bf16Unit::Avx512Bf16),
                    tier: Avx512
                }
            ),
            Ok(Precision::Int8Bf16)
        );
        assert_eq!(Precision::Int8Bf16.backend(), Backend::Bf16);
        assert_eq!(Precision::Int8Bf16.dcp_backend(), Backend::Fp32);
        for p in [Fp32, Bf16, Int8] {
            assert_eq!(p.dcp_backend(), p.backend());
        }
        assert!(Precision::Int8Bf16.int8_linears() && Precision::Int8.int8_linears());
        assert!(!Precision::Bf16.int8_linears() && !Precision::Fp32.int8_linears());
        assert_eq!(
            PrecisionRequest::from(Precision::Int8Bf16),
            PrecisionRequest::Int8Bf16
        );
        assert_eq!(Precision::Int8Bf16.to_string(), "int8-bf16");
        // The name a result manifest records is the flag that continues it.
        for p in [Fp32, Bf16, Int8, Int8Bf16] {
            assert_eq!(p.name().parse(), Ok(PrecisionRequest::from(p)));
        }
    }
}
