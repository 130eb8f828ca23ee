//! What made a results folder: `<out>/<name>/manifest.json` beside the result files.
//!
//! A resumed `dcpt eval` skips the sequences whose results exist. That is only right when those results came
//! from the same checkpoint, configuration, benchmark data and precision; otherwise the scores would mix two
//! trackers under one name. The manifest records those and, per tracked sequence, the data it was tracked on
//! and the files written for it; a run continues a folder only when they match, and clearing a folder removes
//! only the files its manifest lists.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::benchmarks::{Benchmark, SequenceInfo};
use crate::error::{EvalError, Result};
use crate::results::{write_atomic, ResultDir};

pub const MANIFEST_FILE: &str = "manifest.json";
/// The lock a run holds on its results folder while it writes there.
pub const LOCK_FILE: &str = "eval.lock";
const MANIFEST_FORMAT: &str = "dcpt-eval-manifest-2";
/// The format before sequences were recorded: its results say nothing of the data they were tracked on.
const LEGACY_FORMAT: &str = "dcpt-eval-manifest-1";
/// Files a run writes beside the sequences' results.
const SCORE_FILES: [&str; 2] = ["scores.json", "scores.md"];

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
    /// Which implementation of the model's operations ran (`fused`, `candle`): their boxes differ in the last
    /// digits and their speeds by several times, so the two are not mixed in one folder. Absent in manifests
    /// written before it was recorded (then not compared).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kernels: Option<String>,
    /// The benchmark root (informative: what is compared is each sequence's [`SequenceData`], so a benchmark
    /// that moved resumes, and another one under the same path does not).
    pub data_root: PathBuf,
    /// The sequences tracked so far, by name (absent in format 1).
    #[serde(default)]
    pub sequences: BTreeMap<String, SequenceRecord>,
}

/// The data a sequence is tracked on, cheaply fingerprinted: the annotation file's bytes (small; a different
/// ground truth under the same name changes it) and the tracked frames' file names and sizes in order. Frame
/// contents are not hashed (a benchmark has gigabytes of frames); names and sizes change when frames are
/// replaced by others (compressed images of different content differ in size), and unlike modification times
/// they survive a copy of the benchmark.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SequenceData {
    /// FNV-1a 64 of the annotation file, in hex.
    pub annotation_fnv1a64: String,
    /// Frames tracked (one per annotation row).
    pub frames: usize,
    /// FNV-1a 64 over each tracked frame's file name and size, in hex.
    pub frames_fnv1a64: String,
}

/// A tracked sequence in the manifest: its data and the files written for it (names in the results folder).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SequenceRecord {
    #[serde(flatten)]
    pub data: SequenceData,
    pub files: Vec<String>,
}

/// FNV-1a, 64 bit: a stable content fingerprint without a hashing dependency (identification, not security).
#[derive(Debug, Clone, Copy)]
struct Fnv1a64(u64);

impl Fnv1a64 {
    fn new() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }

    fn update(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 ^= b as u64;
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }

    fn hex(self) -> String {
        format!("{:016x}", self.0)
    }
}

/// FNV-1a 64 over a file's bytes.
pub fn fnv1a64_file(path: &Path) -> Result<u64> {
    let mut file = std::fs::File::open(path).map_err(|e| EvalError::io(path, e))?;
    let mut hash = Fnv1a64::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = file.read(&mut buf).map_err(|e| EvalError::io(path, e))?;
        if n == 0 {
            break;
        }
        hash.update(&buf[..n]);
    }
    Ok(hash.0)
}

impl SequenceData {
    /// The fingerprint of an annotation file and the frames tracked against it.
    pub fn of_files(annotation: &Path, frames: &[PathBuf]) -> Result<Self> {
        let mut hash = Fnv1a64::new();
        for frame in frames {
            let size = std::fs::metadata(frame)
                .map_err(|e| EvalError::io(frame, e))?
                .len();
            hash.update(frame.file_name().unwrap_or_default().as_encoded_bytes());
            hash.update(&[0]);
            hash.update(&size.to_le_bytes());
        }
        Ok(Self {
            annotation_fnv1a64: format!("{:016x}", fnv1a64_file(annotation)?),
            frames: frames.len(),
            frames_fnv1a64: hash.hex(),
        })
    }

    /// How `self` (the data now) differs from `tracked` (what the results were made from), in words.
    fn differences(&self, tracked: &SequenceData, seq: &SequenceInfo) -> Vec<String> {
        let mut out = Vec::new();
        if self.annotation_fnv1a64 != tracked.annotation_fnv1a64 {
            out.push(format!(
                "sequence {}: the annotation {} is not the one tracked (hash {} vs {})",
                seq.name,
                seq.anno_path.display(),
                tracked.annotation_fnv1a64,
                self.annotation_fnv1a64
            ));
        }
        let frames_dir = seq.frames_dir.as_deref().map_or_else(
            || "its frame folder".to_string(),
            |d| d.display().to_string(),
        );
        if self.frames != tracked.frames {
            out.push(format!(
                "sequence {}: {} frames in {frames_dir}, {} tracked",
                seq.name, self.frames, tracked.frames
            ));
        } else if self.frames_fnv1a64 != tracked.frames_fnv1a64 {
            out.push(format!(
                "sequence {}: the frames in {frames_dir} are not the ones tracked (file names or sizes differ)",
                seq.name
            ));
        }
        out
    }
}

