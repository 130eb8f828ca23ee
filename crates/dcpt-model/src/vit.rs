//! The ViT pieces of the one-stream backbone: patch embedding, attention, MLP, pre-norm block.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::ModelConfig;
use crate::frozen::LinearForm;
use crate::ops::{linear, LayerNorm, Linear};
use dcpt_kernels::ops::{self as fused, Activation, PackedWeight};
use dcpt_kernels::{Kernels, ModelOptions, Precision};

pub const LAYER_NORM_EPS: f64 = 1e-6;

/// Conv patch embedding (`patch_embed.proj`), flattened row-major to tokens.
///
/// A stride-p, p×p convolution is a matmul over non-overlapping patches; computing it that way keeps the
/// backward pass on the GEMM path (candle's conv2d backward also computes a gradient for the image through a
/// slow direct kernel, ten times the cost of the whole forward at training sizes).
#[derive(Debug, Clone)]
pub struct PatchEmbed {
    /// (D, 3, p, p) as stored in checkpoints.
    weight: Tensor,
    bias: Tensor,
    patch: usize,
    kernels: Kernels,
    /// How the fused op reads the weight as (D, 3·p·p): as stored, or, frozen in bf16, packed once for the
    /// AMX tiles ([`Self::freeze`]).
    form: LinearForm,
}

impl PatchEmbed {
    /// In f32.
    pub fn new(cfg: &ModelConfig, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        Self::with_options(cfg, ModelOptions::fp32(kernels), vb)
    }

    /// The plain layer on `options.kernels`; the precision matters only to [`Self::freeze`].
    pub fn with_options(cfg: &ModelConfig, options: ModelOptions, vb: VarBuilder) -> Result<Self> {
        let (p, d) = (cfg.patch_size, cfg.embed_dim);
        let bound = 1.0 / ((3 * p * p) as f64).sqrt();
        let init = candle_nn::Init::Uniform {
            lo: -bound,
            up: bound,
        };
        let vb = vb.pp("proj");
        Ok(Self {
            weight: vb.get_with_hints((d, 3, p, p), "weight", init)?,
            bias: vb.get_with_hints(d, "bias", init)?,
            patch: p,
            kernels: options.kernels,
            form: LinearForm::Stored,
        })
    }

    /// The layer frozen for `precision`: on the fused kernels, a weight that tracks no gradient packed once
    /// for the precision's backend (the AMX tiles in bf16; in f32 and int8, where the patch embedding stays
    /// f32, the fp32 backend's layout); otherwise unchanged.
    pub fn freeze(&self, precision: Precision) -> Result<Self> {
        let form = if self.kernels == Kernels::Fused && !self.weight.track_op() {
            let (d, c, p, q) = self.weight.dims4()?;
            LinearForm::Packed(PackedWeight::new(
                precision.backend(),
                &self.weight.reshape((d, c * p * q))?,
            )?)
        } else {
            self.form.clone()
        };
        Ok(Self {
            form,
            ..self.clone()
        })
    }

    /// (B, 3, H, W) → (B, H/p · W/p, D).
    pub fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = images.dims4()?;
        let p = self.patch;
        let (gh, gw) = (h / p, w / p);
        let d = self.weight.dim(0)?;
        // (B, c, gh, p, gw, p) → (B, gh, gw, c, p, p): one row per patch, channels-then-pixels like the kernel.
        let patches = images
            .reshape((b, c, gh, p, gw, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((b, gh * gw, c * p * p))?;
        let weight = self.weight.reshape((d, c * p * p))?;
        match self.kernels {
            // Frozen: the packed weight (in bf16, `fused::linear` falls back to its f32 copy where a gradient
            // flows).
            Kernels::Fused => fused::linear(
                &patches,
                self.form.view(&weight),
                &self.bias,
                Activation::None,
            ),
            Kernels::Candle => patches
                .broadcast_matmul(&weight.t()?)?
                .broadcast_add(&self.bias),
        }
    }
}

#[derive(Debug, Clone)]
pub struct Attention {
    qkv: Linear,
    proj: Linear,
    num_heads: usize,
    scale: f64,
    kernels: Kernels,
    precision: Precision,
}

impl Attention {
    pub fn new(cfg: &ModelConfig, options: ModelOptions, vb: VarBuilder) -> Result<Self> {
        let d = cfg.embed_dim;
        Ok(Self {
            qkv: linear(d, 3 * d, options, vb.pp("qkv"))?,
            proj: linear(d, d, options, vb.pp("proj"))?,
            num_heads: cfg.num_heads,
            scale: ((d / cfg.num_heads) as f64).powf(-0.5),
            kernels: options.kernels,
            precision: options.precision,
        })
    }

    /// Everything before the output projection on `norm(x)`: the heads' results concatenated, (B, N, D). The
    /// LayerNorm writes the `qkv` GEMM's bf16 operand directly where the projection is packed and nothing
    /// needs a gradient.
    fn heads_normed(&self, norm: &LayerNorm, xs: &Tensor) -> Result<Tensor> {
        if let (Some(ln), Some(qkv), false) = (norm.fused_parts(), self.qkv.packed(), xs.track_op())
        {
            let qkv = fused::layer_norm_linear(xs, ln, qkv)?;
            return self.heads_of(&qkv, xs.dims3()?);
        }
        if let (Some(ln), Some(qkv), false) = (norm.fused_parts(), self.qkv.int8(), xs.track_op()) {
            let qkv = fused::int8_layer_norm_linear(xs, ln, qkv)?;
            return self.heads_of(&qkv, xs.dims3()?);
        }
        self.heads(&norm.forward(xs)?)
    }

