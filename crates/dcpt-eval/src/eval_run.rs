//! One tracker's benchmark run around [`crate::tracker::run_benchmark`]: the tracker loaded from a config and
//! weights, the name its results go under, and whether its results folder may be resumed, started or must be
//! cleared first; and the result folders a scoring run finds.

use std::collections::BTreeMap;
use std::path::Path;

use dcpt_model::{Compute, DcptConfig};

use crate::benchmarks::Benchmark;
use crate::error::{EvalError, Result};
use crate::manifest::{EvalManifest, FolderState, SequenceData, MANIFEST_FILE};
use crate::model_predictor::{tracker_params, DcptPredictor};
use crate::results::ResultDir;
use crate::tracker::Tracker;

/// The config's tracker with the weights at `weights` (safetensors or an official `.pth.tar`), computing as
/// `compute` says.
pub fn load_tracker(
    cfg: &DcptConfig,
    weights: &Path,
    compute: &Compute,
) -> Result<Tracker<DcptPredictor>> {
    let predictor = DcptPredictor::load(cfg, weights, &compute.device, compute.options()).map_err(
        |source| EvalError::Weights {
            path: weights.to_path_buf(),
            source: Box::new(source),
        },
    )?;
    Ok(Tracker::new(predictor, tracker_params(cfg)))
}

/// The default tracker name for a weights file: its stem, except for the generic `weights.safetensors` that every
/// training run writes, where the run folder names the tracker (`runs/prompt/weights.safetensors` → `prompt`,
/// `runs/prompt/checkpoints/step-00000468/weights.safetensors` → `prompt-step-00000468`).
pub fn default_tracker_name(weights: &Path) -> Option<String> {
    let stem = weights
        .file_stem()?
        .to_string_lossy()
        .trim_end_matches(".pth")
        .to_string();
    if stem != "weights" {
        return Some(stem);
    }
    let dir = weights.parent().filter(|p| !p.as_os_str().is_empty())?;
    let dir = std::fs::canonicalize(dir).unwrap_or_else(|_| dir.to_path_buf());
    let name = |p: &Path| p.file_name().map(|n| n.to_string_lossy().into_owned());
    let folder = name(&dir)?;
    let run = dir
        .parent()
        .filter(|checkpoints| name(checkpoints).as_deref() == Some("checkpoints"))
        .and_then(|checkpoints| checkpoints.parent())
        .and_then(name);
    Some(match run {
        Some(run) if folder.starts_with("step-") => format!("{run}-{folder}"),
        _ => folder,
    })
}

/// Checks that `name` is one plain path component, so that `<out>/<name>` is a folder directly inside `out`:
/// not empty, not `.` or `..`, no `/` or backslash, no NUL. A name that resolves elsewhere (`..`, `a/../..`)
/// would make a run write, and a retrack delete, outside the results folder.
pub fn check_tracker_name(name: &str) -> Result<()> {
    let why = if name.is_empty() {
        Some("it is empty")
    } else if name == "." || name == ".." {
        Some("it names a folder itself, not one inside")
    } else if name.contains(['/', '\\']) {
        Some("it has a path separator")
    } else if name.contains('\0') {
        Some("it has a NUL character")
    } else {
        None
    };
    match why {
        Some(why) => Err(EvalError::Invalid(format!(
            "tracker name {name:?}: {why}; a tracker name is one folder name (letters, digits, -, _, ...)"
        ))),
        None => Ok(()),
    }
}

/// Tracker names as a user listed them: each checked with [`check_tracker_name`], repeats dropped (the first
/// place kept: `a,b,a` is `a,b`, as a repeated sequence counts once), an empty list refused.
pub fn tracker_names(given: &[String]) -> Result<Vec<String>> {
    if given.iter().all(String::is_empty) {
        return Err(EvalError::Invalid("the list of trackers is empty".into()));
    }
    let mut out: Vec<String> = Vec::with_capacity(given.len());
    for name in given {
        check_tracker_name(name)?;
        if !out.contains(name) {
            out.push(name.clone());
        }
    }
    Ok(out)
}

