//! The frozen forms of the layers: what [`Dcpt::freeze`](crate::Dcpt::freeze) makes from a trained network
//! for the parameters that track no gradient, once, and what the layers then hand to their ops.
//!
//! * [`LinearForm`]: how a linear layer's op reads its weight (as stored, packed once for the backend, int8
//!   codes quantised once, or repacked from the f32 master in every call while it trains in bf16).
//! * [`DcpForm`] and [`HeadForm`]: a DCP block and the corner head as their per-layer ops, or, frozen (bf16 or
//!   f32), as one position-major computation with the weights packed once ([`PackedDcp`]) and the BatchNorms
//!   folded in ([`PackedHead`]).
//!
//! Construction never makes these: a layer is built plain from its `VarBuilder`, and only the freeze step
//! (see [`crate::model::Dcpt::freeze`]) replaces a form.

use std::sync::Arc;

use candle_core::{Result, Tensor};

use crate::dcp::ClueDirection;
use dcpt_kernels::cpu::activation::relu;
use dcpt_kernels::cpu::nhwc::{self, Map};
use dcpt_kernels::ops::{self as fused, Activation, Int8Weight, LinearWeight, PackedWeight};
use dcpt_kernels::Backend;

/// How the fused linear op reads a layer's weight: chosen when the layer is built ([`Self::Stored`] in f32,
/// [`Self::Repacked`] in bf16) and, for a weight that tracks no gradient, replaced once by the freeze step
/// ([`Self::Packed`] in f32 and bf16, [`Self::Int8`] in int8).
#[derive(Debug, Clone)]
pub enum LinearForm {
    /// (N, K) as checkpoints store it (f32; and every weight on the candle kernels, which read it so).
    Stored,
    /// A weight that trains in bf16: packed from its f32 master in every call ([`LinearWeight::Repacked`]:
    /// mixed-precision training).
    Repacked(Backend),
    /// A frozen weight packed once for its backend: bf16 tiles on AMX; in f32, panels for the AVX2 and
    /// AVX-512 tiers' GEMM, or wᵀ for the `gemm` crate on the portable tier (`PackedB`).
    Packed(PackedWeight),
    /// A frozen weight in int8, quantised per output channel and packed once ([`fused::int8_linear`]).
    Int8(Int8Weight),
}

impl LinearForm {
    /// The form a layer is built with: stored in f32, repacked in every call in bf16.
    pub fn built(precision: dcpt_kernels::Precision) -> Self {
        match precision {
            dcpt_kernels::Precision::Fp32
            | dcpt_kernels::Precision::Int8
            | dcpt_kernels::Precision::Int8Bf16 => Self::Stored,
            dcpt_kernels::Precision::Bf16 => Self::Repacked(precision.backend()),
        }
    }

    /// The frozen form of the (N, K) `weight` (which tracks no gradient) for `precision`: packed once for
    /// the precision's backend (f32 or bf16), or quantised once (int8).
    pub fn frozen(weight: &Tensor, precision: dcpt_kernels::Precision) -> Result<Self> {
        Ok(match precision {
            dcpt_kernels::Precision::Bf16 | dcpt_kernels::Precision::Fp32 => {
                Self::Packed(PackedWeight::new(precision.backend(), weight)?)
            }
            dcpt_kernels::Precision::Int8 | dcpt_kernels::Precision::Int8Bf16 => {
                Self::Int8(Int8Weight::new(weight)?)
            }
        })
    }

    /// The weight as the op takes it; `weight` is the (N, K) tensor the form was made from.
    pub fn view<'a>(&'a self, weight: &'a Tensor) -> LinearWeight<'a> {
        match self {
            Self::Stored => LinearWeight::Stored(weight),
            Self::Repacked(backend) => LinearWeight::Repacked(weight, *backend),
            Self::Packed(p) => LinearWeight::Packed(p),
            // The f32 weight, for the f32 op; the int8 op takes [`Self::int8`].
            Self::Int8(_) => LinearWeight::Stored(weight),
        }
    }

