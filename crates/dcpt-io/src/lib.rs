//! Writing files so that nothing is lost on a crash: atomic writes ([`write_atomic`]) and named tensors saved
//! as safetensors through them ([`save_safetensors`]); and the lock that keeps two processes out of one folder
//! ([`DirLock`]). One implementation, used by the model, training and evaluation crates and the CLI.
//!
//! It knows no model, dataset or benchmark: every other crate may depend on it, it depends on none of them.
//!
//! ```
//! let dir = tempfile::tempdir()?;
//! let path = dir.path().join("boxes.txt");
//! dcpt_io::write_atomic(&path, b"1,2,3,4\n")?;
//! // A reader sees the old file or the whole new one, never a part.
//! dcpt_io::write_atomic(&path, b"5,6,7,8\n")?;
//! assert_eq!(std::fs::read_to_string(&path)?, "5,6,7,8\n");
//! # Ok::<(), std::io::Error>(())
//! ```

mod atomic;
mod lock;
pub mod paths;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub use atomic::{create_dir_all, remove_stale_temp_siblings, temp_sibling, write_atomic};
use candle_core::{Device, Tensor};
pub use lock::{DirLock, LockError};

#[derive(Debug, thiserror::Error)]
pub enum SaveError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: cannot serialise tensors: {message}", path.display())]
    Serialize { path: PathBuf, message: String },
    #[error("{}: {source}", path.display())]
    Tensor {
        path: PathBuf,
        // Boxed: candle's error is large, and this one travels inside every crate's error type.
        source: Box<candle_core::Error>,
    },
}

/// Writes named tensors (moved to the CPU, in name order) as safetensors with optional string metadata,
/// atomically: a reader sees the old file or the whole new one.
pub fn save_safetensors(
    path: &Path,
    tensors: &HashMap<String, Tensor>,
    metadata: Option<HashMap<String, String>>,
) -> Result<(), SaveError> {
    let tensor_err = |source| SaveError::Tensor {
        path: path.into(),
        source: Box::new(source),
    };
    let mut cpu: Vec<(&str, Tensor)> = tensors
        .iter()
        .map(|(name, t)| Ok((name.as_str(), t.to_device(&Device::Cpu)?.contiguous()?)))
        .collect::<candle_core::Result<_>>()
        .map_err(tensor_err)?;
    cpu.sort_by(|a, b| a.0.cmp(b.0));
    let bytes =
        safetensors::serialize(cpu.iter().map(|(n, t)| (*n, t)), metadata).map_err(|e| {
            SaveError::Serialize {
                path: path.into(),
                message: e.to_string(),
            }
        })?;
    write_atomic(path, &bytes).map_err(|source| SaveError::Io {
        path: path.into(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn safetensors_round_trip_keeps_values_and_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.safetensors");
        let t = Tensor::arange(0f32, 6.0, &Device::Cpu)
            .unwrap()
            .reshape((2, 3))
            .unwrap();
        let tensors = HashMap::from([("x".to_string(), t.t().unwrap())]);
        save_safetensors(
            &p,
            &tensors,
            Some(HashMap::from([("k".into(), "v".into())])),
        )
        .unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        assert_eq!(meta.metadata().as_ref().unwrap()["k"], "v");
        let back = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).unwrap();
        assert_eq!(
            back["x"].to_vec2::<f32>().unwrap(),
            t.t().unwrap().to_vec2::<f32>().unwrap()
        );
    }
}