/// What [`prepare_result_dir`] decided about a results folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Preparation {
    /// The folder holds results of this same run on the same data: finished sequences are skipped.
    Resumed,
    /// The folder was empty (or held the manifest of a run that tracked nothing); the manifest is written.
    Started,
    /// Results of another run were deleted (`replace` was asked): `removed` files, the ones its manifest
    /// lists; the manifest written.
    Cleared { removed: usize },
    /// The folder holds results of another run (what is said here), and nothing was touched. `replaceable`:
    /// asking for `replace` would clear them (false for files no manifest lists, which are never deleted).
    Refused { holds: String, replaceable: bool },
}

/// What [`prepare_result_dir`] would do with `out`, reading only (no file is written or removed): to refuse a
/// run before its model is loaded. `data` is [`crate::manifest::TrackPlan::data`] of `bench`.
pub fn plan_result_dir(
    out: &ResultDir,
    manifest: &EvalManifest,
    bench: &Benchmark,
    data: &BTreeMap<String, SequenceData>,
    replace: bool,
) -> Result<Preparation> {
    crate::results::check_result_names(bench.sequences.iter().map(|s| s.name.as_str()))?;
    Ok(match out.folder_state(manifest, bench, data)? {
        FolderState::Empty => Preparation::Started,
        FolderState::Matches => Preparation::Resumed,
        FolderState::Differs(diff) if !replace => Preparation::Refused {
            holds: format!("results of another run (differs in: {})", diff.join("; ")),
            replaceable: true,
        },
        FolderState::Differs(_) => Preparation::Cleared { removed: 0 },
        FolderState::Unknown { result_files } => Preparation::Refused {
            holds: format!(
                "{result_files} .txt files without a {MANIFEST_FILE}, so nothing says what made them (results \
                 of an older version or another tool, or not results at all); they are neither used nor deleted"
            ),
            replaceable: false,
        },
    })
}

/// Decide whether `out` may be written by the run `manifest` describes, and prepare it: resume a match (the
/// manifest takes over the sequences recorded there), start an empty folder, refuse (or with `replace`,
/// clear) a folder of other results, so results of two runs or two data sets are never mixed. Call it holding
/// the folder's lock ([`ResultDir::lock`]).
pub fn prepare_result_dir(
    out: &ResultDir,
    manifest: &mut EvalManifest,
    bench: &Benchmark,
    data: &BTreeMap<String, SequenceData>,
    replace: bool,
) -> Result<Preparation> {
    let prepared = match plan_result_dir(out, manifest, bench, data, replace)? {
        refused @ Preparation::Refused { .. } => return Ok(refused),
        Preparation::Resumed => {
            manifest.sequences = out
                .read_manifest()?
                .map(|found| found.sequences)
                .unwrap_or_default();
            Preparation::Resumed
        }
        Preparation::Cleared { .. } => {
            let removed = match out.read_manifest()? {
                Some(found) => out.clear_results(&found)?,
                None => 0,
            };
            manifest.sequences.clear();
            Preparation::Cleared { removed }
        }
        Preparation::Started => {
            manifest.sequences.clear();
            Preparation::Started
        }
    };
    out.write_manifest(manifest)?;
    Ok(prepared)
}

/// Sub-folders of `results` that hold at least one `.txt` file (a tracker's result folder), sorted. A result
/// folder whose name is not UTF-8 cannot name a tracker in a table: an error naming it, never left out unsaid.
pub fn discover_trackers(results: &Path) -> Result<Vec<String>> {
    use dcpt_data::listing::{entries, split_by_name, sub_dirs};
    let mut folders = Vec::new();
    for dir in sub_dirs(results)? {
        let is_txt = |p: &Path| p.extension().and_then(|x| x.to_str()) == Some("txt");
        if !entries(&dir, is_txt)?.is_empty() {
            folders.push(dir);
        }
    }
    let found = split_by_name(folders, Path::file_name);
    if !found.not_utf8.is_empty() {
        let paths: Vec<String> = found
            .not_utf8
            .iter()
            .map(|p| p.display().to_string())
            .collect();
        return Err(EvalError::Invalid(format!(
            "result folder(s) whose name is not UTF-8 cannot name a tracker: {} (rename them, or name the \
             trackers to score)",
            paths.join(", ")
        )));
    }
    let names: Vec<String> = found.named.into_iter().map(|(name, _)| name).collect();
    if names.is_empty() {
        return Err(EvalError::Invalid(format!(
            "no tracker result folders (<tracker>/<seq>.txt) in {}",
            results.display()
        )));
    }
    Ok(names)
}
