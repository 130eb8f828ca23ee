//! The whole tracker network: backbone + corner head.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::backbone::{Backbone, BlockTrace};
use crate::config::ModelConfig;
use crate::error::ModelError;
use crate::head::{BatchNormMode, CornerHead, RunningStatsUpdate};
use crate::vit::DropPathScales;
use dcpt_kernels::{Kernels, ModelOptions, Precision};

/// Options of one forward pass. The default is inference: BN running statistics, no stochastic depth.
#[derive(Debug, Clone, Default)]
pub struct ForwardOptions {
    pub batch_norm: BatchNormMode,
    /// One entry per block; the trainer draws them from its own seeded generator so runs are reproducible.
    pub drop_path: Option<Vec<DropPathScales>>,
    /// Keep every block's input and output tokens in [`DcptOutput::blocks`].
    pub record_blocks: bool,
}

#[derive(Debug, Clone)]
pub struct DcptOutput {
    /// (B, 1, 4) normalised (cx, cy, w, h) in search-crop coordinates.
    pub pred_boxes: Tensor,
    /// (B, 4) normalised (x1, y1, x2, y2), the form the loss uses.
    pub pred_corners: Tensor,
    pub score_map_tl: Tensor,
    pub score_map_br: Tensor,
    /// (B, Lz + Lx, D) after the final LayerNorm.
    pub backbone_out: Tensor,
    pub blocks: BlockTrace,
    /// New BN running statistics when the forward ran with [`BatchNormMode::Train`].
    pub running_stats: Vec<RunningStatsUpdate>,
}

#[derive(Debug, Clone)]
pub struct Dcpt {
    backbone: Backbone,
    box_head: CornerHead,
    cfg: ModelConfig,
    kernels: Kernels,
    precision: Precision,
}

