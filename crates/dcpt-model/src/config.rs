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

    /// Checks every field's range and the relations the architecture needs; the error names the field to
    /// change. Sizes are bounded well above any real ViT (see [`limits`]) so that a mistyped number is refused
    /// here instead of allocating without end or running for hours.
    pub fn validate(&self) -> std::result::Result<(), InvalidField> {
        use limits::*;
        let bad = |key: &str, message: String| Err(InvalidField::new(key, message));
        let sizes = [
            ("patch_size", self.patch_size, MAX_PATCH_SIZE),
            ("embed_dim", self.embed_dim, MAX_EMBED_DIM),
            ("depth", self.depth, MAX_DEPTH),
            ("num_heads", self.num_heads, MAX_EMBED_DIM),
            ("template_size", self.template_size, MAX_CROP_SIZE),
            ("search_size", self.search_size, MAX_CROP_SIZE),
            ("head_channels", self.head_channels, MAX_CHANNELS),
            ("dcp_channels", self.dcp_channels, MAX_CHANNELS),
            ("mae_grid", self.mae_grid, MAX_MAE_GRID),
        ];
        for (key, value, max) in sizes {
            if value == 0 || value > max {
                return bad(
                    key,
                    format!("is {value}, expected 1 to {max} ({})", limits::why(key)),
                );
            }
        }
        let p = self.patch_size;
        if !self.template_size.is_multiple_of(p) || !self.search_size.is_multiple_of(p) {
            return bad(
                "patch_size",
                format!(
                    "is {p}: template_size ({}) and search_size ({}) must be multiples of it",
                    self.template_size, self.search_size
                ),
            );
        }
        let tokens = self.template_tokens() + self.search_tokens();
        if tokens > MAX_TOKENS {
            return bad(
                "search_size",
                format!(
                    "gives {tokens} tokens with template_size {} and patch_size {p}, expected at most {MAX_TOKENS} \
                     ({})",
                    self.template_size,
                    limits::why("tokens")
                ),
            );
        }
        if !self.embed_dim.is_multiple_of(self.num_heads) {
            return bad(
                "num_heads",
                format!(
                    "is {}: embed_dim ({}) must be divisible by it",
                    self.num_heads, self.embed_dim
                ),
            );
        }
        if !self.head_channels.is_multiple_of(8) {
            return bad(
                "head_channels",
                format!(
                    "is {}, expected a positive multiple of 8 (the head halves it three times)",
                    self.head_channels
                ),
            );
        }
        if !self.dcp_channels.is_multiple_of(16) {
            return bad(
                "dcp_channels",
                format!(
                    "is {}, expected a positive multiple of 16 (the fusion squeeze divides by 16)",
                    self.dcp_channels
                ),
            );
        }
        if !(0.0..1.0).contains(&self.drop_path_rate) {
            return bad(
                "drop_path_rate",
                format!("is {}, expected a number in [0, 1)", self.drop_path_rate),
            );
        }
        let hidden = self.embed_dim as f64 * self.mlp_ratio;
        if !(self.mlp_ratio.is_finite() && self.mlp_ratio > 0.0)
            || hidden.round() < 1.0
            || hidden.round() > MAX_MLP_HIDDEN as f64
        {
            return bad(
                "mlp_ratio",
                format!(
                    "is {}: with embed_dim {} the MLP would have {hidden} hidden units, expected 1 to {MAX_MLP_HIDDEN} \
                     ({})",
                    self.mlp_ratio,
                    self.embed_dim,
                    limits::why("mlp")
                ),
            );
        }
        Ok(())
    }
}

/// Upper bounds of the model's sizes. Each is far above any real ViT (the paper's DCPT-B: patch 16, width 768,
/// depth 12, MLP 3072, crops 128/256, 320 tokens; the largest published ViT, ViT-22B: width 6144, depth 48,
/// MLP 24576) and exists only to refuse a mistyped number before it allocates without end.
pub mod limits {
    pub const MAX_PATCH_SIZE: usize = 64;
    pub const MAX_EMBED_DIM: usize = 16_384;
    pub const MAX_DEPTH: usize = 256;
    pub const MAX_MLP_HIDDEN: usize = 65_536;
    pub const MAX_CROP_SIZE: usize = 2048;
    /// Template plus search tokens: attention stores tokens² scores per head and image.
    pub const MAX_TOKENS: usize = 16_384;
    pub const MAX_CHANNELS: usize = 8192;
    pub const MAX_MAE_GRID: usize = 256;

