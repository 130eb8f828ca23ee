//! One tracker's benchmark run around [`crate::tracker::run_benchmark`]: the tracker loaded from a config and
//! weights, the name its results go under, and whether its results folder may be resumed, started or must be
//! cleared first; and the result folders a scoring run finds.

use std::path::Path;

use dcpt_model::{Compute, DcptConfig};

use crate::error::{EvalError, Result};
use crate::manifest::{EvalManifest, FolderState, MANIFEST_FILE};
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

/// What [`prepare_result_dir`] decided about a results folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Preparation {
    /// The folder holds results of this same run: finished sequences are skipped.
    Resumed,
    /// The folder was empty; the manifest is written.
    Started,
    /// Results of another run were deleted (`replace` was asked), the manifest written.
    Cleared { removed: usize },
    /// The folder holds results of another run (what is said here), and replacing them was not asked: nothing
    /// was touched.
    Refused { holds: String },
}

/// Decide whether `out` may be written by the run `manifest` describes: resume a match, start an empty folder,
/// refuse (or with `replace`, clear) a folder of other results, so results of two runs are never mixed.
pub fn prepare_result_dir(
    out: &ResultDir,
    manifest: &EvalManifest,
    replace: bool,
) -> Result<Preparation> {
    let prepared = match out.folder_state(manifest)? {
        FolderState::Empty => Preparation::Started,
        FolderState::Matches => return Ok(Preparation::Resumed),
        FolderState::Differs(diff) if !replace => {
            return Ok(Preparation::Refused {
                holds: format!("results of another run (differs in: {})", diff.join("; ")),
            })
        }
        FolderState::Unknown { result_files } if !replace => {
            return Ok(Preparation::Refused {
                holds: format!(
                    "{result_files} result files without a {MANIFEST_FILE}, so nothing says what made them"
                ),
            })
        }
        FolderState::Differs(_) | FolderState::Unknown { .. } => Preparation::Cleared {
            removed: out.clear_results()?,
        },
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