impl Dcpt {
    /// The model on the default kernels for the VarBuilder's device ([`Kernels::default_for`]).
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        Self::with_kernels(cfg, Kernels::default_for(vb.device()), vb)
    }

    /// The model with every layer on `kernels`, in f32.
    pub fn with_kernels(cfg: &ModelConfig, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        Self::with_options(cfg, ModelOptions::fp32(kernels), vb)
    }

    /// The plain model on `options.kernels`, its matrix products (patch embedding, ViT blocks, DCP and head
    /// convolutions) in `options.precision`: every layer as built from `vb`, nothing packed. For inference
    /// follow it with [`Self::freeze`] (the checkpoint loaders do).
    pub fn with_options(cfg: &ModelConfig, options: ModelOptions, vb: VarBuilder) -> Result<Self> {
        cfg.validate()
            .map_err(|e| candle_core::Error::msg(format!("[model] {e}")))?;
        options.check_device(vb.device())?;
        Ok(Self {
            backbone: Backbone::new(cfg, options, vb.pp("backbone"))?,
            box_head: CornerHead::with_options(
                cfg.embed_dim,
                cfg.head_channels,
                cfg.search_grid(),
                cfg.search_size,
                options,
                vb.pp("box_head"),
            )?,
            cfg: cfg.clone(),
            kernels: options.kernels,
            precision: options.precision,
        })
    }

    /// The inference form of the network, made once from the trained one: every parameter that tracks no
    /// gradient gets its frozen form for the kernels and precision the model was built with — on the fused
    /// kernels a linear weight packed once for the backend (f32 panels on the AVX2 and AVX-512 tiers, wᵀ for
    /// the `gemm` crate on the portable one, the AMX tiles in bf16), the LayerNorms offered to the ops that
    /// normalise their own input, the patch embedding packed, and each fully frozen DCP block and the corner
    /// head (BatchNorms folded in) packed position-major ([`crate::frozen`]). Parameters that track a gradient
    /// keep their training form.
    pub fn freeze(&self) -> Result<Self> {
        self.freeze_with(self.precision)
    }

    /// The model for training on `options`: as [`Self::with_options`], then frozen ([`Self::freeze`]: the
    /// parameters that train keep their training form, the frozen foundation of the prompt stage gets its
    /// inference form), but the patch embedding stays f32. In the prompt stage it is frozen, so bf16 would
    /// pack it; but its output feeds the layer-0 prompt block directly, and its rounding tripled the prompt
    /// gradients' error in the one-step reference (8% → 25% relative), for about 1 ms of a 2 s step.
    pub fn for_training(cfg: &ModelConfig, options: ModelOptions, vb: VarBuilder) -> Result<Self> {
        Self::with_options(cfg, options, vb)?.freeze_with(Precision::Fp32)
    }

    fn freeze_with(&self, patch_precision: Precision) -> Result<Self> {
        Ok(Self {
            backbone: self.backbone.freeze(patch_precision)?,
            box_head: self.box_head.freeze()?,
            ..self.clone()
        })
    }

    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// Whether `template` and `search` are image batches this model can run: (B, 3, H, W) at the configured
    /// crop sizes, B at least 1. The forward checks the same; this gives the error as our own type.
    pub fn check_inputs(
        &self,
        template: &Tensor,
        search: &Tensor,
    ) -> std::result::Result<(), ModelError> {
        check_image_batch("template", template, self.cfg.template_size)?;
        check_image_batch("search", search, self.cfg.search_size)?;
        check_batches(template.dim(0)?, search.dim(0)?)
    }

    pub fn backbone(&self) -> &Backbone {
        &self.backbone
    }

    /// Inference forward on normalised template (B,3,Ht,Wt) and search (B,3,Hs,Ws) crops.
    pub fn forward(&self, template: &Tensor, search: &Tensor) -> Result<DcptOutput> {
        self.forward_with(template, search, &ForwardOptions::default())
    }

    pub fn forward_with(
        &self,
        template: &Tensor,
        search: &Tensor,
        options: &ForwardOptions,
    ) -> Result<DcptOutput> {
        dcpt_kernels::run_on_device(search.device(), || {
            check_image_batch("template", template, self.cfg.template_size)
                .map_err(candle_core::Error::wrap)?;
            let template_tokens = self.backbone.embed_template(template)?;
            self.forward_embedded_here(&template_tokens, search, options)
        })
    }

    /// Forward with template tokens embedded once per sequence by [`Backbone::embed_template`]. Both forwards
    /// run on a worker of the CPU's thread pool ([`dcpt_kernels::run_on_device`]).
    pub fn forward_embedded(
        &self,
        template_tokens: &Tensor,
        search: &Tensor,
        options: &ForwardOptions,
    ) -> Result<DcptOutput> {
        dcpt_kernels::run_on_device(search.device(), || {
            self.forward_embedded_here(template_tokens, search, options)
        })
    }

    fn forward_embedded_here(
        &self,
        template_tokens: &Tensor,
        search: &Tensor,
        options: &ForwardOptions,
    ) -> Result<DcptOutput> {
        check_image_batch("search", search, self.cfg.search_size)
            .and_then(|()| check_batches(template_tokens.dim(0)?, search.dim(0)?))
            .map_err(candle_core::Error::wrap)?;
        let mut trace = BlockTrace::default();
        let backbone_out = self.backbone.forward_embedded(
            template_tokens,
            search,
            options.drop_path.as_deref(),
            options.record_blocks.then_some(&mut trace),
        )?;
        let lz = self.cfg.template_tokens();
        let search_tokens = backbone_out.narrow(1, lz, self.cfg.search_tokens())?;
        let head = self
            .box_head
            .forward_tokens(&search_tokens, options.batch_norm)?;
        let pred_boxes = corners_to_cxcywh(&head.corners)?.unsqueeze(1)?;
        Ok(DcptOutput {
            pred_boxes,
            pred_corners: head.corners,
            score_map_tl: head.score_map_tl,
            score_map_br: head.score_map_br,
            backbone_out,
            blocks: trace,
            running_stats: head.running_stats,
        })
    }
}

/// `t` is (B, 3, size, size) with B ≥ 1: an empty batch would reach kernels that cannot run on nothing.
fn check_image_batch(
    name: &'static str,
    t: &Tensor,
    size: usize,
) -> std::result::Result<(), ModelError> {
    match t.dims() {
        [b, 3, h, w] if *b > 0 && *h == size && *w == size => Ok(()),
        found => Err(ModelError::InputShape {
            name,
            found: found.to_vec(),
            size,
        }),
    }
}

/// One template for all search images (it broadcasts), or one for each.
fn check_batches(template: usize, search: usize) -> std::result::Result<(), ModelError> {
    if template == 1 || template == search {
        Ok(())
    } else {
        Err(ModelError::BatchMismatch { template, search })
    }
}

/// (B, 4) x1,y1,x2,y2 → cx,cy,w,h.
pub fn corners_to_cxcywh(corners: &Tensor) -> Result<Tensor> {
    let x1 = corners.narrow(1, 0, 1)?;
    let y1 = corners.narrow(1, 1, 1)?;
    let x2 = corners.narrow(1, 2, 1)?;
    let y2 = corners.narrow(1, 3, 1)?;
    let cx = ((&x1 + &x2)? * 0.5)?;
    let cy = ((&y1 + &y2)? * 0.5)?;
    Tensor::cat(&[cx, cy, (x2 - x1)?, (y2 - y1)?], 1)
}
