//! Which parameters each training stage updates, parameter counts and FLOPs.

use std::collections::BTreeMap;

use crate::config::ModelConfig;
use crate::tensors::{TensorKind, TensorSpec};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    /// Everything the forward uses trains; backbone parameters at the backbone lr multiplier.
    Foundation,
    /// Only the prompt machinery trains; the foundation is frozen (weights and BN statistics).
    Prompt,
}

impl std::str::FromStr for Stage {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "foundation" => Ok(Stage::Foundation),
            "prompt" => Ok(Stage::Prompt),
            other => Err(format!(
                "unknown stage `{other}` (expected `foundation` or `prompt`)"
            )),
        }
    }
}

impl std::fmt::Display for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Stage::Foundation => "foundation",
            Stage::Prompt => "prompt",
        })
    }
}

/// The tensors only a prompted model has: the prompt machinery, and the second patch embedding the authors
/// build and never call (so a foundation checkpoint lacks all of them).
pub fn is_prompt_tensor(name: &str) -> bool {
    [
        "backbone.prompt_blocks.",
        "backbone.prompt_norms.",
        "backbone.prompt_gates.",
        "backbone.prompt_feature_gates.",
        "backbone.patch_embed_prompt.",
    ]
    .iter()
    .any(|p| name.starts_with(p))
}

/// The prompt parameters proper, the paper's "3.03M trainable": the prompt tensors the forward uses.
pub fn is_prompt_parameter(name: &str) -> bool {
    is_prompt_tensor(name) && !is_unused_parameter(name)
}

/// Parameters stored in checkpoints that the forward never reads, so no stage trains them.
pub fn is_unused_parameter(name: &str) -> bool {
    name == "backbone.cls_token"
        || name == "backbone.pos_embed"
        || name.starts_with("backbone.patch_embed_prompt.")
}

pub fn is_trainable(stage: Stage, name: &str) -> bool {
    if TensorKind::of(name) == TensorKind::Buffer || is_unused_parameter(name) {
        return false;
    }
    match stage {
        Stage::Foundation => true,
        Stage::Prompt => is_prompt_parameter(name),
    }
}

/// Learning-rate multiplier of a trainable parameter: in the foundation stage the pretrained backbone learns
/// at `backbone_multiplier` (0.1 in the paper) of the head's rate.
pub fn lr_multiplier(stage: Stage, name: &str, backbone_multiplier: f64) -> f64 {
    match stage {
        Stage::Foundation if name.starts_with("backbone.") => backbone_multiplier,
        _ => 1.0,
    }
}

/// Parameter counts of a model description.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct ParameterCounts {
    /// All learnable parameters (BatchNorm buffers excluded), as PyTorch's `numel` over `parameters()`.
    pub total: usize,
    /// The prompt parameters proper.
    pub prompt: usize,
    pub buffers: usize,
    /// Per top-level module (`backbone.blocks`, `backbone.prompt_blocks`, `box_head`, ...).
    pub per_module: BTreeMap<String, usize>,
    pub trainable_foundation: usize,
    pub trainable_prompt: usize,
}

fn module_of(name: &str) -> String {
    let parts: Vec<&str> = name.split('.').collect();
    match parts.as_slice() {
        ["backbone", m, ..] => format!("backbone.{m}"),
        [top, ..] => top.to_string(),
        [] => String::new(),
    }
}

pub fn count_parameters(specs: &[TensorSpec]) -> ParameterCounts {
    let mut c = ParameterCounts {
        total: 0,
        prompt: 0,
        buffers: 0,
        per_module: BTreeMap::new(),
        trainable_foundation: 0,
        trainable_prompt: 0,
    };
    for s in specs {
        let n: usize = s.shape.iter().product();
        if s.kind == TensorKind::Buffer {
            c.buffers += n;
            continue;
        }
        c.total += n;
        *c.per_module.entry(module_of(&s.name)).or_default() += n;
        if is_prompt_parameter(&s.name) {
            c.prompt += n;
        }
        if is_trainable(Stage::Foundation, &s.name) {
            c.trainable_foundation += n;
        }
        if is_trainable(Stage::Prompt, &s.name) {
            c.trainable_prompt += n;
        }
    }
    c
}

/// Multiply-accumulates of one forward at batch 1, by part. FLOPs are twice these (one multiply, one add);
/// element-wise work (norms, softmax, GELU) is not counted, as in the usual profilers.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ForwardCost {
    pub patch_embed: u64,
    pub blocks: u64,
    pub prompts: u64,
    pub head: u64,
}

impl ForwardCost {
    pub fn macs(&self) -> u64 {
        self.patch_embed + self.blocks + self.prompts + self.head
    }
    pub fn flops(&self) -> u64 {
        2 * self.macs()
    }
}

pub fn forward_cost(cfg: &ModelConfig) -> ForwardCost {
    let d = cfg.embed_dim as u64;
    let lz = cfg.template_tokens() as u64;
    let lx = cfg.search_tokens() as u64;
    let n = lz + lx;
    let p = cfg.patch_size as u64;
    let hidden = cfg.mlp_hidden() as u64;
    let patch_embed = n * d * 3 * p * p;
    let per_block = n * d * 3 * d + n * d * d + 2 * n * d * hidden + 2 * n * n * d;
    let conv = |i: u64, o: u64, k: u64| lx * i * o * k * k;
    let c = cfg.dcp_channels as u64;
    let clue = conv(c, c / 2, 3) + conv(c / 2, c / 2, 3) + conv(c / 2, c, 3);
    let squeeze = 2 * c * (c / 16);
    let per_prompt =
        conv(d, c, 1) + squeeze + conv(c, c, 1) + 3 * clue + 2 * conv(c, c, 1) + conv(c, d, 1);
    let hc = cfg.head_channels as u64;
    let widths = [d, hc, hc / 2, hc / 4, hc / 8];
    let tower: u64 = (0..4)
        .map(|i| conv(widths[i], widths[i + 1], 3))
        .sum::<u64>()
        + conv(hc / 8, 1, 1);
    ForwardCost {
        patch_embed,
        blocks: cfg.depth as u64 * per_block,
        prompts: if cfg.prompt.dcp {
            cfg.depth as u64 * per_prompt
        } else {
            0
        },
        head: 2 * tower,
    }
}