/// Every sequence of a benchmark as the run will track it — annotation, frames (sizes from the headers) and
/// their [`SequenceData`] — read once: the resume check ([`crate::eval_run::plan_result_dir`]) and the run
/// ([`crate::tracker::run_benchmark`]) both use it, so a large benchmark's frame headers are read one time.
pub struct TrackPlan {
    /// In the benchmark's order: name, what is tracked, its data.
    pub(crate) sequences: Vec<(String, crate::tracker::ReadSequence, SequenceData)>,
    /// The same data by name, for the resume check.
    data: BTreeMap<String, SequenceData>,
}

impl TrackPlan {
    /// Reads every sequence of `bench`; when any cannot be tracked, the error lists them all
    /// ([`EvalError::Untrackable`]).
    pub fn read(bench: &Benchmark) -> Result<Self> {
        let mut sequences = Vec::with_capacity(bench.sequences.len());
        let mut data = BTreeMap::new();
        for (seq, read) in bench
            .sequences
            .iter()
            .zip(crate::tracker::read_sequences(bench)?)
        {
            let of_files = SequenceData::of_files(&seq.anno_path, &read.frames)?;
            data.insert(seq.name.clone(), of_files.clone());
            sequences.push((seq.name.clone(), read, of_files));
        }
        Ok(Self { sequences, data })
    }

    /// The data of every sequence, by name.
    pub fn data(&self) -> &BTreeMap<String, SequenceData> {
        &self.data
    }

    /// Whether this plan was read from a benchmark of these sequences, in this order.
    pub(crate) fn is_of(&self, bench: &Benchmark) -> bool {
        self.sequences.len() == bench.sequences.len()
            && self
                .sequences
                .iter()
                .zip(&bench.sequences)
                .all(|((name, ..), seq)| *name == seq.name)
    }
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
            kernels: None,
            data_root: data_root.to_path_buf(),
            sequences: BTreeMap::new(),
        })
    }

    /// Written by a dcpt that did not record the tracked sequences.
    pub fn is_legacy(&self) -> bool {
        self.format == LEGACY_FORMAT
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
            // `auto` resolves per machine (bf16 on AMX, int8-bf16 or int8 on other AVX2 CPUs): say how to match
            // the folder.
            out.push(format!(
                "precision {} vs {} (--precision {} continues them)",
                other.precision, self.precision, other.precision
            ));
        }
        if let (Some(theirs), Some(ours)) = (&other.kernels, &self.kernels) {
            if theirs != ours {
                out.push(format!(
                    "kernels {theirs} vs {ours} (--kernels {theirs} continues them)"
                ));
            }
        }
        out
    }

    /// Whether the results of `seq` recorded here may be kept: recorded, made from `data`, and the result file
    /// `out` holds for it has all its rows (a file cut short by a full disk or an editor is tracked again).
    pub fn has_complete(&self, out: &ResultDir, seq: &str, data: &SequenceData) -> bool {
        let Some(record) = self.sequences.get(seq) else {
            return false;
        };
        // The times too: a damaged time file is tracked again, as damaged boxes are, so the FPS stays whole.
        let frames = record.data.frames;
        record.data == *data
            && out.read_boxes(seq).is_ok_and(|boxes| boxes.len() == frames)
            && out
                .read_times(seq)
                .is_ok_and(|times| times.is_some_and(|t| t.len() == frames))
    }
}

/// What a results folder holds relative to a run about to write into it.
#[derive(Debug, Clone, PartialEq)]
pub enum FolderState {
    /// Nothing of a run there yet (or a manifest of a run that tracked nothing): start.
    Empty,
    /// Results of this same run on the same data: resume.
    Matches,
    /// Results of another run, or of other data; what differs.
    Differs(Vec<String>),
    /// Result files without a manifest (an older version, another tool, or not results at all): nothing says
    /// what made them, so they are neither used nor deleted.
    Unknown { result_files: usize },
}