    /// The int8 weight, where the layer was frozen in int8.
    pub fn int8(&self) -> Option<&Int8Weight> {
        match self {
            Self::Int8(q) => Some(q),
            _ => None,
        }
    }

    /// The packed weight, for the ops that feed its tiles directly (a LayerNorm or a GELU epilogue).
    pub fn packed(&self) -> Option<&PackedWeight> {
        match self {
            Self::Packed(p) => Some(p),
            _ => None,
        }
    }
}

/// What a DCP block runs: its per-layer ops, or, frozen, the whole block position-major.
#[derive(Debug, Clone, Default)]
pub enum DcpForm {
    #[default]
    Layers,
    PositionMajor(Arc<PackedDcp>),
}

/// What the corner head runs in [`BatchNormMode::Eval`](crate::head::BatchNormMode::Eval): its per-layer
/// ops, or, frozen, both towers position-major with the BatchNorms folded in.
#[derive(Debug, Clone, Default)]
pub enum HeadForm {
    #[default]
    Layers,
    PositionMajor(Arc<PackedHead>),
}

/// A ConvBlock packed for position-major maps.
pub(crate) struct PackedConvBlock {
    pub(crate) conv: nhwc::Conv,
    pub(crate) slope: f32,
}

impl PackedConvBlock {
    fn forward(&self, x: Map) -> Result<Vec<f32>> {
        let (oh, ow) = self.conv.out_size(x.h, x.w);
        let mut out = vec![0f32; x.batch * oh * ow * self.conv.out_channels()];
        self.conv
            .forward(x, &mut out, Activation::PRelu(self.slope))
            .map_err(candle_core::Error::wrap)?;
        Ok(out)
    }
}

pub(crate) struct PackedClue {
    pub(crate) encoder: PackedConvBlock,
    pub(crate) offset: PackedConvBlock,
    pub(crate) decoder: PackedConvBlock,
    pub(crate) direction: ClueDirection,
}

impl PackedClue {
    fn forward(&self, x: Map) -> Result<Vec<f32>> {
        let dims = (x.batch, x.h, x.w);
        let mut code = self.encoder.forward(x)?;
        let half = self.encoder.conv.out_channels();
        let offset = self.offset.forward(map(&code, dims, half))?;
        match self.direction {
            ClueDirection::Emphasise => code.iter_mut().zip(&offset).for_each(|(c, o)| *c += o),
            ClueDirection::Undermine => code.iter_mut().zip(&offset).for_each(|(c, o)| *c -= o),
        }
        self.decoder.forward(map(&code, dims, half))
    }
}

fn map(data: &[f32], (b, h, w): (usize, usize, usize), c: usize) -> Map<'_> {
    Map::new(data, (b, h, w, c))
}

/// A whole DCP block for inference on tokens (B, s·s, D), which are already a position-major map: every
/// convolution an im2row GEMM with weights packed once (bf16 on the AMX tiles, f32 accumulation; or in f32), the
/// squeeze-excitation, PReLUs and adds in f32 on the (s·s × c) maps between them. Computes what
/// [`DcpBlock::forward_tokens`](crate::dcp::DcpBlock::forward_tokens) computes through candle ops, without the NCHW im2col copies, the per-op
/// tensors and thread wake-ups that made the 64-channel block overhead-bound; independent branches run side
/// by side on the two halves of the pool.
pub struct PackedDcp {
    pub(crate) embed_dim: usize,
    pub(crate) channels: usize,
    pub(crate) reduced: usize,
    pub(crate) conv0: nhwc::Conv,
    pub(crate) squeeze: Vec<f32>,
    pub(crate) excite: Vec<f32>,
    pub(crate) fusion_out: PackedConvBlock,
    pub(crate) emphasise_in: PackedClue,
    pub(crate) undermine: PackedClue,
    pub(crate) alpha: PackedConvBlock,
    pub(crate) beta: PackedConvBlock,
    pub(crate) emphasise_residual: PackedClue,
    pub(crate) conv4: nhwc::Conv,
}

