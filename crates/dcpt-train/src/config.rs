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

    /// The recipe of `stage` from a configuration: paper values, then `[train]`, then `[train.<stage>]`.
    pub fn from_config(cfg: &DcptConfig, stage: Stage, origin: &str) -> Result<Self> {
        let err = |message: String| TrainError::Config {
            origin: origin.to_string(),
            message,
        };
        let mut table = match toml::Table::try_from(Self::paper(stage)) {
            Ok(t) => t,
            Err(e) => return Err(err(format!("cannot represent the defaults: {e}"))),
        };
        if let Some(train) = cfg.other.get("train") {
            let train = train
                .as_table()
                .ok_or_else(|| err("`train` must be a table".into()))?;
            for (key, value) in train {
                match key.as_str() {
                    "foundation" | "prompt" => {
                        if !value.is_table() {
                            return Err(err(format!("`train.{key}` must be a table")));
                        }
                    }
                    _ => {
                        table.insert(key.clone(), value.clone());
                    }
                }
            }
            if let Some(stage_table) = train.get(&stage.to_string()).and_then(|v| v.as_table()) {
                for (key, value) in stage_table {
                    table.insert(key.clone(), value.clone());
                }
            }
        }
        let resolved: Self = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| err(e.message().to_string()))?;
        resolved.validate().map_err(err)?;
        Ok(resolved)
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        let positive = [
            ("epochs", self.epochs),
            ("samples_per_epoch", self.samples_per_epoch),
            ("batch_size", self.batch_size),
            ("grad_accum_steps", self.grad_accum_steps),
            ("keep_checkpoints", self.keep_checkpoints),
            ("log_every", self.log_every),
        ];
        for (name, v) in positive {
            if v == 0 {
                return Err(format!("`{name}` must be at least 1"));
            }
        }
        if self.steps_per_epoch() == 0 {
            return Err(format!(
                "samples_per_epoch ({}) is smaller than one optimiser step's batch (batch_size {} × grad_accum_steps {})",
                self.samples_per_epoch, self.batch_size, self.grad_accum_steps
            ));
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(format!("`lr` must be positive, got {}", self.lr));
        }
        if self.grad_clip_norm.is_nan() || self.grad_clip_norm <= 0.0 {
            return Err(format!(
                "`grad_clip_norm` must be positive, got {}",
                self.grad_clip_norm
            ));
        }
        if !(0.0..1.0).contains(&self.beta1) || !(0.0..1.0).contains(&self.beta2) {
            return Err("`beta1` and `beta2` must be in [0, 1)".into());
        }
        if let Some(r) = self.drop_path_rate {
            if !(0.0..1.0).contains(&r) {
                return Err(format!("`drop_path_rate` must be in [0, 1), got {r}"));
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
}
