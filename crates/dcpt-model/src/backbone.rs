//! The one-stream ViT backbone with darkness clue prompts injected into the search tokens (SPEC §2).

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::{ModelConfig, PromptConfig};
use crate::dcp::DcpBlock;
use crate::gates::{PromptFeatureGate, PromptGate};
use crate::ops::LayerNorm;
use crate::vit::{Block, DropPathScales, PatchEmbed, LAYER_NORM_EPS};
use dcpt_kernels::ops as fused;
use dcpt_kernels::{Kernels, ModelOptions, Precision};

/// The per-layer prompt machinery: DCP blocks, their input norms and the two kinds of gates.
#[derive(Debug, Clone)]
pub struct Prompter {
    blocks: Vec<DcpBlock>,
    norms: Vec<LayerNorm>,
    gates: Vec<PromptGate>,
    feature_gates: Vec<PromptFeatureGate>,
    switches: PromptConfig,
    kernels: Kernels,
}

impl Prompter {
    /// `options.precision` applies to the DCP blocks' convolutions; norms and gates run in f32.
    pub fn new(cfg: &ModelConfig, options: ModelOptions, vb: VarBuilder) -> Result<Self> {
        let (d, kernels) = (cfg.embed_dim, options.kernels);
        let blocks = (0..cfg.depth)
            .map(|i| {
                DcpBlock::with_options(d, cfg.dcp_channels, options, vb.pp("prompt_blocks").pp(i))
            })
            .collect::<Result<_>>()?;
        let norms = (0..cfg.depth)
            .map(|i| LayerNorm::new(d, LAYER_NORM_EPS, kernels, vb.pp("prompt_norms").pp(i)))
            .collect::<Result<_>>()?;
        let gates = (0..cfg.depth.saturating_sub(1))
            .map(|j| PromptGate::new(kernels, vb.pp("prompt_gates").pp(j)))
            .collect::<Result<_>>()?;
        let feature_gates = (0..cfg.depth)
            .map(|i| {
                PromptFeatureGate::new(cfg.search_tokens(), vb.pp("prompt_feature_gates").pp(i))
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            blocks,
            norms,
            gates,
            feature_gates,
            switches: cfg.prompt,
            kernels,
        })
    }

    /// The DCP blocks and the prompt norms frozen ([`DcpBlock::freeze`], [`LayerNorm::freeze`]).
    pub fn freeze(&self) -> Result<Self> {
        Ok(Self {
            blocks: self
                .blocks
                .iter()
                .map(DcpBlock::freeze)
                .collect::<Result<_>>()?,
            norms: self.norms.iter().map(LayerNorm::freeze).collect(),
            ..self.clone()
        })
    }

    /// The prompt of layer `layer` from its search tokens (B, Lx, D), mixed with the previous layer's prompt
    /// through the prompt↔prompt gate when GFA_pp is on.
    fn prompt(
        &self,
        layer: usize,
        search_tokens: &Tensor,
        previous: Option<&Tensor>,
    ) -> Result<Tensor> {
        let normed = self.norms[layer].forward(&search_tokens.contiguous()?)?;
        let prompt = self.blocks[layer].forward_tokens(&normed)?;
        match (previous, self.switches.gfa_pp) {
            (Some(previous), true) => self.gates[layer - 1].mix(&prompt, previous),
            _ => Ok(prompt),
        }
    }

    /// Adds the prompt to the search part of the tokens h (B, Lz + Lx, D), weighed per token by the
    /// prompt↔base gate when GFA_pb is on.
    fn inject(&self, layer: usize, h: &Tensor, lz: usize, prompt: &Tensor) -> Result<Tensor> {
        let gate = &self.feature_gates[layer];
        match self.kernels {
            Kernels::Fused => {
                fused::add_gated_tokens(h, lz, prompt, self.switches.gfa_pb.then(|| gate.logit()))
            }
            Kernels::Candle => {
                let n = h.dim(1)?;
                let prompt = if self.switches.gfa_pb {
                    gate.weigh(prompt)?
                } else {
                    prompt.clone()
                };
                let search = (h.narrow(1, lz, n - lz)? + prompt)?;
                Tensor::cat(&[&h.narrow(1, 0, lz)?, &search], 1)
            }
        }
    }
}

/// Tokens entering and leaving each block, recorded on request (for parity checks and `dcpt forward`).
#[derive(Debug, Clone, Default)]
pub struct BlockTrace {
    pub inputs: Vec<Tensor>,
    pub outputs: Vec<Tensor>,
}

#[derive(Debug, Clone)]
pub struct Backbone {
    patch_embed: PatchEmbed,
    pos_embed_z: Tensor,
    pos_embed_x: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
    prompter: Option<Prompter>,
    template_tokens: usize,
}

