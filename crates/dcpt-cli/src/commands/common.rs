//! Pieces every command family shares: configuration and device resolution.

use std::path::Path;

use clap::Args;

use anyhow::Context;
use dcpt_model::{DcptConfig, Kernels, ModelOptions, PrecisionRequest};

/// The configuration at `path`, or the paper's DCPT-B/256 when none is given.
pub fn load_config(path: Option<&Path>) -> anyhow::Result<DcptConfig> {
    match path {
        Some(p) => {
            DcptConfig::from_toml_file(p).with_context(|| format!("reading config {}", p.display()))
        }
        None => Ok(DcptConfig::paper()),
    }
}

/// The device the user asked for: `cpu`, `cuda` or `cuda:N`.
pub fn device(spec: &str) -> anyhow::Result<candle_core::Device> {
    let spec = spec.trim();
    if spec == "cpu" {
        return Ok(candle_core::Device::Cpu);
    }
    let ordinal = match spec.strip_prefix("cuda") {
        Some("") => 0,
        Some(rest) => rest
            .strip_prefix(':')
            .and_then(|n| n.parse().ok())
            .with_context(|| format!("bad device `{spec}`: expected cpu, cuda or cuda:N"))?,
        None => anyhow::bail!("bad device `{spec}`: expected cpu, cuda or cuda:N"),
    };
    if !candle_core::utils::cuda_is_available() {
        anyhow::bail!(
            "device `{spec}` asked for, but this binary was built without CUDA: rebuild with `--features cuda`"
        );
    }
    Ok(candle_core::Device::new_cuda(ordinal)?)
}

/// `--precision fp32|bf16|auto`.
pub fn parse_precision(s: &str) -> Result<PrecisionRequest, String> {
    s.parse()
}

/// The device and how the model computes on it: `--kernels` as [`compute`] resolves it, and the precision
/// asked for resolved on this machine (`auto`: bf16 where AMX runs the fused kernels, fp32 otherwise).
pub fn model_options(
    device_spec: &str,
    kernels: Option<Kernels>,
    precision: PrecisionRequest,
) -> anyhow::Result<(candle_core::Device, ModelOptions)> {
    let (dev, kernels) = compute(device_spec, kernels)?;
    let precision = precision.resolve_here(kernels)?;
    Ok((dev, ModelOptions { kernels, precision }))
}

/// `--kernels fused|candle`.
pub fn parse_kernels(s: &str) -> Result<Kernels, String> {
    s.parse()
}

/// The device and the kernels to run the model on: `--kernels` as given, else fused on the CPU and candle's
/// ops elsewhere.
pub fn compute(
    device_spec: &str,
    kernels: Option<Kernels>,
) -> anyhow::Result<(candle_core::Device, Kernels)> {
    let dev = device(device_spec)?;
    let kernels = kernels.unwrap_or_else(|| Kernels::default_for(&dev));
    kernels.check_device(&dev)?;
    Ok((dev, kernels))
}

/// Where and how a command that trains runs the model: `--device` and `--kernels`.
#[derive(Args, Debug, Clone)]
pub struct DeviceArgs {
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Implementation of the model's operations: fused (this crate's CPU kernels) or candle (candle's own
    /// ops, the reference; what CUDA runs). Default: fused on the CPU, candle elsewhere.
    #[arg(long, value_parser = parse_kernels)]
    pub kernels: Option<dcpt_model::Kernels>,
}

impl DeviceArgs {
    pub fn resolve(&self) -> anyhow::Result<(candle_core::Device, Kernels)> {
        compute(&self.device, self.kernels)
    }
}

/// Where and how an inference command runs the model: `--device`, `--kernels` and `--precision`.
#[derive(Args, Debug, Clone)]
pub struct ComputeArgs {
    #[command(flatten)]
    pub device: DeviceArgs,
    /// Number format of the model's matrix products on the fused kernels: fp32, bf16 (AMX tiles, f32
    /// accumulation: the patch embedding, the ViT blocks' linears and attention, the DCP and corner-head
    /// convolutions; norms, gates and softmax stay f32) or auto (bf16 where this CPU has AMX, else fp32).
    /// Default: auto; fp32 for `forward`, the parity tool.
    #[arg(long, value_parser = parse_precision)]
    pub precision: Option<dcpt_model::PrecisionRequest>,
}

impl ComputeArgs {
    /// The device and model options, `--precision` defaulting to auto (eval, track, profile).
    pub fn resolve(&self) -> anyhow::Result<(candle_core::Device, ModelOptions)> {
        self.resolve_or(PrecisionRequest::Auto)
    }

    /// [`Self::resolve`] with `default` where `--precision` is not given (`forward` passes fp32: it compares
    /// against the reference, whose tolerances are fp32's).
    pub fn resolve_or(
        &self,
        default: PrecisionRequest,
    ) -> anyhow::Result<(candle_core::Device, ModelOptions)> {
        let precision = self.precision.unwrap_or(default);
        model_options(&self.device.device, self.device.kernels, precision)
    }

    /// The `--device` as given (for messages and manifests).
    pub fn device_spec(&self) -> &str {
        &self.device.device
    }
}
