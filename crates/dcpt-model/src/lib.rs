//! DCPT (Darkness Clue-Prompted Tracking, ICRA 2024) in candle: the one-stream ViT tracker with a corner
//! head, darkness clue prompter blocks at every layer and the two gated-feature-aggregation gates, under the
//! official parameter names so that the authors' checkpoints load directly. See `SPEC.md` §1–§4.

pub mod autograd;
pub mod backbone;
pub mod checkpoint;
pub mod config;
pub mod cpu;
pub mod dcp;
pub mod error;
pub mod gates;
pub mod head;
pub mod init;
pub mod io;
pub mod kernels;
pub mod model;
pub mod ops;
pub mod params;
pub mod pos_embed;
pub mod vit;

pub use checkpoint::{load_model, MissingKeys};
pub use config::{DcptConfig, ModelConfig, PromptConfig, TrackerConfig};
pub use error::{ModelError, Result};
pub use head::BatchNormMode;
pub use model::{Dcpt, DcptOutput, ForwardOptions};
pub use params::Stage;
pub use vit::DropPathScales;

/// The device the user asked for: `cpu`, `cuda` or `cuda:N`.
pub fn parse_device(spec: &str) -> Result<candle_core::Device> {
    let spec = spec.trim();
    if spec == "cpu" {
        return Ok(candle_core::Device::Cpu);
    }
    let ordinal = match spec.strip_prefix("cuda") {
        Some("") => 0,
        Some(rest) => rest
            .strip_prefix(':')
            .and_then(|n| n.parse().ok())
            .ok_or_else(|| {
                ModelError::Candle(candle_core::Error::msg(format!(
                    "bad device `{spec}`: expected cpu, cuda or cuda:N"
                )))
            })?,
        None => {
            return Err(ModelError::Candle(candle_core::Error::msg(format!(
                "bad device `{spec}`: expected cpu, cuda or cuda:N"
            ))))
        }
    };
    if !candle_core::utils::cuda_is_available() {
        return Err(ModelError::Candle(candle_core::Error::msg(format!(
            "device `{spec}` asked for, but this binary was built without CUDA: rebuild with `--features cuda`"
        ))));
    }
    Ok(candle_core::Device::new_cuda(ordinal)?)
}