/// `.txt` files of the folder (results, or whatever else is there), sorted.
fn txt_files(dir: &ResultDir) -> Result<Vec<PathBuf>> {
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

    pub fn lock_path(&self) -> PathBuf {
        self.dir.join(LOCK_FILE)
    }

    /// Takes the folder's lock (creating the folder), held until the returned lock is dropped: a second run
    /// into the folder is refused while the first lives.
    pub fn lock(&self) -> Result<dcpt_io::DirLock> {
        dcpt_io::create_dir_all(&self.dir).map_err(|e| EvalError::io(&self.dir, e))?;
        dcpt_io::DirLock::acquire(&self.dir, LOCK_FILE).map_err(|e| match e {
            dcpt_io::LockError::Held { lock, pid } => EvalError::Locked { lock, pid },
            dcpt_io::LockError::Io { path, source } => EvalError::io(path, source),
        })
    }

    pub fn read_manifest(&self) -> Result<Option<EvalManifest>> {
        let p = self.manifest_path();
        if !p.is_file() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&p).map_err(|e| EvalError::io(&p, e))?;
        let manifest: EvalManifest =
            serde_json::from_str(&text).map_err(|e| EvalError::BadFile {
                path: p.clone(),
                message: format!(
                    "not an eval manifest: {e}. Nothing says what made the results beside it, so they are \
                     neither used nor deleted: evaluate under another --name (or --out), or remove the folder"
                ),
            })?;
        if manifest.format != MANIFEST_FORMAT && !manifest.is_legacy() {
            return Err(EvalError::BadFile {
                path: p,
                message: format!(
                    "manifest format {:?}, expected {MANIFEST_FORMAT:?} (or {LEGACY_FORMAT:?})",
                    manifest.format
                ),
            });
        }
        Ok(Some(manifest))
    }

    /// The files of the folder that the run `found` describes wrote and that still exist: those its manifest
    /// lists, the scores and the manifest itself. A format-1 manifest listed none; the folder is still a
    /// results folder of this program (it has its manifest), so its `.txt` files are taken as that run's, as
    /// the version that wrote it did.
    fn written_files(&self, found: &EvalManifest) -> Result<Vec<PathBuf>> {
        let mut files: Vec<PathBuf> = if found.is_legacy() {
            txt_files(self)?
        } else {
            found
                .sequences
                .values()
                .flat_map(|r| r.files.iter().map(|f| self.dir.join(f)))
                .filter(|p| p.is_file())
                .collect()
        };
        files.extend(
            SCORE_FILES
                .iter()
                .map(|f| self.dir.join(f))
                .filter(|p| p.is_file()),
        );
        files.sort();
        files.dedup();
        Ok(files)
    }

    /// Compare the folder with the run `manifest` describes, on the sequence data `data` (by name).
    pub fn folder_state(
        &self,
        manifest: &EvalManifest,
        bench: &Benchmark,
        data: &BTreeMap<String, SequenceData>,
    ) -> Result<FolderState> {
        let Some(found) = self.read_manifest()? else {
            let n = txt_files(self)?.len();
            return Ok(if n == 0 {
                FolderState::Empty
            } else {
                FolderState::Unknown { result_files: n }
            });
        };
        let has_results = if found.is_legacy() {
            !txt_files(self)?.is_empty()
        } else {
            found.sequences.keys().any(|s| self.is_done(s))
        };
        if !has_results {
            // A run that stopped before it recorded a sequence: nothing of it to keep or mix, so start. Its
            // manifest says the folder is a run's: `.txt` files beside it are the user's (left alone, as they are
            // once a sequence is recorded) or the unrecorded result of a run killed between writing a sequence
            // and recording it (tracked again, as an unrecorded sequence is in a resumed run).
            return Ok(FolderState::Empty);
        }
        let mut diff = manifest.differences(&found);
        if found.is_legacy() {
            diff.push(format!(
                "its results were written by an older dcpt ({LEGACY_FORMAT}) that did not record the \
                 annotation and frame files they were tracked on"
            ));
        }
        for seq in &bench.sequences {
            if let (Some(record), Some(now)) = (found.sequences.get(&seq.name), data.get(&seq.name))
            {
                if self.is_done(&seq.name) {
                    diff.extend(now.differences(&record.data, seq));
                }
            }
        }
        Ok(if diff.is_empty() {
            FolderState::Matches
        } else {
            FolderState::Differs(diff)
        })
    }

    /// Remove the files the run `found` wrote (see [`Self::written_files`]) and its manifest, leaving anything
    /// else in the folder alone. Returns how many files were removed.
    pub fn clear_results(&self, found: &EvalManifest) -> Result<usize> {
        let mut files = self.written_files(found)?;
        files.push(self.manifest_path());
        let mut removed = 0;
        for p in files.into_iter().filter(|p| p.is_file()) {
            std::fs::remove_file(&p).map_err(|e| EvalError::io(&p, e))?;
            removed += 1;
        }
        Ok(removed)
    }

    /// Record the run, atomically, before its first result is written (and after each sequence).
    pub fn write_manifest(&self, manifest: &EvalManifest) -> Result<()> {
        dcpt_io::create_dir_all(&self.dir).map_err(|e| EvalError::io(&self.dir, e))?;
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

    /// Results made in another precision (an `auto` that resolved otherwise on another machine) are told
    /// apart, with the flag that continues them; the same precision is no difference.
    #[test]
    fn another_precision_is_a_difference_that_names_the_flag() {
        let dir = tempfile::tempdir().unwrap();
        let weights = dir.path().join("w.safetensors");
        std::fs::write(&weights, b"weights").unwrap();
        let made = |precision: &str| {
            EvalManifest::new(
                "uavdark135",
                &weights,
                serde_json::json!({"model": 1}),
                precision,
                "cpu",
                dir.path(),
            )
            .unwrap()
        };
        let (folder, run) = (made("fp32"), made("int8"));
        assert_eq!(
            run.differences(&folder),
            vec!["precision fp32 vs int8 (--precision fp32 continues them)".to_string()]
        );
        assert!(made("int8").differences(&run).is_empty());
    }
}
