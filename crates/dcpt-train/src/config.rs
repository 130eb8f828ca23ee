//! The `[train]` table of a configuration file: the recipe of each stage (SPEC §6).
//!
//! ```toml
//! [train]                 # keys here apply to both stages
//! seed = 1
//! [train.foundation]      # keys here override them for one stage
//! epochs = 300
//! [train.prompt]
//! epochs = 60
//! ```
//! Every key is optional; what is not given is the paper's value for that stage.

use dcpt_model::config::InvalidField;
use dcpt_model::{DcptConfig, Stage};
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};
use crate::loss::LossWeights;
use crate::optim::{AdamWConfig, StepDecay};

/// The resolved recipe of one stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub epochs: usize,
    /// Template/search pairs drawn per epoch.
    pub samples_per_epoch: usize,
    /// Pairs per forward pass.
    pub batch_size: usize,
    /// Forward passes whose gradients are summed before one optimiser step: the effective batch is
    /// `batch_size · grad_accum_steps` (the paper's 128 is reachable on one device as 32 × 4).
    pub grad_accum_steps: usize,
    /// Base learning rate (the head's; the backbone's is `lr · backbone_lr_multiplier` in the foundation stage).
    pub lr: f64,
    pub backbone_lr_multiplier: f64,
    /// 0-based epoch from which the learning rate is `lr · lr_gamma`.
    pub lr_drop_epoch: usize,
    pub lr_gamma: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Total gradient norm limit.
    pub grad_clip_norm: f64,
    /// Stochastic depth at the last block (linear from 0); `None` takes `[model] drop_path_rate`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drop_path_rate: Option<f64>,
    pub loss_weights: LossWeights,
    /// Seeds the data order and the stochastic-depth draws.
    pub seed: u64,
    /// Checkpoints kept in `RUN_DIR/checkpoints` (older ones are removed after a new one is written).
    pub keep_checkpoints: usize,
    /// Optimiser steps between plain-log lines (`--log-plain`); the JSONL log has every step.
    pub log_every: usize,
}

impl TrainConfig {
    /// The paper's recipe (SPEC §6) for `stage`.
    pub fn paper(stage: Stage) -> Self {
        let (epochs, lr_drop_epoch) = match stage {
            Stage::Foundation => (300, 240),
            Stage::Prompt => (60, 48),
        };
        Self {
            epochs,
            samples_per_epoch: 60_000,
            batch_size: 32,
            grad_accum_steps: 4,
            lr: 4e-4,
            backbone_lr_multiplier: 0.1,
            lr_drop_epoch,
            lr_gamma: 0.1,
            weight_decay: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            grad_clip_norm: 0.1,
            drop_path_rate: None,
            loss_weights: LossWeights::default(),
            seed: 42,
            keep_checkpoints: 2,
            log_every: 50,
        }
    }

    /// Largest batch (and accumulation count) accepted: the paper's is 32 × 4; one step of the paper's model at
    /// 4096 pairs would need hundreds of GB, so a larger number is a typo.
    pub const MAX_BATCH: usize = 4096;

