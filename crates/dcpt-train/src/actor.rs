//! The actor of pytracking/OSTrack: runs the network on one batch and evaluates the objective.
//!
//! It also decides what each stage trains. The model is built over the run's [`VarMap`]; in the prompt stage
//! every frozen tensor enters the model *detached* (the same storage, but not a variable), so the backward pass
//! neither tracks the frozen foundation nor produces gradients for it, and the optimiser is only ever given the
//! prompt parameters. Frozen values therefore cannot change: nothing writes to them.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use dcpt_model::head::RunningStatsUpdate;
use dcpt_model::params::{is_trainable, lr_multiplier};
use dcpt_model::{
    BatchNormMode, Dcpt, DropPathScales, ForwardOptions, ModelConfig, ModelOptions, Stage,
};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::error::{Result, TrainError};
use crate::loss::{box_loss, BoxLoss, LossWeights};
use crate::optim::TrainableParam;

/// One training batch: normalised crops and the search-crop boxes (normalised x, y, w, h).
#[derive(Debug, Clone)]
pub struct TrainBatch {
    /// (B, 3, Ht, Wt)
    pub template: Tensor,
    /// (B, 3, Hs, Ws)
    pub search: Tensor,
    /// (B, 4)
    pub search_boxes: Tensor,
}

impl TrainBatch {
    pub fn len(&self) -> usize {
        self.search_boxes.dims().first().copied().unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn to_device(&self, device: &Device) -> Result<Self> {
        Ok(Self {
            template: self.template.to_device(device)?,
            search: self.search.to_device(device)?,
            search_boxes: self.search_boxes.to_device(device)?,
        })
    }
}

/// Builds the model of `stage` over `varmap` and lists what the optimiser trains (sorted by name, so the
/// optimiser's order — and its checkpoint — does not depend on hash order).
///
/// `options` is the kernels, or the kernels and precision: in bf16 (mixed precision) the f32 variables stay
/// the master weights, and the block linears and attention multiply bf16 copies of their inputs, forward and
/// backward. The frozen foundation of the prompt stage is packed once here; weights that train are packed
/// from their current values at every step.
pub fn build_stage_model(
    cfg: &ModelConfig,
    varmap: &VarMap,
    stage: Stage,
    backbone_lr_multiplier: f64,
    device: &Device,
    options: impl Into<ModelOptions>,
) -> Result<(Dcpt, Vec<TrainableParam>)> {
    let options = options.into();
    options.check_device(device)?;
    let data = varmap
        .data()
        .lock()
        .map_err(|_| dcpt_model::ModelError::Lock)?;
    let mut tensors = HashMap::with_capacity(data.len());
    let mut trainable = Vec::new();
    for (name, var) in data.iter() {
        if is_trainable(stage, name) {
            trainable.push(TrainableParam {
                name: name.clone(),
                var: var.clone(),
                lr_multiplier: lr_multiplier(stage, name, backbone_lr_multiplier),
            });
            tensors.insert(name.clone(), var.as_tensor().clone());
        } else {
            tensors.insert(name.clone(), var.as_tensor().detach());
        }
    }
    drop(data);
    trainable.sort_by(|a, b| a.name.cmp(&b.name));
    if trainable.is_empty() {
        return Err(TrainError::Usage(format!(
            "the {stage} stage has nothing to train in this model (is the prompt machinery disabled in [model.prompt]?)"
        )));
    }
    let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
    let model = Dcpt::for_training(cfg, options, vb)?;
    Ok((model, trainable))
}

/// Stochastic-depth rate of each block: linear from 0 at the first to `rate` at the last (timm's
/// `torch.linspace(0, rate, depth)`).
pub fn drop_path_rates(depth: usize, rate: f64) -> Vec<f64> {
    match depth {
        0 => Vec::new(),
        1 => vec![0.0],
        _ => (0..depth)
            .map(|i| rate * i as f64 / (depth - 1) as f64)
            .collect(),
    }
}

/// Per-sample keep scales (0 or 1/keep) for both residual branches of every block, drawn from `rng` in a fixed
/// order (block by block, attention then MLP, sample by sample), as timm's `floor(keep + U(0,1)) / keep`.
pub fn draw_drop_path(
    rates: &[f64],
    batch: usize,
    rng: &mut ChaCha8Rng,
    device: &Device,
) -> Result<Vec<DropPathScales>> {
    let mut draw = |rate: f64| -> Result<Tensor> {
        let keep = 1.0 - rate;
        let scales: Vec<f32> = (0..batch)
            .map(|_| {
                let u: f64 = rng.random();
                if rate <= 0.0 || (keep + u).floor() >= 1.0 {
                    (1.0 / keep) as f32
                } else {
                    0.0
                }
            })
            .collect();
        Ok(Tensor::from_vec(scales, (batch, 1, 1), device)?)
    };
    rates
        .iter()
        .map(|&r| {
            Ok(DropPathScales {
                attn: draw(r)?,
                mlp: draw(r)?,
            })
        })
        .collect()
}

/// Network + objective for one stage.
pub struct Actor {
    model: Dcpt,
    stage: Stage,
    weights: LossWeights,
}

/// What one forward/loss produced.
pub struct ActorOutput {
    pub loss: BoxLoss,
    /// New BN running statistics (foundation stage only; empty in the prompt stage, whose BN is frozen).
    pub running_stats: Vec<RunningStatsUpdate>,
}

impl Actor {
    pub fn new(model: Dcpt, stage: Stage, weights: LossWeights) -> Self {
        Self {
            model,
            stage,
            weights,
        }
    }

