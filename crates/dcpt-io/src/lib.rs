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

use std::collections::{BTreeMap, HashMap};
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
    let bytes = serialize_sorted(&cpu, metadata).map_err(|message| SaveError::Serialize {
        path: path.into(),
        message,
    })?;
    write_atomic(path, &bytes).map_err(|source| SaveError::Io {
        path: path.into(),
        source,
    })
}

/// safetensors' own file for `tensors` with `metadata` written in sorted order.
///
/// safetensors writes the metadata map in `HashMap` order, which changes from one process to the next, so two
/// runs that saved the same tensors and metadata wrote different bytes (a checkpoint's checksum then said nothing
/// about whether two runs agree). So the tensors are serialised without metadata and the sorted map is put
/// first in the header, where safetensors puts it: with at most one key the bytes are what safetensors writes.
/// The header only names offsets into the data, so its length may change.
fn serialize_sorted(
    tensors: &[(&str, Tensor)],
    metadata: Option<HashMap<String, String>>,
) -> Result<Vec<u8>, String> {
    const LEN: usize = std::mem::size_of::<u64>();
    let bytes = safetensors::serialize(tensors.iter().map(|(n, t)| (*n, t)), None)
        .map_err(|e| e.to_string())?;
    let Some(metadata) = metadata else {
        return Ok(bytes);
    };
    let header_len = bytes
        .get(..LEN)
        .and_then(|b| usize::try_from(u64::from_le_bytes(b.try_into().ok()?)).ok())
        .filter(|&n| LEN.checked_add(n).is_some_and(|end| end <= bytes.len()))
        .ok_or("the serialised header's length is out of range")?;
    let data_start = LEN + header_len;
    // `{` then the tensors' entries (none: `}`), padded with spaces.
    let entries = bytes[LEN..data_start]
        .trim_ascii_end()
        .strip_prefix(b"{")
        .ok_or("the serialised header is not a JSON object")?;
    let sorted: BTreeMap<String, String> = metadata.into_iter().collect();
    let mut header = b"{\"__metadata__\":".to_vec();
    header.extend(serde_json::to_vec(&sorted).map_err(|e| e.to_string())?);
    if entries != b"}" {
        header.push(b',');
    }
    header.extend_from_slice(entries);
    // safetensors aligns the data to 8 bytes and pads the header with spaces to get there.
    header.resize(header.len().next_multiple_of(LEN), b' ');
    let mut out = Vec::with_capacity(LEN + header.len() + bytes.len() - data_start);
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(&header);
    out.extend_from_slice(&bytes[data_start..]);
    Ok(out)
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

    #[test]
    fn the_same_tensors_and_metadata_give_the_same_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let tensors: HashMap<String, Tensor> = ["b.weight", "a.bias", "c"]
            .iter()
            .enumerate()
            .map(|(i, name)| {
                let t = Tensor::arange(i as f32, i as f32 + 5.0, &Device::Cpu).unwrap();
                (name.to_string(), t)
            })
            .collect();
        let keys: Vec<String> = (0..16).map(|i| format!("key{i:02}")).collect();
        let save = |name: &str, order: &mut dyn Iterator<Item = &String>| {
            // Each map gets its own random hasher keys, so the two iterate in different orders.
            let metadata: HashMap<String, String> = order
                .map(|k| (k.clone(), format!("value of {k}")))
                .collect();
            let p = dir.path().join(name);
            save_safetensors(&p, &tensors, Some(metadata)).unwrap();
            std::fs::read(p).unwrap()
        };
        let first = save("first.safetensors", &mut keys.iter());
        let second = save("second.safetensors", &mut keys.iter().rev());
        assert!(first == second, "two saves of the same content differ");

        let header_len = u64::from_le_bytes(first[..8].try_into().unwrap()) as usize;
        assert_eq!(
            (8 + header_len) % 8,
            0,
            "the data must start 8-byte aligned"
        );
        let header = std::str::from_utf8(&first[8..8 + header_len]).unwrap();
        let at: Vec<usize> = keys
            .iter()
            .map(|k| header.find(k.as_str()).unwrap())
            .collect();
        assert!(
            at.windows(2).all(|w| w[0] < w[1]),
            "metadata keys unsorted: {header}"
        );

        let (_, meta) = safetensors::SafeTensors::read_metadata(&first).unwrap();
        let stored = meta.metadata().as_ref().unwrap();
        assert_eq!(stored.len(), keys.len());
        assert_eq!(stored["key07"], "value of key07");
        let back = candle_core::safetensors::load_buffer(&first, &Device::Cpu).unwrap();
        assert_eq!(back.len(), tensors.len());
        for (name, t) in &tensors {
            assert_eq!(
                back[name].to_vec1::<f32>().unwrap(),
                t.to_vec1::<f32>().unwrap(),
                "{name}"
            );
        }
    }

    #[test]
    fn one_metadata_key_gives_safetensors_own_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let t = |v: f32| Tensor::new(&[v, v + 1.0], &Device::Cpu).unwrap();
        let tensors = HashMap::from([("z".to_string(), t(1.0)), ("a.b".to_string(), t(3.0))]);
        let metadata = HashMap::from([("format".to_string(), "pt".to_string())]);
        let p = dir.path().join("one.safetensors");
        save_safetensors(&p, &tensors, Some(metadata.clone())).unwrap();
        let mut sorted: Vec<_> = tensors.iter().collect();
        sorted.sort_by_key(|(name, _)| name.as_str());
        let theirs =
            safetensors::serialize(sorted.iter().map(|(n, t)| (n.as_str(), *t)), Some(metadata))
                .unwrap();
        assert!(std::fs::read(&p).unwrap() == theirs);
        // And metadata without any tensor.
        let empty = dir.path().join("empty.safetensors");
        let metadata = HashMap::from([("k".to_string(), "v".to_string())]);
        save_safetensors(&empty, &HashMap::new(), Some(metadata)).unwrap();
        let bytes = std::fs::read(&empty).unwrap();
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        assert_eq!(meta.metadata().as_ref().unwrap()["k"], "v");
        assert!(meta.tensors().is_empty());
    }

    #[test]
    fn a_save_without_metadata_stays_readable() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.safetensors");
        let t = Tensor::new(&[[1u8, 2], [3, 4]], &Device::Cpu).unwrap();
        save_safetensors(&p, &HashMap::from([("m".to_string(), t)]), None).unwrap();
        let back = candle_core::safetensors::load(&p, &Device::Cpu).unwrap();
        assert_eq!(back["m"].to_vec2::<u8>().unwrap(), [[1, 2], [3, 4]]);
    }
}