    /// The recipe of `stage` from a configuration: paper values, then `[train]`, then `[train.<stage>]`. Every
    /// key of `[train]` and of both stage tables is checked (unknown, wrong type, out of range), and an error
    /// names the file, the line and the key.
    pub fn from_config(cfg: &DcptConfig, stage: Stage, origin: &str) -> Result<Self> {
        let err = |path: &[&str], message: String| TrainError::Config {
            origin: origin.to_string(),
            message: format!(
                "{}[{}] {message}",
                cfg.line_prefix(path),
                path[..path.len() - 1].join(".")
            ),
        };
        let paper = match toml::Table::try_from(Self::paper(stage)) {
            Ok(t) => t,
            Err(e) => {
                return Err(err(
                    &["train", ""],
                    format!("cannot represent the defaults: {e}"),
                ))
            }
        };
        // Every key each stage table may hold (`drop_path_rate` is left out of the defaults when unset).
        let known = |key: &str| paper.contains_key(key) || key == "drop_path_rate";
        let check = |table: &toml::Table, at: &[&str]| -> Result<()> {
            for (key, value) in table {
                let path: Vec<&str> = at.iter().copied().chain([key.as_str()]).collect();
                if !known(key) {
                    let mut expected: Vec<&str> = paper.keys().map(String::as_str).collect();
                    expected.push("drop_path_rate");
                    expected.sort_unstable();
                    return Err(err(
                        &path,
                        format!(
                            "unknown key `{key}`; expected one of {}",
                            expected.join(", ")
                        ),
                    ));
                }
                // One key at a time (the defaults fill the rest), so that a type error names its key and line.
                let mut single = paper.clone();
                single.insert(key.clone(), value.clone());
                toml::Value::Table(single)
                    .try_into::<Self>()
                    .map_err(|e| err(&path, format!("`{key}`: {}", e.message())))?;
            }
            Ok(())
        };
        let mut table = paper.clone();
        let mut origin_of: std::collections::BTreeMap<String, Vec<&str>> = Default::default();
        if let Some(train) = cfg.other.get("train") {
            let train = train
                .as_table()
                .ok_or_else(|| err(&["train", ""], "`train` must be a table".into()))?;
            let common: toml::Table = train
                .iter()
                .filter(|(k, _)| !matches!(k.as_str(), "foundation" | "prompt"))
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect();
            check(&common, &["train"])?;
            for (key, value) in common {
                origin_of.insert(key.clone(), vec!["train"]);
                table.insert(key, value);
            }
            for s in [Stage::Foundation, Stage::Prompt] {
                let name = s.to_string();
                let Some(value) = train.get(&name) else {
                    continue;
                };
                let stage_table = value.as_table().ok_or_else(|| {
                    err(
                        &["train", &name, ""],
                        format!("`train.{name}` must be a table"),
                    )
                })?;
                // The other stage's table is checked too: a misspelling there would surface only later.
                let at = ["train", name.as_str()];
                check(stage_table, &at)?;
                if s == stage {
                    for (key, value) in stage_table {
                        origin_of.insert(key.clone(), vec!["train", stage_name(stage)]);
                        table.insert(key.clone(), value.clone());
                    }
                }
            }
        }
        let resolved: Self = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| err(&["train", ""], e.message().to_string()))?;
        resolved.validate().map_err(|e| {
            let mut path = origin_of
                .get(e.key.split('.').next().unwrap_or_default())
                .cloned()
                .unwrap_or_else(|| vec!["train"]);
            path.extend(e.key.split('.'));
            err(&path, e.to_string())
        })?;
        Ok(resolved)
    }

    /// Every field in its range; the error names the field (`loss_weights.giou` for a nested one).
    pub fn validate(&self) -> std::result::Result<(), InvalidField> {
        let bad = |key: &str, message: String| Err(InvalidField::new(key, message));
        let counts = [
            ("epochs", self.epochs, usize::MAX),
            ("samples_per_epoch", self.samples_per_epoch, usize::MAX),
            ("batch_size", self.batch_size, Self::MAX_BATCH),
            ("grad_accum_steps", self.grad_accum_steps, Self::MAX_BATCH),
            ("keep_checkpoints", self.keep_checkpoints, usize::MAX),
            ("log_every", self.log_every, usize::MAX),
        ];
        for (key, v, max) in counts {
            if v == 0 {
                return bad(key, "must be at least 1".into());
            }
            if v > max {
                return bad(
                    key,
                    format!("is {v}, expected at most {max} (the paper's batch is 32 pairs × 4 accumulated)"),
                );
            }
        }
        if self.steps_per_epoch() == 0 {
            return bad(
                "samples_per_epoch",
                format!(
                    "({}) is smaller than one optimiser step's batch (batch_size {} × grad_accum_steps {})",
                    self.samples_per_epoch, self.batch_size, self.grad_accum_steps
                ),
            );
        }
        let positive = [
            ("lr", self.lr),
            ("eps", self.eps),
            ("lr_gamma", self.lr_gamma),
        ];
        for (key, v) in positive {
            if !(v > 0.0 && v.is_finite()) {
                return bad(key, format!("must be a positive number, got {v}"));
            }
        }
        // Clipping at +∞ is no clipping, which is allowed.
        if self.grad_clip_norm.is_nan() || self.grad_clip_norm <= 0.0 {
            return bad(
                "grad_clip_norm",
                format!("must be positive, got {}", self.grad_clip_norm),
            );
        }
        let non_negative = [
            ("backbone_lr_multiplier", self.backbone_lr_multiplier),
            ("weight_decay", self.weight_decay),
            ("loss_weights.giou", self.loss_weights.giou),
            ("loss_weights.l1", self.loss_weights.l1),
        ];
        for (key, v) in non_negative {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(key, format!("must be a number of at least 0, got {v}"));
            }
        }
        if self.loss_weights.giou + self.loss_weights.l1 == 0.0 {
            return bad("loss_weights", "are both 0: nothing would be learnt".into());
        }
        for (key, v) in [("beta1", self.beta1), ("beta2", self.beta2)] {
            if !(0.0..1.0).contains(&v) {
                return bad(key, format!("must be in [0, 1), got {v}"));
            }
        }
        if let Some(r) = self.drop_path_rate {
            if !(0.0..1.0).contains(&r) {
                return bad("drop_path_rate", format!("must be in [0, 1), got {r}"));
            }
        }
        Ok(())
    }

    /// Pairs per optimiser step.
    pub fn effective_batch(&self) -> usize {
        self.batch_size * self.grad_accum_steps
    }

    /// Optimiser steps per epoch; pairs left over after the last full step are not drawn.
    pub fn steps_per_epoch(&self) -> usize {
        self.samples_per_epoch / self.effective_batch().max(1)
    }

    pub fn total_steps(&self) -> u64 {
        (self.steps_per_epoch() * self.epochs) as u64
    }

    pub fn adamw(&self) -> AdamWConfig {
        AdamWConfig {
            beta1: self.beta1,
            beta2: self.beta2,
            eps: self.eps,
            weight_decay: self.weight_decay,
        }
    }

    pub fn schedule(&self) -> StepDecay {
        StepDecay {
            base_lr: self.lr,
            drop_epoch: self.lr_drop_epoch,
            gamma: self.lr_gamma,
        }
    }
}