impl PackedDcp {
    /// `f2t(DCP(t2f(tokens)))` for (B, s·s, D) tokens.
    pub fn forward_tokens(&self, tokens: &Tensor) -> Result<Tensor> {
        let (b, l, d) = tokens.dims3()?;
        let s = (l as f64).sqrt().round() as usize;
        if s * s != l || d != self.embed_dim {
            candle_core::bail!(
                "dcp: expected (B, s·s, {}) tokens, got {:?}",
                self.embed_dim,
                tokens.dims()
            )
        }
        let out = fused::with(tokens, |x| self.forward(x, (b, s, s)))??;
        Tensor::from_vec(out, (b, l, d), tokens.device())
    }

    fn forward(&self, tokens: &[f32], dims: (usize, usize, usize)) -> Result<Vec<f32>> {
        let (b, h, w) = dims;
        let c = self.channels;
        let wrap = candle_core::Error::wrap;
        let mut x = vec![0f32; b * h * w * c];
        self.conv0
            .forward(
                Map::new(tokens, (b, h, w, self.embed_dim)),
                &mut x,
                Activation::None,
            )
            .map_err(wrap)?;
        self.excite_channels(&mut x, h * w);
        let xs = self.fusion_out.forward(map(&x, dims, c))?;
        let xs = map(&xs, dims, c);
        let (emphasised, alpha) =
            rayon::join(|| self.emphasise_in.forward(xs), || self.alpha.forward(xs));
        let (emphasised, mut residual) = (emphasised?, alpha?);
        let e = map(&emphasised, dims, c);
        let (undermined, out) = rayon::join(|| self.undermine.forward(e), || self.beta.forward(e));
        residual
            .iter_mut()
            .zip(&undermined?)
            .for_each(|(r, u)| *r -= u);
        let clue = self.emphasise_residual.forward(map(&residual, dims, c))?;
        let mut out = out?;
        out.iter_mut().zip(&clue).for_each(|(o, v)| *o += v);
        let mut tokens = vec![0f32; b * h * w * self.embed_dim];
        self.conv4
            .forward(map(&out, dims, c), &mut tokens, Activation::None)
            .map_err(wrap)?;
        Ok(tokens)
    }

    /// The squeeze-excitation of [`Fusion`](crate::dcp::Fusion) in place on each image's `positions` × c map:
    /// `x ← x·σ(E·relu(S·mean(x))) + x`.
    fn excite_channels(&self, x: &mut [f32], positions: usize) {
        let (c, r) = (self.channels, self.reduced);
        for image in x.chunks_exact_mut(positions * c) {
            let mut pooled = vec![0f32; c];
            for row in image.chunks_exact(c) {
                pooled.iter_mut().zip(row).for_each(|(p, v)| *p += v);
            }
            pooled.iter_mut().for_each(|p| *p /= positions as f32);
            let hidden: Vec<f32> = self
                .squeeze
                .chunks_exact(c)
                .map(|w| relu(w.iter().zip(&pooled).map(|(a, b)| a * b).sum::<f32>()))
                .collect();
            let weights: Vec<f32> = self
                .excite
                .chunks_exact(r)
                .map(|w| {
                    let z: f32 = w.iter().zip(&hidden).map(|(a, b)| a * b).sum();
                    fused::sigmoid(z)
                })
                .collect();
            for row in image.chunks_exact_mut(c) {
                row.iter_mut()
                    .zip(&weights)
                    .for_each(|(v, k)| *v = *v * k + *v);
            }
        }
    }
}

impl std::fmt::Debug for PackedDcp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "PackedDcp({}, {} → {} channels)",
            self.conv0.backend().name(),
            self.embed_dim,
            self.channels
        )
    }
}