    /// Everything before the output projection: the heads' results concatenated, (B, N, D).
    fn heads(&self, xs: &Tensor) -> Result<Tensor> {
        let qkv = self.qkv.forward(xs)?;
        self.heads_of(&qkv, xs.dims3()?)
    }

    /// The heads from the `qkv` projection of (B, N, D) tokens.
    fn heads_of(&self, qkv: &Tensor, (b, n, d): (usize, usize, usize)) -> Result<Tensor> {
        if self.kernels == Kernels::Fused {
            return fused::attention_with(qkv, self.num_heads, self.scale as f32, self.precision);
        }
        dcpt_kernels::ops::attention_composed(qkv, self.num_heads, self.scale, (b, n, d))
    }

    pub fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.proj.forward(&self.heads(xs)?)
    }

    /// Both projections frozen ([`Linear::freeze`]).
    pub fn freeze(&self) -> Result<Self> {
        Ok(Self {
            qkv: self.qkv.freeze()?,
            proj: self.proj.freeze()?,
            ..self.clone()
        })
    }
}

#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    pub fn new(cfg: &ModelConfig, options: ModelOptions, vb: VarBuilder) -> Result<Self> {
        let d = cfg.embed_dim;
        let h = cfg.mlp_hidden();
        Ok(Self {
            fc1: linear(d, h, options, vb.pp("fc1"))?,
            fc2: linear(h, d, options, vb.pp("fc2"))?,
        })
    }

    /// Both layers frozen ([`Linear::freeze`]).
    pub fn freeze(&self) -> Result<Self> {
        Ok(Self {
            fc1: self.fc1.freeze()?,
            fc2: self.fc2.freeze()?,
        })
    }

    fn hidden(&self, xs: &Tensor) -> Result<Tensor> {
        self.fc1.forward_act(xs, Activation::Gelu)
    }

    pub fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.hidden(xs)?)
    }

    /// `x + fc2(gelu(fc1(norm(x))))`: in one packed op (the LayerNorm writing fc1's bf16 tiles, fc1's
    /// epilogue writing fc2's) where both layers are packed and nothing needs a gradient; composed otherwise.
    pub fn forward_norm_residual(&self, norm: &LayerNorm, xs: &Tensor) -> Result<Tensor> {
        if let (Some(ln), Some(fc1), Some(fc2)) =
            (norm.fused_parts(), self.fc1.packed(), self.fc2.packed())
        {
            if !xs.track_op() {
                return fused::layer_norm_mlp_residual(xs, ln, fc1, fc2);
            }
        }
        if let (Some(ln), Some(fc1), Some(fc2)) =
            (norm.fused_parts(), self.fc1.int8(), self.fc2.int8())
        {
            if !xs.track_op() {
                return fused::int8_layer_norm_mlp_residual(xs, ln, fc1, fc2);
            }
        }
        self.fc2
            .forward_residual(&self.hidden(&norm.forward(xs)?)?, xs)
    }
}

/// Per-sample keep/scale factors for the two residual branches of one block during training
/// (stochastic depth): each is (B, 1, 1) holding 0 or 1/keep_probability.
#[derive(Debug, Clone)]
pub struct DropPathScales {
    pub attn: Tensor,
    pub mlp: Tensor,
}

#[derive(Debug, Clone)]
pub struct Block {
    norm1: LayerNorm,
    attn: Attention,
    norm2: LayerNorm,
    mlp: Mlp,
    kernels: Kernels,
}

impl Block {
    pub fn new(cfg: &ModelConfig, options: ModelOptions, vb: VarBuilder) -> Result<Self> {
        let d = cfg.embed_dim;
        let kernels = options.kernels;
        Ok(Self {
            norm1: LayerNorm::new(d, LAYER_NORM_EPS, kernels, vb.pp("norm1"))?,
            attn: Attention::new(cfg, options, vb.pp("attn"))?,
            norm2: LayerNorm::new(d, LAYER_NORM_EPS, kernels, vb.pp("norm2"))?,
            mlp: Mlp::new(cfg, options, vb.pp("mlp"))?,
            kernels,
        })
    }

    /// The block frozen: its norms and linear layers ([`LayerNorm::freeze`], [`Linear::freeze`]).
    pub fn freeze(&self) -> Result<Self> {
        Ok(Self {
            norm1: self.norm1.freeze(),
            attn: self.attn.freeze()?,
            norm2: self.norm2.freeze(),
            mlp: self.mlp.freeze()?,
            kernels: self.kernels,
        })
    }

    /// `x + scale·branch`, with one scale per sample (stochastic depth).
    fn scaled_residual(&self, xs: &Tensor, branch: &Tensor, scale: &Tensor) -> Result<Tensor> {
        match self.kernels {
            Kernels::Fused => fused::residual_add(xs, branch, Some(scale)),
            Kernels::Candle => xs + branch.broadcast_mul(scale)?,
        }
    }

    /// `x + attn(norm1(x))`, then `+ mlp(norm2(·))`; each residual addition is fused into the GEMM that ends
    /// its branch unless stochastic depth scales the branch.
    pub fn forward(&self, xs: &Tensor, drop_path: Option<&DropPathScales>) -> Result<Tensor> {
        let heads = self.attn.heads_normed(&self.norm1, xs)?;
        let xs = match drop_path {
            None => self.attn.proj.forward_residual(&heads, xs)?,
            Some(s) => self.scaled_residual(xs, &self.attn.proj.forward(&heads)?, &s.attn)?,
        };
        match drop_path {
            None => self.mlp.forward_norm_residual(&self.norm2, &xs),
            Some(s) => {
                let branch = self.mlp.forward(&self.norm2.forward(&xs)?)?;
                self.scaled_residual(&xs, &branch, &s.mlp)
            }
        }
    }
}
