//! The ViT pieces of the one-stream backbone: patch embedding, attention, MLP, pre-norm block.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::autograd;
use crate::config::ModelConfig;
use crate::kernels::{self, Epilogue};
use crate::ops::{softmax_last_dim, LayerNorm, Linear};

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
}

impl PatchEmbed {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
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
        })
    }
}

impl Module for PatchEmbed {
    /// (B, 3, H, W) → (B, H/p · W/p, D).
    fn forward(&self, images: &Tensor) -> Result<Tensor> {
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
        if kernels::usable(&[&patches, &weight, &self.bias]) {
            return kernels::linear(&patches, &weight, Some(&self.bias), Epilogue::None);
        }
        if autograd::usable(&[&patches, &weight, &self.bias]) {
            return autograd::linear(&patches, &weight, &self.bias);
        }
        patches
            .broadcast_matmul(&weight.t()?)?
            .broadcast_add(&self.bias)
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

impl Attention {
    /// Everything before the output projection: the heads' results concatenated, (B, N, D).
    fn heads(&self, xs: &Tensor) -> Result<Tensor> {
        let qkv = self.qkv.forward(xs)?;
        if kernels::usable(&[&qkv]) {
            // Inference: heads are read in place from the qkv projection, no permute or contiguous copies.
            return kernels::attention(&qkv, self.num_heads, self.scale as f32);
        }
        if autograd::usable(&[&qkv]) {
            return autograd::attention(&qkv, self.num_heads, self.scale as f32);
        }
        let (b, n, d) = xs.dims3()?;
        let head_dim = d / self.num_heads;
        // (B, N, 3, heads, hd) → (3, B, heads, N, hd)
        let qkv = qkv
            .reshape((b, n, 3, self.num_heads, head_dim))?
            .permute((2, 0, 3, 1, 4))?;
        let q = (qkv.get(0)? * self.scale)?.contiguous()?;
        let k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        let scores = q.matmul(&k.t()?)?;
        let weights = softmax_last_dim(&scores)?;
        weights.matmul(&v)?.transpose(1, 2)?.reshape((b, n, d))
    }
}

impl Module for Attention {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.proj.forward(&self.heads(xs)?)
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
        self.fc2.forward(&self.fc1.forward_act(xs, Epilogue::Gelu)?)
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
        if drop_path.is_none() {
            // Both residual additions fused into the GEMMs that end their branch (on the inference path;
            // each piece falls back to candle's differentiable ops when a gradient flows through it).
            let heads = self.attn.heads(&self.norm1.forward(xs)?)?;
            let xs = self.attn.proj.forward_residual(&heads, xs)?;
            let hidden = self
                .mlp
                .fc1
                .forward_act(&self.norm2.forward(&xs)?, Epilogue::Gelu)?;
            return self.mlp.fc2.forward_residual(&hidden, &xs);
        }
        let attn = self.attn.forward(&self.norm1.forward(xs)?)?;
        if let (Some(s), true) = (drop_path, autograd::usable(&[xs, &attn])) {
            let xs = autograd::residual_add(xs, &attn, Some(&s.attn))?;
            let mlp = self.mlp.forward(&self.norm2.forward(&xs)?)?;
            return autograd::residual_add(&xs, &mlp, Some(&s.mlp));
        }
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
