//! Atomic file writes: a temporary file in the target's directory, flushed to disk, then renamed over the target,
//! so a reader (or a resumed run) never sees half a checkpoint.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};

use crate::error::{Result, TrainError};

/// Writes `bytes` to `path` atomically (the one implementation: [`dcpt_io::write_atomic`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    dcpt_io::write_atomic(path, bytes).map_err(|e| TrainError::io(path, e))
}

/// Reads a safetensors file: its tensors (on `device`) and its string metadata.
pub fn load_safetensors(
    path: &Path,
    device: &Device,
) -> Result<(HashMap<String, Tensor>, HashMap<String, String>)> {
    let bytes = std::fs::read(path).map_err(|e| TrainError::io(path, e))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| TrainError::checkpoint(path, format!("not a safetensors file: {e}")))?;
    let metadata = meta.metadata().clone().unwrap_or_default();
    let tensors = candle_core::safetensors::load_buffer(&bytes, device)
        .map_err(|e| TrainError::checkpoint(path, format!("cannot read tensors: {e}")))?;
    Ok((tensors, metadata))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_and_leaves_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.txt");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn safetensors_round_trip_with_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.safetensors");
        let t = Tensor::arange(0f32, 6.0, &Device::Cpu)
            .unwrap()
            .reshape((2, 3))
            .unwrap();
        let tensors = HashMap::from([("x".to_string(), t.clone())]);
        dcpt_io::save_safetensors(
            &p,
            &tensors,
            Some(HashMap::from([("k".into(), "v".into())])),
        )
        .unwrap();
        let (back, meta) = load_safetensors(&p, &Device::Cpu).unwrap();
        assert_eq!(
            back["x"].to_vec2::<f32>().unwrap(),
            t.to_vec2::<f32>().unwrap()
        );
        assert_eq!(meta["k"], "v");
        std::fs::write(&p, b"garbage").unwrap();
        let err = load_safetensors(&p, &Device::Cpu).unwrap_err().to_string();
        assert!(
            err.contains("t.safetensors") && err.contains("not a safetensors"),
            "{err}"
        );
    }
}