pub(crate) struct PackedTower {
    /// conv2..conv4 with their BatchNorms folded in.
    pub(crate) layers: Vec<nhwc::Conv>,
    /// The 1×1 score layer's weights (one output): a dot product per position, in f32.
    pub(crate) score: Vec<f32>,
    pub(crate) score_bias: f32,
}

impl PackedTower {
    /// The (B·h·w) scores and their (h, w), from this tower's half of the shared first layer's output.
    fn forward(&self, first: Map) -> Result<(Vec<f32>, (usize, usize))> {
        let b = first.batch;
        // The previous layer's output (positions × channels) and its (h, w, c).
        let mut current: Option<(Vec<f32>, (usize, usize, usize))> = None;
        for layer in &self.layers {
            let x = match &current {
                Some((v, (h, w, c))) => Map::new(v, (b, *h, *w, *c)),
                None => first,
            };
            let (oh, ow) = layer.out_size(x.h, x.w);
            let mut out = vec![0f32; b * oh * ow * layer.out_channels()];
            layer
                .forward(x, &mut out, Activation::Relu)
                .map_err(candle_core::Error::wrap)?;
            current = Some((out, (oh, ow, layer.out_channels())));
        }
        let x = match &current {
            Some((v, (h, w, c))) => Map::new(v, (b, *h, *w, *c)),
            None => first,
        };
        if x.c != self.score.len() {
            candle_core::bail!(
                "corner head: score layer of {} inputs on {} channels",
                self.score.len(),
                x.c
            )
        }
        let scores = (0..x.positions())
            .map(|p| {
                let row = &x.data[p * x.ld..p * x.ld + x.c];
                self.score_bias + row.iter().zip(&self.score).map(|(a, w)| a * w).sum::<f32>()
            })
            .collect();
        Ok((scores, (x.h, x.w)))
    }
}

/// The corner head for inference on the search tokens (B, s·s, D), which are already a position-major map:
/// each conv + BatchNorm + ReLU an im2row GEMM (bf16 on the AMX tiles, f32 accumulation; or in f32) with the
/// BatchNorm folded into weights and bias, the two towers' first layers one GEMM over patches gathered once,
/// then the towers side by side. The same computation as the per-layer ops in [`BatchNormMode::Eval`](crate::head::BatchNormMode::Eval),
/// without the transposes and the NCHW im2col in f32.
pub struct PackedHead {
    pub(crate) embed_dim: usize,
    /// Both towers' first layers: outputs 0..C top-left, C..2C bottom-right.
    pub(crate) first: nhwc::Conv,
    pub(crate) towers: [PackedTower; 2],
}

impl PackedHead {
    /// The top-left and bottom-right score maps (B, 1, s, s) for (B, s·s, D) tokens.
    pub fn score_maps(&self, tokens: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, l, d) = tokens.dims3()?;
        let s = (l as f64).sqrt().round() as usize;
        if s * s != l || d != self.embed_dim {
            candle_core::bail!(
                "corner head: expected (B, s·s, {}) tokens, got {:?}",
                self.embed_dim,
                tokens.dims()
            )
        }
        let both = self.first.out_channels();
        let (oh, ow) = self.first.out_size(s, s);
        let mut first = vec![0f32; b * oh * ow * both];
        fused::with(tokens, |x| {
            self.first
                .forward(Map::new(x, (b, s, s, d)), &mut first, Activation::Relu)
        })?
        .map_err(candle_core::Error::wrap)?;
        let half = both / 2;
        let tower = |t: usize| {
            let x = Map::strided(&first[t * half..], (b, oh, ow, half), both);
            self.towers[t].forward(x)
        };
        let (tl, br) = rayon::join(|| tower(0), || tower(1));
        let map = |(v, (h, w)): (Vec<f32>, (usize, usize))| {
            Tensor::from_vec(v, (b, 1, h, w), tokens.device())
        };
        Ok((map(tl?)?, map(br?)?))
    }
}

impl std::fmt::Debug for PackedHead {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PackedHead({})", self.first.backend().name())
    }
}