    /// The reason for a field's bound, for error messages.
    pub fn why(key: &str) -> &'static str {
        match key {
            "patch_size" => "the paper's model uses 16, ViTs 8 to 32",
            "embed_dim" | "num_heads" => {
                "the paper's model has width 768, the largest published ViT 6144"
            }
            "depth" => "the paper's model has 12 blocks, the largest published ViT 48",
            "template_size" | "search_size" => "the paper's crops are 128 and 256 pixels",
            "head_channels" | "dcp_channels" => "the paper's model uses 256 and 64",
            "mae_grid" => "the paper's MAE checkpoint carries a 14x14 grid",
            "tokens" => "the paper's model has 320; attention memory grows with their square",
            "mlp" => "the paper's model has 3072, the largest published ViT 24576",
            _ => "a bound far above any real model",
        }
    }
}

/// A configuration value out of its range: its key within its table and what was expected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{key}` {message}")]
pub struct InvalidField {
    pub key: String,
    pub message: String,
}

impl InvalidField {
    pub fn new(key: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            key: key.into(),
            message: message.into(),
        }
    }
}

/// How the tracker cuts its crops (SPEC §5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackerConfig {
    pub template_factor: f64,
    pub search_factor: f64,
}

impl TrackerConfig {
    /// Largest crop factor accepted: the paper uses 2 and 4; a crop a hundred times the target is a typo.
    pub const MAX_FACTOR: f64 = 100.0;

    /// Both factors finite, positive and at most [`Self::MAX_FACTOR`].
    pub fn validate(&self) -> std::result::Result<(), InvalidField> {
        for (key, value) in [
            ("template_factor", self.template_factor),
            ("search_factor", self.search_factor),
        ] {
            if !(value > 0.0 && value <= Self::MAX_FACTOR) {
                return Err(InvalidField::new(
                    key,
                    format!(
                        "is {value}, expected a number above 0 and at most {} (the crop's side over the target's; \
                         the paper uses 2 and 4)",
                        Self::MAX_FACTOR
                    ),
                ));
            }
        }
        Ok(())
    }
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
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct DcptConfig {
    #[serde(default)]
    pub model: ModelConfig,
    #[serde(default)]
    pub tracker: TrackerConfig,
    #[serde(flatten)]
    pub other: toml::Table,
    /// The text this was read from, so that the crates reading `other` can say on which line a key is.
    #[serde(skip)]
    source: Option<std::sync::Arc<str>>,
}

/// Two configurations are equal when they say the same, however the files were laid out.
impl PartialEq for DcptConfig {
    fn eq(&self, other: &Self) -> bool {
        self.model == other.model && self.tracker == other.tracker && self.other == other.other
    }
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
        let config_error = |message: String| ModelError::Config {
            path: origin.to_path_buf(),
            message,
        };
        let mut cfg: DcptConfig = toml::from_str(text).map_err(|e| config_error(e.to_string()))?;
        cfg.source = Some(text.into());
        if let Some(unknown) = cfg
            .other
            .keys()
            .find(|k| !Self::TABLES.contains(&k.as_str()))
        {
            return Err(config_error(format!(
                "{}unknown table or key `{unknown}` at the top level; expected one of `[{}]`",
                cfg.line_prefix(&[unknown]),
                Self::TABLES.join("]`, `[")
            )));
        }
        for (table, checked) in [
            ("model", cfg.model.validate()),
            ("tracker", cfg.tracker.validate()),
        ] {
            if let Err(e) = checked {
                return Err(config_error(format!(
                    "{}[{table}] {e}",
                    cfg.line_prefix(&[table, &e.key])
                )));
            }
        }
        Ok(cfg)
    }

    /// The 1-based line of the key at `path` (`["data", "flip_prob"]`, `["train", "prompt", "lr"]`) in the
    /// text this configuration was read from; `None` for a configuration made in code or a key not written.
    pub fn key_line(&self, path: &[&str]) -> Option<usize> {
        let text = self.source.as_deref()?;
        let doc = toml_edit::ImDocument::parse(text).ok()?;
        let mut table: &dyn toml_edit::TableLike = doc.as_table();
        let mut span = None;
        for (i, key) in path.iter().enumerate() {
            let (k, item) = table.get_key_value(key)?;
            span = k.span().or_else(|| item.span());
            if i + 1 < path.len() {
                table = item.as_table_like()?;
            }
        }
        let start = span?.start;
        Some(text.get(..start)?.matches('\n').count() + 1)
    }

