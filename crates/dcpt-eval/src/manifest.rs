//! What made a results folder: `<out>/<name>/manifest.json` beside the result files.
//!
//! A resumed `dcpt eval` skips the sequences whose results exist. That is only right when those results came
//! from the same checkpoint, configuration, benchmark and precision; otherwise the scores would mix two trackers
//! under one name. The manifest records those, and a run continues a folder only when they match.

use std::io::Read;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{EvalError, Result};
use crate::results::{write_atomic, ResultDir};

pub const MANIFEST_FILE: &str = "manifest.json";
const MANIFEST_FORMAT: &str = "dcpt-eval-manifest-1";

/// The identity of an evaluation run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalManifest {
    pub format: String,
    /// Benchmark id (`uavdark135`, ...).
    pub benchmark: String,
    /// The weights file as given (informative: the hash is what is compared).
    pub weights: PathBuf,
    /// FNV-1a 64 of the weights file's bytes, in hex.
    pub weights_fnv1a64: String,
    /// The resolved model and tracker configuration.
    pub config: serde_json::Value,
    /// Arithmetic the network ran in.
    pub precision: String,
    /// Device the run used (informative).
    pub device: String,
    /// The benchmark root (informative).
    pub data_root: PathBuf,
}

impl EvalManifest {
    pub fn new(
        benchmark: &str,
        weights: &Path,
        config: serde_json::Value,
        precision: &str,
        device: &str,
        data_root: &Path,
    ) -> Result<Self> {
        Ok(Self {
            format: MANIFEST_FORMAT.into(),
            benchmark: benchmark.into(),
            weights: weights.to_path_buf(),
            weights_fnv1a64: format!("{:016x}", fnv1a64_file(weights)?),
            config,
            precision: precision.into(),
            device: device.into(),
            data_root: data_root.to_path_buf(),
        })
    }

    /// The fields that decide whether two runs give the same results, named, where they differ.
    pub fn differences(&self, other: &EvalManifest) -> Vec<String> {
        let mut out = Vec::new();
        if self.benchmark != other.benchmark {
            out.push(format!(
                "benchmark {} vs {}",
                other.benchmark, self.benchmark
            ));
        }
        if self.weights_fnv1a64 != other.weights_fnv1a64 {
            out.push(format!(
                "weights {} (hash {}) vs {} (hash {})",
                other.weights.display(),
                other.weights_fnv1a64,
                self.weights.display(),
                self.weights_fnv1a64
            ));
        }
        if self.config != other.config {
            out.push("model/tracker configuration".into());
        }
        if self.precision != other.precision {
            out.push(format!(
                "precision {} vs {}",
                other.precision, self.precision
            ));
        }
        out
    }
}

/// FNV-1a, 64 bit, over a file: a stable content fingerprint without a hashing dependency (identification of
/// a checkpoint, not security).
pub fn fnv1a64_file(path: &Path) -> Result<u64> {
    let mut file = std::fs::File::open(path).map_err(|e| EvalError::io(path, e))?;
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = file.read(&mut buf).map_err(|e| EvalError::io(path, e))?;
        if n == 0 {
            break;
        }
        for &b in &buf[..n] {
            hash ^= b as u64;
            hash = hash.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    Ok(hash)
}

/// What a results folder holds relative to a run about to write into it.
#[derive(Debug, Clone, PartialEq)]
pub enum FolderState {
    /// Nothing there yet: start.
    Empty,
    /// Results of this same run: resume.
    Matches,
    /// Results of another run; the fields that differ.
    Differs(Vec<String>),
    /// Result files without a manifest (an older version, or another tool): nothing says what made them.
    Unknown { result_files: usize },
}

/// Result and time files of the folder (what a stale run left), sorted.
fn result_files(dir: &ResultDir) -> Result<Vec<PathBuf>> {
    if !dir.dir.is_dir() {
        return Ok(Vec::new());
    }
    let mut out = Vec::new();
    for entry in std::fs::read_dir(&dir.dir).map_err(|e| EvalError::io(&dir.dir, e))? {
        let p = entry.map_err(|e| EvalError::io(&dir.dir, e))?.path();
        if p.is_file() && p.extension().and_then(|e| e.to_str()) == Some("txt") {
            out.push(p);
        }
    }
    out.sort();
    Ok(out)
}

impl ResultDir {
    pub fn manifest_path(&self) -> PathBuf {
        self.dir.join(MANIFEST_FILE)
    }

    pub fn read_manifest(&self) -> Result<Option<EvalManifest>> {
        let p = self.manifest_path();
        if !p.is_file() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&p).map_err(|e| EvalError::io(&p, e))?;
        serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| EvalError::BadFile {
                path: p,
                message: format!("not an eval manifest: {e}"),
            })
    }

    /// Compare the folder with the run `manifest` describes.
    pub fn folder_state(&self, manifest: &EvalManifest) -> Result<FolderState> {
        match self.read_manifest()? {
            Some(found) => {
                let diff = manifest.differences(&found);
                Ok(if diff.is_empty() {
                    FolderState::Matches
                } else {
                    FolderState::Differs(diff)
                })
            }
            None => {
                let n = result_files(self)?.len();
                Ok(if n == 0 {
                    FolderState::Empty
                } else {
                    FolderState::Unknown { result_files: n }
                })
            }
        }
    }

    /// Remove the results of another run (`<seq>.txt`, `<seq>_time.txt`, scores and the manifest), leaving
    /// anything else in the folder alone.
    pub fn clear_results(&self) -> Result<usize> {
        let mut removed = 0;
        let mut files = result_files(self)?;
        files.extend(
            [
                self.manifest_path(),
                self.dir.join("scores.json"),
                self.dir.join("scores.md"),
            ]
            .into_iter()
            .filter(|p| p.is_file()),
        );
        for p in files {
            std::fs::remove_file(&p).map_err(|e| EvalError::io(&p, e))?;
            removed += 1;
        }
        Ok(removed)
    }

    /// Record the run, atomically, before its first result is written.
    pub fn write_manifest(&self, manifest: &EvalManifest) -> Result<()> {
        std::fs::create_dir_all(&self.dir).map_err(|e| EvalError::io(&self.dir, e))?;
        let text = serde_json::to_string_pretty(manifest).map_err(|e| EvalError::BadFile {
            path: self.manifest_path(),
            message: e.to_string(),
        })?;
        write_atomic(&self.manifest_path(), text.as_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv1a64_matches_the_published_test_vectors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a");
        std::fs::write(&p, b"").unwrap();
        assert_eq!(fnv1a64_file(&p).unwrap(), 0xcbf29ce484222325);
        std::fs::write(&p, b"a").unwrap();
        assert_eq!(fnv1a64_file(&p).unwrap(), 0xaf63dc4c8601ec8c);
        std::fs::write(&p, b"foobar").unwrap();
        assert_eq!(fnv1a64_file(&p).unwrap(), 0x85944171f73967e8);
    }
}
