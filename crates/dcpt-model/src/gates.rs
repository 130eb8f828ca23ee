//! The two gated-feature-aggregation (GFA) gates of SPEC §2.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::ops::sigmoid;
use dcpt_kernels::ops as fused;
use dcpt_kernels::Kernels;

/// Initial logits of a fresh model: prompt↔prompt gates start closed (g ≈ 0, the new prompt is used as is),
/// prompt↔base gates start open (≈ 1, the prompt is added in full).
pub const PROMPT_GATE_INIT: f64 = -10.0;
pub const FEATURE_GATE_INIT: f64 = 10.0;

/// Prompt↔prompt gate (`prompt_gates.{j}`): one scalar mixing a layer's prompt with the previous layer's.
#[derive(Debug, Clone)]
pub struct PromptGate {
    logit: Tensor,
    kernels: Kernels,
}

impl PromptGate {
    pub fn new(kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            logit: vb.get_with_hints(1, "gate_logit", candle_nn::Init::Const(PROMPT_GATE_INIT))?,
            kernels,
        })
    }

    pub fn logit(&self) -> &Tensor {
        &self.logit
    }

    /// `(1 − g)·prompt + g·previous`.
    pub fn mix(&self, prompt: &Tensor, previous: &Tensor) -> Result<Tensor> {
        if self.kernels == Kernels::Fused {
            return fused::sigmoid_mix(prompt, previous, &self.logit);
        }
        let g = sigmoid(&self.logit)?;
        let one_minus_g = g.affine(-1.0, 1.0)?;
        prompt.broadcast_mul(&one_minus_g)? + previous.broadcast_mul(&g)?
    }
}

/// Prompt↔base gate (`prompt_feature_gates.{i}`): one logit per search token.
#[derive(Debug, Clone)]
pub struct PromptFeatureGate {
    logit: Tensor,
}

impl PromptFeatureGate {
    pub fn new(search_tokens: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            logit: vb.get_with_hints(
                search_tokens,
                "gate_logit",
                candle_nn::Init::Const(FEATURE_GATE_INIT),
            )?,
        })
    }

    pub fn logit(&self) -> &Tensor {
        &self.logit
    }

    /// `σ(logit)[token] · prompt` for a (B, N, D) prompt.
    pub fn weigh(&self, prompt: &Tensor) -> Result<Tensor> {
        let n = self.logit.dim(0)?;
        let g = sigmoid(&self.logit)?.reshape((1, n, 1))?;
        prompt.broadcast_mul(&g)
    }
}
