//! Pieces every command family shares: configuration and device resolution.

use std::path::Path;

use clap::Args;

use anyhow::Context;
use dcpt_model::{Compute, ComputeRequest, DcptConfig, Kernels, PrecisionRequest};

/// The configuration at `path`, or the paper's DCPT-B/256 when none is given.
pub fn load_config(path: Option<&Path>) -> anyhow::Result<DcptConfig> {
    match path {
        Some(p) => {
            DcptConfig::from_toml_file(p).with_context(|| format!("reading config {}", p.display()))
        }
        None => Ok(DcptConfig::paper()),
    }
}

/// The device and how the model computes on it, resolved once by the library ([`Compute::resolve`]):
/// `--kernels` as given (else fused on the CPU, candle's ops elsewhere), the precision asked for on this
/// machine (`auto`: bf16 where AMX runs the fused kernels, fp32 otherwise).
pub fn resolve_compute(
    device_spec: &str,
    kernels: Option<Kernels>,
    precision: PrecisionRequest,
) -> anyhow::Result<Compute> {
    Ok(Compute::resolve(&ComputeRequest {
        device: device_spec.to_string(),
        kernels,
        precision,
    })?)
}

/// `--precision fp32|bf16|auto`.
pub fn parse_precision(s: &str) -> Result<PrecisionRequest, String> {
    s.parse()
}

/// `--kernels fused|candle`.
pub fn parse_kernels(s: &str) -> Result<Kernels, String> {
    s.parse()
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
    /// The device and the kernels (the precision of a training run is resolved with its other options).
    pub fn resolve(&self) -> anyhow::Result<(candle_core::Device, Kernels)> {
        let c = resolve_compute(&self.device, self.kernels, PrecisionRequest::Fp32)?;
        Ok((c.device, c.kernels))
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
    /// Where and how the model computes, `--precision` defaulting to auto (eval, track, profile).
    pub fn resolve(&self) -> anyhow::Result<Compute> {
        self.resolve_or(PrecisionRequest::Auto)
    }

    /// [`Self::resolve`] with `default` where `--precision` is not given (`forward` passes fp32: it compares
    /// against the reference, whose tolerances are fp32's).
    pub fn resolve_or(&self, default: PrecisionRequest) -> anyhow::Result<Compute> {
        let precision = self.precision.unwrap_or(default);
        resolve_compute(&self.device.device, self.device.kernels, precision)
    }

    /// The `--device` as given (for messages and manifests).
    pub fn device_spec(&self) -> &str {
        &self.device.device
    }
}
