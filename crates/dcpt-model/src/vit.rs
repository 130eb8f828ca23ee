//! The ViT pieces of the one-stream backbone: patch embedding, attention, MLP, pre-norm block.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder};

use crate::config::ModelConfig;
use crate::ops::{softmax_last_dim, Conv2d, LayerNorm};

pub const LAYER_NORM_EPS: f64 = 1e-6;

/// Conv patch embedding (`patch_embed.proj`), flattened row-major to tokens.
#[derive(Debug, Clone)]
pub struct PatchEmbed {
    proj: Conv2d,
}

impl PatchEmbed {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let p = cfg.patch_size;
        Ok(Self {
            proj: Conv2d::new(3, cfg.embed_dim, p, p, 0, vb.pp("proj"))?,
        })
    }
}

impl Module for PatchEmbed {
    /// (B, 3, H, W) → (B, H/p · W/p, D).
    fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let map = self.proj.forward(images)?;
        crate::ops::map_to_tokens(&map)
    }
}

fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let bound = 1.0 / (in_dim as f64).sqrt();
    let weight = vb.get_with_hints(
        (out_dim, in_dim),
        "weight",
        candle_nn::Init::Uniform {
            lo: -bound,
            up: bound,
        },
    )?;
    let bias = vb.get_with_hints(out_dim, "bias", candle_nn::Init::Const(0.0))?;
    Ok(Linear::new(weight, Some(bias)))
}

#[derive(Debug, Clone)]
pub struct Attention {
    qkv: Linear,
    proj: Linear,
    num_heads: usize,
    scale: f64,
}

impl Attention {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.embed_dim;
        Ok(Self {
            qkv: linear(d, 3 * d, vb.pp("qkv"))?,
            proj: linear(d, d, vb.pp("proj"))?,
            num_heads: cfg.num_heads,
            scale: ((d / cfg.num_heads) as f64).powf(-0.5),
        })
    }
}

impl Module for Attention {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (b, n, d) = xs.dims3()?;
        let head_dim = d / self.num_heads;
        // (B, N, 3, heads, hd) → (3, B, heads, N, hd)
        let qkv = self
            .qkv
            .forward(xs)?
            .reshape((b, n, 3, self.num_heads, head_dim))?
            .permute((2, 0, 3, 1, 4))?;
        let q = (qkv.get(0)? * self.scale)?.contiguous()?;
        let k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        let scores = q.matmul(&k.t()?)?;
        let weights = softmax_last_dim(&scores)?;
        let out = weights.matmul(&v)?.transpose(1, 2)?.reshape((b, n, d))?;
        self.proj.forward(&out)
    }
}

#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.embed_dim;
        let h = cfg.mlp_hidden();
        Ok(Self {
            fc1: linear(d, h, vb.pp("fc1"))?,
            fc2: linear(h, d, vb.pp("fc2"))?,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc1.forward(xs)?.gelu_erf()?)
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
}

impl Block {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.embed_dim;
        Ok(Self {
            norm1: LayerNorm::new(d, LAYER_NORM_EPS, vb.pp("norm1"))?,
            attn: Attention::new(cfg, vb.pp("attn"))?,
            norm2: LayerNorm::new(d, LAYER_NORM_EPS, vb.pp("norm2"))?,
            mlp: Mlp::new(cfg, vb.pp("mlp"))?,
        })
    }

    pub fn forward(&self, xs: &Tensor, drop_path: Option<&DropPathScales>) -> Result<Tensor> {
        let attn = self.attn.forward(&self.norm1.forward(xs)?)?;
        let attn = match drop_path {
            Some(s) => attn.broadcast_mul(&s.attn)?,
            None => attn,
        };
        let xs = (xs + attn)?;
        let mlp = self.mlp.forward(&self.norm2.forward(&xs)?)?;
        let mlp = match drop_path {
            Some(s) => mlp.broadcast_mul(&s.mlp)?,
            None => mlp,
        };
        xs + mlp
    }
}
