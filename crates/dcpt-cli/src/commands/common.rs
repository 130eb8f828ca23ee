//! Pieces every command family shares: configuration and device resolution.

use std::path::Path;

use anyhow::Context;
use dcpt_model::DcptConfig;

/// The configuration at `path`, or the paper's DCPT-B/256 when none is given.
pub fn load_config(path: Option<&Path>) -> anyhow::Result<DcptConfig> {
    match path {
        Some(p) => {
            DcptConfig::from_toml_file(p).with_context(|| format!("reading config {}", p.display()))
        }
        None => Ok(DcptConfig::paper()),
    }
}

pub fn device(spec: &str) -> anyhow::Result<candle_core::Device> {
    Ok(dcpt_model::parse_device(spec)?)
}
