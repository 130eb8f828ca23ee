//! Where and how the model computes — the device, the implementation of its operations and the number
//! format of its matrix products — resolved once, from what the caller asked for and what this machine can
//! run. A program that embeds the crates builds a [`Compute`] with [`Compute::resolve`] and passes it to the
//! model; nothing below it asks the machine again.

use candle_core::{Device, Result};

use crate::fused::{Kernels, ModelOptions, Precision, PrecisionRequest};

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
    /// Resolves `request` on this machine: the device must exist in this build, the fused kernels run on the
    /// CPU only, and `auto` precision is bf16 where AMX runs the fused kernels (fp32 otherwise). An impossible
    /// request is an error that says why.
    pub fn resolve(request: &ComputeRequest) -> Result<Self> {
        let device = parse_device(&request.device)?;
        let kernels = request
            .kernels
            .unwrap_or_else(|| Kernels::default_for(&device));
        kernels.check_device(&device)?;
        let precision = request.precision.resolve_here(kernels)?;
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
}