impl Backbone {
    /// The plain backbone; `options.precision` applies to the patch embedding, the ViT blocks and the DCP
    /// blocks (the prompt norms and gates run in f32). [`Self::freeze`] makes its inference form.
    pub fn new(cfg: &ModelConfig, options: ModelOptions, vb: VarBuilder) -> Result<Self> {
        let kernels = options.kernels;
        let d = cfg.embed_dim;
        let pos_init = candle_nn::Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        };
        // Carried by every checkpoint but not used by the tracker's forward: kept for round trips and as the
        // source of the positional embeddings at MAE initialisation.
        vb.get_with_hints((1, 1, d), "cls_token", candle_nn::Init::Const(0.0))?;
        vb.get_with_hints(
            (1, cfg.mae_grid * cfg.mae_grid + 1, d),
            "pos_embed",
            candle_nn::Init::Const(0.0),
        )?;
        let prompter = if cfg.prompt.dcp {
            // The authors' model builds a second patch embedding that its forward never calls.
            PatchEmbed::new(cfg, kernels, vb.pp("patch_embed_prompt"))?;
            Some(Prompter::new(cfg, options, vb.clone())?)
        } else {
            None
        };
        Ok(Self {
            patch_embed: PatchEmbed::with_options(cfg, options, vb.pp("patch_embed"))?,
            pos_embed_z: vb.get_with_hints(
                (1, cfg.template_tokens(), d),
                "pos_embed_z",
                pos_init,
            )?,
            pos_embed_x: vb.get_with_hints((1, cfg.search_tokens(), d), "pos_embed_x", pos_init)?,
            blocks: (0..cfg.depth)
                .map(|i| Block::new(cfg, options, vb.pp("blocks").pp(i)))
                .collect::<Result<_>>()?,
            norm: LayerNorm::new(d, LAYER_NORM_EPS, kernels, vb.pp("norm"))?,
            prompter,
            template_tokens: cfg.template_tokens(),
        })
    }

    /// Every layer frozen ([`crate::Dcpt::freeze`]), the patch embedding in `patch_precision` (training
    /// keeps it in f32, see [`crate::Dcpt::for_training`]).
    pub fn freeze(&self, patch_precision: Precision) -> Result<Self> {
        Ok(Self {
            patch_embed: self.patch_embed.freeze(patch_precision)?,
            blocks: self
                .blocks
                .iter()
                .map(Block::freeze)
                .collect::<Result<_>>()?,
            norm: self.norm.freeze(),
            prompter: self.prompter.as_ref().map(Prompter::freeze).transpose()?,
            ..self.clone()
        })
    }

    pub fn is_prompted(&self) -> bool {
        self.prompter.is_some()
    }

    /// Template tokens with their positional embedding: the part of the input that stays fixed over a sequence.
    pub fn embed_template(&self, template: &Tensor) -> Result<Tensor> {
        self.patch_embed
            .forward(template)?
            .broadcast_add(&self.pos_embed_z)
    }

    /// Runs the backbone on embedded template tokens (from [`Self::embed_template`]) and a search image.
    /// Returns the normalised tokens (B, Lz + Lx, D), template first.
    ///
    /// Each layer `i`: the prompter makes the prompt from the layer's search tokens (layer 0 from the patch
    /// tokens before their positional embedding, as the authors' code does), mixes it with the previous
    /// prompt and injects it into the search tokens; then block `i` runs.
    pub fn forward_embedded(
        &self,
        template_tokens: &Tensor,
        search: &Tensor,
        drop_path: Option<&[DropPathScales]>,
        mut trace: Option<&mut BlockTrace>,
    ) -> Result<Tensor> {
        let lz = self.template_tokens;
        let patch_tokens = self.patch_embed.forward(search)?;
        let (b, lx, d) = patch_tokens.dims3()?;
        let template_tokens = if template_tokens.dim(0)? == b {
            template_tokens.clone()
        } else {
            template_tokens.broadcast_as((b, lz, d))?.contiguous()?
        };
        let search_tokens = patch_tokens.broadcast_add(&self.pos_embed_x)?;
        let mut h = Tensor::cat(&[&template_tokens, &search_tokens], 1)?;
        let mut previous_prompt = None;
        for (i, block) in self.blocks.iter().enumerate() {
            if let Some(prompter) = &self.prompter {
                let source = if i == 0 {
                    patch_tokens.clone()
                } else {
                    h.narrow(1, lz, lx)?
                };
                let prompt = prompter.prompt(i, &source, previous_prompt.as_ref())?;
                h = prompter.inject(i, &h, lz, &prompt)?;
                previous_prompt = Some(prompt);
            }
            if let Some(t) = trace.as_deref_mut() {
                t.inputs.push(h.clone());
            }
            h = block.forward(&h, drop_path.map(|d| &d[i]))?;
            if let Some(t) = trace.as_deref_mut() {
                t.outputs.push(h.clone());
            }
        }
        self.norm.forward(&h)
    }

    pub fn forward(
        &self,
        template: &Tensor,
        search: &Tensor,
        drop_path: Option<&[DropPathScales]>,
        trace: Option<&mut BlockTrace>,
    ) -> Result<Tensor> {
        self.forward_embedded(&self.embed_template(template)?, search, drop_path, trace)
    }
}