    pub fn model(&self) -> &Dcpt {
        &self.model
    }

    pub fn stage(&self) -> Stage {
        self.stage
    }

    /// BatchNorm uses batch statistics only while the foundation trains; the prompt stage keeps the frozen
    /// foundation's running statistics.
    pub fn batch_norm_mode(&self) -> BatchNormMode {
        match self.stage {
            Stage::Foundation => BatchNormMode::Train,
            Stage::Prompt => BatchNormMode::Eval,
        }
    }

    pub fn forward(
        &self,
        batch: &TrainBatch,
        drop_path: Option<Vec<DropPathScales>>,
    ) -> Result<ActorOutput> {
        let options = ForwardOptions {
            batch_norm: self.batch_norm_mode(),
            drop_path,
            record_blocks: false,
        };
        let out = self
            .model
            .forward_with(&batch.template, &batch.search, &options)?;
        let loss = box_loss(&out.pred_boxes, &batch.search_boxes, self.weights)?;
        Ok(ActorOutput {
            loss,
            running_stats: out.running_stats,
        })
    }
}

/// Stores new BN running statistics in the varmap and counts the batch in `num_batches_tracked`.
pub fn apply_running_stats(varmap: &VarMap, updates: &[RunningStatsUpdate]) -> Result<()> {
    if updates.is_empty() {
        return Ok(());
    }
    let data = varmap
        .data()
        .lock()
        .map_err(|_| dcpt_model::ModelError::Lock)?;
    let get = |name: String| {
        data.get(&name)
            .ok_or_else(|| TrainError::Usage(format!("the model has no BatchNorm buffer `{name}`")))
    };
    for u in updates {
        get(format!("{}.running_mean", u.layer))?.set(&u.running_mean.detach())?;
        get(format!("{}.running_var", u.layer))?.set(&u.running_var.detach())?;
        let tracked = get(format!("{}.num_batches_tracked", u.layer))?;
        let next = (tracked.as_tensor().to_dtype(DType::F64)? + 1.0)?.to_dtype(tracked.dtype())?;
        tracked.set(&next)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn drop_path_rates_are_linear() {
        assert_eq!(drop_path_rates(1, 0.1), vec![0.0]);
        let r = drop_path_rates(5, 0.1);
        assert_eq!(r.len(), 5);
        assert_eq!(r[0], 0.0);
        assert!((r[4] - 0.1).abs() < 1e-15 && (r[2] - 0.05).abs() < 1e-15);
    }

    #[test]
    fn drop_path_scales_are_zero_or_inverse_keep_and_seeded() {
        let rates = [0.0, 0.5];
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let a = draw_drop_path(&rates, 64, &mut rng, &Device::Cpu).unwrap();
        let first = a[0].attn.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(first.iter().all(|&x| x == 1.0));
        let second = a[1].mlp.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(second.iter().all(|&x| x == 0.0 || x == 2.0));
        let kept = second.iter().filter(|&&x| x == 2.0).count();
        assert!((16..=48).contains(&kept), "{kept} of 64 kept at p = 0.5");
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let b = draw_drop_path(&rates, 64, &mut rng, &Device::Cpu).unwrap();
        assert_eq!(
            b[1].mlp.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            second
        );
    }
}
