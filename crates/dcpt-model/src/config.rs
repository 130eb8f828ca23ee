//! Model and tracker configuration, read from the TOML files in `configs/`.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// Which prompt machinery the model has. `dcp = false` gives the base (foundation) tracker; `gfa_pp` and
/// `gfa_pb` are the ablation switches of the paper (SPEC §2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PromptConfig {
    /// Darkness clue prompter blocks at every layer.
    #[serde(default = "yes")]
    pub dcp: bool,
    /// Gated mixing of each layer's prompt with the previous layer's.
    #[serde(default = "yes")]
    pub gfa_pp: bool,
    /// Per-token gate between prompt and base features.
    #[serde(default = "yes")]
    pub gfa_pb: bool,
}

fn yes() -> bool {
    true
}

impl Default for PromptConfig {
    fn default() -> Self {
        Self {
            dcp: true,
            gfa_pp: true,
            gfa_pb: true,
        }
    }
}

/// Network shapes. Defaults are the paper's DCPT-B (ViT-B/16, template 128, search 256).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    pub patch_size: usize,
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_ratio: f64,
    pub template_size: usize,
    pub search_size: usize,
    /// Channels of the first corner-head convolution; each later one halves.
    pub head_channels: usize,
    /// Hidden channels of the DCP blocks.
    pub dcp_channels: usize,
    /// Length of the MAE/ViT `pos_embed` grid side that the checkpoint carries (14 for 224/16).
    pub mae_grid: usize,
    /// Stochastic depth rate of the last block during training (linear from 0).
    pub drop_path_rate: f64,
    #[serde(default)]
    pub prompt: PromptConfig,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            patch_size: 16,
            embed_dim: 768,
            depth: 12,
            num_heads: 12,
            mlp_ratio: 4.0,
            template_size: 128,
            search_size: 256,
            head_channels: 256,
            dcp_channels: 64,
            mae_grid: 14,
            drop_path_rate: 0.1,
            prompt: PromptConfig::default(),
        }
    }
}

impl ModelConfig {
    pub fn mlp_hidden(&self) -> usize {
        (self.embed_dim as f64 * self.mlp_ratio).round() as usize
    }
    pub fn template_grid(&self) -> usize {
        self.template_size / self.patch_size
    }
    pub fn search_grid(&self) -> usize {
        self.search_size / self.patch_size
    }
    pub fn template_tokens(&self) -> usize {
        self.template_grid().pow(2)
    }
    pub fn search_tokens(&self) -> usize {
        self.search_grid().pow(2)
    }

    /// Checks the relations the architecture needs; every error says which field to change.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let p = self.patch_size;
        if p == 0 || !self.template_size.is_multiple_of(p) || !self.search_size.is_multiple_of(p) {
            return Err(format!(
                "template_size ({}) and search_size ({}) must be multiples of patch_size ({p})",
                self.template_size, self.search_size
            ));
        }
        if self.template_size == 0 || self.search_size == 0 {
            return Err("template_size and search_size must be positive".into());
        }
        if self.num_heads == 0 || !self.embed_dim.is_multiple_of(self.num_heads) {
            return Err(format!(
                "embed_dim ({}) must be divisible by num_heads ({})",
                self.embed_dim, self.num_heads
            ));
        }
        if self.depth == 0 {
            return Err("depth must be at least 1".into());
        }
        if self.head_channels < 8 || !self.head_channels.is_multiple_of(8) {
            return Err(format!(
                "head_channels ({}) must be a positive multiple of 8 (the head halves it three times)",
                self.head_channels
            ));
        }
        if self.dcp_channels < 16 || !self.dcp_channels.is_multiple_of(16) {
            return Err(format!(
                "dcp_channels ({}) must be a positive multiple of 16 (the fusion squeeze divides by 16)",
                self.dcp_channels
            ));
        }
        if !(0.0..1.0).contains(&self.drop_path_rate) {
            return Err(format!(
                "drop_path_rate ({}) must be in [0, 1)",
                self.drop_path_rate
            ));
        }
        if self.mlp_hidden() == 0 {
            return Err("mlp_ratio gives an empty MLP".into());
        }
        Ok(())
    }
}

