//! Foundation initialisation from an MAE-pretrained ViT (timm names: `blocks.*`, `patch_embed.*`,
//! `pos_embed`, `cls_token`, `norm.*`), from a path or from the local Hugging Face cache in offline mode.

use std::path::{Path, PathBuf};

use candle_core::Tensor;
use candle_nn::VarMap;

use crate::checkpoint::read_stored;
use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::pos_embed::template_and_search_pos_embed;

pub const DEFAULT_MAE_REPO: &str = "timm/vit_base_patch16_224.mae";
pub const DEFAULT_MAE_FILE: &str = "model.safetensors";

/// The hub cache directory as the Python tools resolve it: `HF_HUB_CACHE`, else `HF_HOME/hub`, else
/// `~/.cache/huggingface/hub`.
pub fn hub_cache_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("HF_HUB_CACHE") {
        return PathBuf::from(dir);
    }
    hf_hub::Cache::from_env().path().clone()
}

/// Finds `file` of model repo `repo` in the local cache. Nothing is ever downloaded (we run as if
/// `HF_HUB_OFFLINE=1`); a missing file is an error that says where it was looked for and how to put it there.
pub fn resolve_from_hub_cache(repo: &str, file: &str) -> Result<PathBuf> {
    let dir = hub_cache_dir();
    hf_hub::Cache::new(dir.clone())
        .model(repo.to_string())
        .get(file)
        .ok_or_else(|| ModelError::NotInHubCache {
            repo: repo.into(),
            file: file.into(),
            cache_dir: dir,
        })
}

/// Report of an MAE initialisation.
#[derive(Debug, Clone, Default)]
pub struct MaeInitReport {
    pub source: PathBuf,
    /// Model tensors taken from the checkpoint (positional grids counted once each).
    pub loaded: Vec<String>,
    /// Checkpoint tensors not used (decoder, mask token, heads).
    pub ignored: Vec<String>,
}

/// Copies the MAE encoder into the backbone of a varmap-built model: blocks, patch embedding, final norm,
/// class token and `pos_embed`, plus `pos_embed_z`/`pos_embed_x` resampled bicubically from its grid.
/// The head and the prompts keep their fresh initialisation.
pub fn init_backbone_from_mae(
    cfg: &ModelConfig,
    varmap: &VarMap,
    path: &Path,
) -> Result<MaeInitReport> {
    let crate::checkpoint::StoredTensors {
        tensors: stored,
        unreadable,
    } = read_stored(path)?;
    let data = varmap.data().lock().map_err(|_| ModelError::Lock)?;
    let mut report = MaeInitReport {
        source: path.into(),
        ..Default::default()
    };
    let set = |name: &str, value: &Tensor, report: &mut MaeInitReport| -> Result<()> {
        let var = data
            .get(name)
            .ok_or_else(|| ModelError::MaeInit(format!("the model has no tensor `{name}`")))?;
        if var.dims() != value.dims() {
            return Err(ModelError::ShapeMismatch {
                path: path.into(),
                name: name.into(),
                expected: var.dims().to_vec(),
                found: value.dims().to_vec(),
            });
        }
        var.set(&value.to_dtype(var.dtype())?.to_device(var.device())?)?;
        report.loaded.push(name.into());
        Ok(())
    };
    let stripped = |k: &str| {
        k.strip_prefix("module.")
            .or_else(|| k.strip_prefix("model."))
            .unwrap_or(k)
            .to_string()
    };
    // An encoder tensor that cannot be read would keep its fresh initialisation without a word.
    for (key, why) in &unreadable {
        let key = stripped(key);
        let encoder = ["blocks.", "patch_embed.", "norm."]
            .iter()
            .any(|p| key.starts_with(p))
            || key == "cls_token"
            || key == "pos_embed";
        if encoder {
            return Err(ModelError::NotACheckpoint {
                path: path.into(),
                message: format!("encoder tensor `{key}` cannot be read ({why})"),
            });
        }
        report.ignored.push(key);
    }
    let mut saw_blocks = false;
    for (key, value) in &stored {
        let key = stripped(key);
        let is_encoder = key.starts_with("blocks.")
            || key.starts_with("patch_embed.")
            || key.starts_with("norm.");
        if is_encoder {
            let name = format!("backbone.{key}");
            if data.contains_key(&name) {
                saw_blocks |= key.starts_with("blocks.");
                set(&name, value, &mut report)?;
            } else {
                // e.g. blocks beyond the configured depth
                report.ignored.push(key);
            }
        } else if key == "cls_token" {
            set("backbone.cls_token", value, &mut report)?;
        } else if key == "pos_embed" {
            let (z, x) = template_and_search_pos_embed(
                value,
                cfg.template_grid(),
                cfg.search_grid(),
                value.device(),
            )?;
            if data.contains_key("backbone.pos_embed") {
                set("backbone.pos_embed", value, &mut report)?;
            }
            set("backbone.pos_embed_z", &z, &mut report)?;
            set("backbone.pos_embed_x", &x, &mut report)?;
        } else {
            report.ignored.push(key);
        }
    }
    if !saw_blocks || !report.loaded.iter().any(|n| n == "backbone.pos_embed_x") {
        return Err(ModelError::MaeInit(format!(
            "{} does not look like a ViT encoder checkpoint (need `blocks.*` and `pos_embed`; found {} tensors)",
            path.display(),
            stored.len()
        )));
    }
    Ok(report)
}