fn stage_name(stage: Stage) -> &'static str {
    match stage {
        Stage::Foundation => "foundation",
        Stage::Prompt => "prompt",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn cfg(text: &str) -> DcptConfig {
        DcptConfig::from_toml_str(text, Path::new("test.toml")).unwrap()
    }

    #[test]
    fn paper_defaults_per_stage() {
        let empty = cfg("");
        let f = TrainConfig::from_config(&empty, Stage::Foundation, "t").unwrap();
        let p = TrainConfig::from_config(&empty, Stage::Prompt, "t").unwrap();
        assert_eq!((f.epochs, f.lr_drop_epoch), (300, 240));
        assert_eq!((p.epochs, p.lr_drop_epoch), (60, 48));
        assert_eq!(f.effective_batch(), 128);
        assert_eq!(f.steps_per_epoch(), 468);
        assert_eq!(f.loss_weights, LossWeights { giou: 2.0, l1: 5.0 });
    }

    #[test]
    fn stage_tables_override_common_keys() {
        let c = cfg("[train]\nseed = 7\nepochs = 3\n[train.prompt]\nepochs = 2\nlr = 1e-3\n");
        let f = TrainConfig::from_config(&c, Stage::Foundation, "t").unwrap();
        let p = TrainConfig::from_config(&c, Stage::Prompt, "t").unwrap();
        assert_eq!((f.seed, f.epochs, f.lr), (7, 3, 4e-4));
        assert_eq!((p.seed, p.epochs, p.lr), (7, 2, 1e-3));
    }

    #[test]
    fn bad_values_are_named() {
        let e =
            TrainConfig::from_config(&cfg("[train]\nbatch_sise = 3\n"), Stage::Prompt, "c.toml")
                .unwrap_err();
        assert!(
            e.to_string().contains("batch_sise") && e.to_string().contains("c.toml"),
            "{e}"
        );
        let e = TrainConfig::from_config(
            &cfg("[train]\nsamples_per_epoch = 10\n"),
            Stage::Prompt,
            "c",
        )
        .unwrap_err();
        assert!(
            e.to_string().contains("smaller than one optimiser step"),
            "{e}"
        );
        let e = TrainConfig::from_config(&cfg("[train.prompt]\nepochs = 0\n"), Stage::Prompt, "c")
            .unwrap_err();
        assert!(e.to_string().contains("`epochs` must be at least 1"), "{e}");
    }

    #[test]
    fn every_train_key_is_checked_with_file_line_and_key() {
        let err = |text: &str, stage| {
            TrainConfig::from_config(&cfg(text), stage, "c.toml")
                .unwrap_err()
                .to_string()
        };
        // Unknown keys, also in the table of the stage not being trained.
        let msg = err(
            "[train]\nseed = 1\n[train.foundation]\nepocs = 3\n",
            Stage::Prompt,
        );
        assert!(
            msg.contains("c.toml: line 4: [train.foundation] unknown key `epocs`; expected one of")
                && msg.contains("epochs"),
            "{msg}"
        );
        // A wrong type names its key and line.
        let msg = err("[train]\n\nlr = \"fast\"\n", Stage::Prompt);
        assert!(msg.contains("line 3: [train] `lr`"), "{msg}");
        // Ranges, each at the line where the value was given.
        for (text, line, key) in [
            ("[train]\nlr = nan\n", 2, "lr"),
            ("[train]\nlr = -1.0\n", 2, "lr"),
            ("[train]\neps = 0.0\n", 2, "eps"),
            ("[train]\nlr_gamma = inf\n", 2, "lr_gamma"),
            ("[train]\nweight_decay = -0.1\n", 2, "weight_decay"),
            (
                "[train]\nbackbone_lr_multiplier = nan\n",
                2,
                "backbone_lr_multiplier",
            ),
            ("[train]\nbeta2 = 1.0\n", 2, "beta2"),
            ("[train]\ngrad_clip_norm = nan\n", 2, "grad_clip_norm"),
            ("[train]\nbatch_size = 100000\n", 2, "batch_size"),
            (
                "[train]\nloss_weights = { giou = -1.0, l1 = 5.0 }\n",
                2,
                "loss_weights.giou",
            ),
            (
                "[train]\nseed = 1\n[train.prompt]\n\ndrop_path_rate = 1.5\n",
                5,
                "drop_path_rate",
            ),
            (
                "[train]\nepochs = 2\n[train.prompt]\nepochs = 0\n",
                4,
                "epochs",
            ),
        ] {
            let msg = err(text, Stage::Prompt);
            assert!(
                msg.contains(&format!("c.toml: line {line}: [train"))
                    && msg.contains(&format!("`{key}`")),
                "{text}: {msg}"
            );
        }
    }
}
