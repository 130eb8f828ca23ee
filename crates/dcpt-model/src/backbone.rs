//! The one-stream ViT backbone with darkness clue prompts injected into the search tokens (SPEC §2).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::{ModelConfig, PromptConfig};
use crate::dcp::DcpBlock;
use crate::gates::{PromptFeatureGate, PromptGate};
use crate::kernels;
use crate::ops::LayerNorm;
use crate::vit::{Block, DropPathScales, PatchEmbed, LAYER_NORM_EPS};

/// The per-layer prompt machinery: DCP blocks, their input norms and the two kinds of gates.
#[derive(Debug, Clone)]
pub struct Prompter {
    blocks: Vec<DcpBlock>,
    norms: Vec<LayerNorm>,
    gates: Vec<PromptGate>,
    feature_gates: Vec<PromptFeatureGate>,
    switches: PromptConfig,
}

impl Prompter {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.embed_dim;
        let blocks = (0..cfg.depth)
            .map(|i| DcpBlock::new(d, cfg.dcp_channels, vb.pp("prompt_blocks").pp(i)))
            .collect::<Result<_>>()?;
        let norms = (0..cfg.depth)
            .map(|i| LayerNorm::new(d, LAYER_NORM_EPS, vb.pp("prompt_norms").pp(i)))
            .collect::<Result<_>>()?;
        let gates = (0..cfg.depth.saturating_sub(1))
            .map(|j| PromptGate::new(vb.pp("prompt_gates").pp(j)))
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
        })
    }

    /// Prompt of layer `i` from (already normalised) search tokens.
    fn prompt(&self, layer: usize, search_tokens: &Tensor) -> Result<Tensor> {
        self.blocks[layer].forward_tokens(search_tokens)
    }

    fn inject(&self, layer: usize, search_tokens: &Tensor, prompt: &Tensor) -> Result<Tensor> {
        if self.switches.gfa_pb {
            search_tokens + self.feature_gates[layer].weigh(prompt)?
        } else {
            search_tokens + prompt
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
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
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
            PatchEmbed::new(cfg, vb.pp("patch_embed_prompt"))?;
            Some(Prompter::new(cfg, vb.clone())?)
        } else {
            None
        };
        Ok(Self {
            patch_embed: PatchEmbed::new(cfg, vb.pp("patch_embed"))?,
            pos_embed_z: vb.get_with_hints(
                (1, cfg.template_tokens(), d),
                "pos_embed_z",
                pos_init,
            )?,
            pos_embed_x: vb.get_with_hints((1, cfg.search_tokens(), d), "pos_embed_x", pos_init)?,
            blocks: (0..cfg.depth)
                .map(|i| Block::new(cfg, vb.pp("blocks").pp(i)))
                .collect::<Result<_>>()?,
            norm: LayerNorm::new(d, LAYER_NORM_EPS, vb.pp("norm"))?,
            prompter,
            template_tokens: cfg.template_tokens(),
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
    pub fn forward_embedded(
        &self,
        template_tokens: &Tensor,
        search: &Tensor,
        drop_path: Option<&[DropPathScales]>,
        trace: Option<&mut BlockTrace>,
    ) -> Result<Tensor> {
        let lz = self.template_tokens;
        let mut search_tokens = self.patch_embed.forward(search)?;
        if kernels::usable(&[template_tokens, &search_tokens, &self.pos_embed_x]) {
            return self.forward_inference(template_tokens, search_tokens, drop_path, trace);
        }
        let mut previous_prompt = None;
        if let Some(prompter) = &self.prompter {
            let prompt = prompter.prompt(0, &prompter.norms[0].forward(&search_tokens)?)?;
            search_tokens = prompter.inject(0, &search_tokens, &prompt)?;
            previous_prompt = Some(prompt);
        }
        let search_tokens = search_tokens.broadcast_add(&self.pos_embed_x)?;
        let template_tokens = if template_tokens.dim(0)? == search_tokens.dim(0)? {
            template_tokens.clone()
        } else {
            template_tokens
                .broadcast_as((search_tokens.dim(0)?, lz, template_tokens.dim(2)?))?
                .contiguous()?
        };
        let mut h = Tensor::cat(&[&template_tokens, &search_tokens], 1)?;
        let mut trace = trace;
        for (i, block) in self.blocks.iter().enumerate() {
            if let (Some(prompter), true) = (&self.prompter, i >= 1) {
                let n = h.dim(1)?;
                let normed_search = prompter.norms[i].forward(&h.narrow(1, lz, n - lz)?)?;
                let mut prompt = prompter.prompt(i, &normed_search)?;
                if prompter.switches.gfa_pp {
                    if let Some(previous) = &previous_prompt {
                        prompt = prompter.gates[i - 1].mix(&prompt, previous)?;
                    }
                }
                let search_part = prompter.inject(i, &h.narrow(1, lz, n - lz)?, &prompt)?;
                h = Tensor::cat(&[&h.narrow(1, 0, lz)?, &search_part], 1)?;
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

    /// [`Self::forward_embedded`] on the inference kernels: the prompt mixing, gating and injection of each
    /// layer is one pass writing the next token sequence (no narrow/cat copies, no broadcast ops).
    fn forward_inference(
        &self,
        template_tokens: &Tensor,
        search_tokens: Tensor,
        drop_path: Option<&[DropPathScales]>,
        mut trace: Option<&mut BlockTrace>,
    ) -> Result<Tensor> {
        let lz = self.template_tokens;
        let gate_values = |prompter: &Prompter, i: usize| -> Result<Option<Vec<f32>>> {
            if prompter.switches.gfa_pb {
                Ok(Some(kernels::sigmoid_values(
                    prompter.feature_gates[i].logit(),
                )?))
            } else {
                Ok(None)
            }
        };
        let mut previous_prompt = None;
        let mut h = match &self.prompter {
            Some(prompter) => {
                let prompt = prompter.prompt(0, &prompter.norms[0].forward(&search_tokens)?)?;
                if !kernels::usable(&[&prompt, prompter.feature_gates[0].logit()]) {
                    // Prompts that train (the prompt stage): the composed, differentiable form.
                    let search_tokens = prompter
                        .inject(0, &search_tokens, &prompt)?
                        .broadcast_add(&self.pos_embed_x)?;
                    let template_tokens = template_tokens
                        .broadcast_as((search_tokens.dim(0)?, lz, template_tokens.dim(2)?))?
                        .contiguous()?;
                    previous_prompt = Some(prompt);
                    Tensor::cat(&[&template_tokens, &search_tokens], 1)?
                } else {
                    let gate = gate_values(prompter, 0)?;
                    let h = kernels::assemble_tokens(
                        template_tokens,
                        &search_tokens,
                        Some((&prompt, gate.as_deref())),
                        &self.pos_embed_x,
                    )?;
                    previous_prompt = Some(prompt);
                    h
                }
            }
            None => {
                kernels::assemble_tokens(template_tokens, &search_tokens, None, &self.pos_embed_x)?
            }
        };
        for (i, block) in self.blocks.iter().enumerate() {
            if let (Some(prompter), true) = (&self.prompter, i >= 1) {
                let n = h.dim(1)?;
                let normed_search = prompter.norms[i].forward(&h.narrow(1, lz, n - lz)?)?;
                let mut prompt = prompter.prompt(i, &normed_search)?;
                let frozen = kernels::usable(&[
                    &h,
                    &prompt,
                    prompter.gates[i - 1].logit(),
                    prompter.feature_gates[i].logit(),
                ]) && previous_prompt
                    .as_ref()
                    .is_none_or(|p| kernels::usable(&[p]));
                if !frozen {
                    if prompter.switches.gfa_pp {
                        if let Some(previous) = &previous_prompt {
                            prompt = prompter.gates[i - 1].mix(&prompt, previous)?;
                        }
                    }
                    let search_part = prompter.inject(i, &h.narrow(1, lz, n - lz)?, &prompt)?;
                    h = Tensor::cat(&[&h.narrow(1, 0, lz)?, &search_part], 1)?;
                    previous_prompt = Some(prompt);
                } else {
                    let mix = match (&previous_prompt, prompter.switches.gfa_pp) {
                        (Some(previous), true) => {
                            let g = kernels::sigmoid_values(prompter.gates[i - 1].logit())?;
                            Some((previous, g[0]))
                        }
                        _ => None,
                    };
                    let gate = gate_values(prompter, i)?;
                    let (next, mixed) = kernels::gfa_inject(&h, lz, &prompt, mix, gate.as_deref())?;
                    h = next;
                    previous_prompt = Some(mixed);
                }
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