/// How the tracker cuts its crops (SPEC §5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackerConfig {
    pub template_factor: f64,
    pub search_factor: f64,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        Self {
            template_factor: 2.0,
            search_factor: 4.0,
        }
    }
}

/// A whole configuration file. `model` and `tracker` are read here; other tables (`[train]`, `[data]`) belong
/// to the crates that use them and are kept verbatim so a resolved config can be written back whole.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct DcptConfig {
    #[serde(default)]
    pub model: ModelConfig,
    #[serde(default)]
    pub tracker: TrackerConfig,
    #[serde(flatten)]
    pub other: toml::Table,
}

impl DcptConfig {
    /// The paper's DCPT-B/256.
    pub fn paper() -> Self {
        Self::default()
    }

    /// Top-level tables a configuration may have: `[model]` and `[tracker]` read here, `[train]` and `[data]`
    /// read by the training crate. Anything else is a misspelling that would silently give defaults.
    pub const TABLES: [&'static str; 4] = ["model", "tracker", "train", "data"];

    pub fn from_toml_str(text: &str, origin: &Path) -> Result<Self> {
        // Editors on Windows may save a byte-order mark, which TOML does not allow.
        let text = text.strip_prefix('\u{feff}').unwrap_or(text);
        let cfg: DcptConfig = toml::from_str(text).map_err(|e| ModelError::Config {
            path: origin.to_path_buf(),
            message: e.to_string(),
        })?;
        if let Some(unknown) = cfg
            .other
            .keys()
            .find(|k| !Self::TABLES.contains(&k.as_str()))
        {
            return Err(ModelError::Config {
                path: origin.to_path_buf(),
                message: format!(
                    "unknown table or key `{unknown}` at the top level; expected one of `[{}]`",
                    Self::TABLES.join("]`, `[")
                ),
            });
        }
        cfg.model.validate().map_err(|message| ModelError::Config {
            path: origin.to_path_buf(),
            message,
        })?;
        Ok(cfg)
    }

    pub fn from_toml_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| ModelError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text, path)
    }

    pub fn to_toml_string(&self) -> String {
        toml::to_string_pretty(self)
            .unwrap_or_else(|e| format!("# config could not be serialised: {e}\n"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<DcptConfig> {
        DcptConfig::from_toml_str(text, Path::new("c.toml"))
    }

    #[test]
    fn misspelt_tables_are_rejected_naming_them() {
        for bad in [
            "[modle]\ndepth = 2\n",
            "[trian]\nepochs = 1\n",
            "lr = 1.0\n",
        ] {
            let msg = parse(bad).unwrap_err().to_string();
            assert!(
                msg.contains("c.toml") && msg.contains("unknown table"),
                "{bad}: {msg}"
            );
        }
        let msg = parse("[trian]\n").unwrap_err().to_string();
        assert!(
            msg.contains("`trian`") && msg.contains("`[model]`"),
            "{msg}"
        );
        parse(
            "[train]\nepochs = 1\n[data]\n[tracker]\ntemplate_factor = 2.0\nsearch_factor = 4.0\n",
        )
        .unwrap();
    }

    #[test]
    fn unknown_keys_inside_known_tables_are_rejected() {
        let msg = parse("[tracker]\ntemplate_factor = 2.0\nsearch_factor = 4.0\nserch = 1\n")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("serch"), "{msg}");
    }

    #[test]
    fn a_utf8_byte_order_mark_is_stripped() {
        let cfg = parse("\u{feff}[tracker]\ntemplate_factor = 3.0\nsearch_factor = 4.0\n").unwrap();
        assert_eq!(cfg.tracker.template_factor, 3.0);
    }
}