    /// `"line N: "` for the key at `path` where it is known, else nothing: the start of an error message.
    pub fn line_prefix(&self, path: &[&str]) -> String {
        self.key_line(path)
            .map(|line| format!("line {line}: "))
            .unwrap_or_default()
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

    const TINY_MODEL: &str = "[model]\npatch_size = 16\nembed_dim = 64\ndepth = 4\nnum_heads = 4\nmlp_ratio = 4.0\n\
        template_size = 64\nsearch_size = 128\nhead_channels = 64\ndcp_channels = 16\nmae_grid = 14\n\
        drop_path_rate = 0.0\n";

    /// The tiny model with `key = value` in place of its line.
    fn tiny_with(key: &str, value: &str) -> String {
        TINY_MODEL
            .lines()
            .map(|l| {
                if l.split('=').next().map(str::trim) == Some(key) {
                    format!("{key} = {value}")
                } else {
                    l.to_string()
                }
            })
            .collect::<Vec<_>>()
            .join("\n")
    }

    #[test]
    fn sizes_beyond_any_real_vit_are_refused_with_key_line_and_reason() {
        parse(TINY_MODEL).unwrap();
        for (key, value, line) in [
            ("depth", "3000", 4),
            ("depth", "100000", 4),
            ("embed_dim", "4000000000", 3),
            ("patch_size", "1000", 2),
            ("search_size", "100000", 8),
            ("mae_grid", "100000", 11),
        ] {
            let msg = parse(&tiny_with(key, value)).unwrap_err().to_string();
            assert!(
                msg.contains("c.toml")
                    && msg.contains(&format!(
                        "line {line}: [model] `{key}` is {value}, expected 1 to"
                    ))
                    && msg.contains("paper"),
                "{key} = {value}: {msg}"
            );
        }
        // Tokens: patch 1 on the 128/64 crops is within every single bound but gives 20480 tokens.
        let msg = parse(&tiny_with("patch_size", "1"))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("20480 tokens"), "{msg}");
        let msg = parse(&tiny_with("mlp_ratio", "1e9"))
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("`mlp_ratio`") && msg.contains("hidden units"),
            "{msg}"
        );
    }

    #[test]
    fn a_zero_embed_dim_is_named_as_such() {
        let msg = parse(&tiny_with("embed_dim", "0")).unwrap_err().to_string();
        assert!(msg.contains("`embed_dim` is 0"), "{msg}");
    }

    #[test]
    fn every_numeric_field_is_range_checked_at_load() {
        for (key, value) in [
            ("mlp_ratio", "nan"),
            ("mlp_ratio", "-1.0"),
            ("mlp_ratio", "inf"),
            ("drop_path_rate", "nan"),
            ("drop_path_rate", "-0.1"),
            ("num_heads", "0"),
            ("num_heads", "3"),
            ("head_channels", "12"),
            ("dcp_channels", "8"),
            ("mae_grid", "0"),
        ] {
            let msg = parse(&tiny_with(key, value)).unwrap_err().to_string();
            assert!(
                msg.contains(&format!("[model] `{key}`")),
                "{key} = {value}: {msg}"
            );
        }
        for value in ["0.0", "nan", "-4.0", "inf", "1e300"] {
            let text =
                format!("{TINY_MODEL}[tracker]\ntemplate_factor = 2.0\nsearch_factor = {value}\n");
            let msg = parse(&text).unwrap_err().to_string();
            assert!(
                msg.contains("c.toml")
                    && msg.contains("line 15: [tracker] `search_factor` is")
                    && msg.contains("expected a number above 0"),
                "search_factor = {value}: {msg}"
            );
        }
    }

    #[test]
    fn key_lines_are_found_in_every_table_form() {
        let cfg =
            parse("[data]\nflip_prob = 0.5\n\n[train]\nseed = 1\n[train.prompt]\nlr = 1e-3\n")
                .unwrap();
        assert_eq!(cfg.key_line(&["data", "flip_prob"]), Some(2));
        assert_eq!(cfg.key_line(&["train", "seed"]), Some(5));
        assert_eq!(cfg.key_line(&["train", "prompt", "lr"]), Some(7));
        assert_eq!(cfg.key_line(&["train", "epochs"]), None);
        assert_eq!(DcptConfig::paper().key_line(&["model", "depth"]), None);
    }
}
