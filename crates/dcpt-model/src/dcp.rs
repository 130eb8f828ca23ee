//! The darkness clue prompter (DCP) block of SPEC §3: one per transformer layer, on the search map.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::ops::{sigmoid, Conv2d};
use dcpt_kernels::cpu::nhwc::{self, Map};
use dcpt_kernels::ops as fused;
use dcpt_kernels::ops::Activation;
use dcpt_kernels::Backend;
use dcpt_kernels::{Kernels, ModelOptions, Precision};

/// Convolution followed by a PReLU whose single slope is shared by all channels (`act.weight`, init 0.25).
#[derive(Debug, Clone)]
pub struct ConvBlock {
    conv: Conv2d,
    slope: Tensor,
}

impl ConvBlock {
    pub fn new(
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        kernels: Kernels,
        vb: VarBuilder,
    ) -> Result<Self> {
        let conv = Conv2d::new(
            in_channels,
            out_channels,
            kernel,
            (1, kernel / 2),
            kernels,
            vb.pp("conv"),
        )?;
        let slope = vb
            .pp("act")
            .get_with_hints(1, "weight", candle_nn::Init::Const(0.25))?;
        Ok(Self { conv, slope })
    }
}

impl ConvBlock {
    fn trainable(&self) -> bool {
        self.conv.trainable() || self.slope.track_op()
    }

    fn pack(&self, backend: Backend) -> Result<PackedConvBlock> {
        let slope = match fused::values(&self.slope)?[..] {
            [a] => a,
            _ => candle_core::bail!(
                "prelu: expected one shared slope, got {:?}",
                self.slope.dims()
            ),
        };
        Ok(PackedConvBlock {
            conv: self.conv.pack_nhwc(backend, None)?,
            slope,
        })
    }
}

impl Module for ConvBlock {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.conv.forward_prelu(xs, &self.slope)
    }
}

/// Whether the offset branch adds to (DCE, emphasise) or subtracts from (DCU, undermine) the code.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClueDirection {
    Emphasise,
    Undermine,
}

/// DCE / DCU: `Decoder(code ± Offset(code))`, `code = Encoder(x)`.
#[derive(Debug, Clone)]
pub struct DarknessClue {
    encoder: ConvBlock,
    offset: ConvBlock,
    decoder: ConvBlock,
    direction: ClueDirection,
}

impl DarknessClue {
    pub fn new(
        channels: usize,
        direction: ClueDirection,
        kernels: Kernels,
        vb: VarBuilder,
    ) -> Result<Self> {
        let half = channels / 2;
        Ok(Self {
            encoder: ConvBlock::new(channels, half, 3, kernels, vb.pp("conv_Encoder"))?,
            offset: ConvBlock::new(half, half, 3, kernels, vb.pp("conv_Offset"))?,
            decoder: ConvBlock::new(half, channels, 3, kernels, vb.pp("conv_Decoder"))?,
            direction,
        })
    }
}

impl Module for DarknessClue {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let code = self.encoder.forward(xs)?;
        let offset = self.offset.forward(&code)?;
        let shifted = match self.direction {
            ClueDirection::Emphasise => (code + offset)?,
            ClueDirection::Undermine => (code - offset)?,
        };
        self.decoder.forward(&shifted)
    }
}

impl DarknessClue {
    fn trainable(&self) -> bool {
        [&self.encoder, &self.offset, &self.decoder]
            .iter()
            .any(|b| b.trainable())
    }

    fn pack(&self, backend: Backend) -> Result<PackedClue> {
        Ok(PackedClue {
            encoder: self.encoder.pack(backend)?,
            offset: self.offset.pack(backend)?,
            decoder: self.decoder.pack(backend)?,
            direction: self.direction,
        })
    }
}

/// Channel attention (squeeze-excitation with a residual), then a 1×1 ConvBlock.
#[derive(Debug, Clone)]
pub struct Fusion {
    squeeze: Tensor,
    excite: Tensor,
    outlayer: ConvBlock,
}

impl Fusion {
    pub fn new(channels: usize, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        let reduced = channels / 16;
        let init = |fan_in: usize| {
            let bound = 1.0 / (fan_in as f64).sqrt();
            candle_nn::Init::Uniform {
                lo: -bound,
                up: bound,
            }
        };
        let squeeze =
            vb.pp("fc")
                .pp("0")
                .get_with_hints((reduced, channels), "weight", init(channels))?;
        let excite =
            vb.pp("fc")
                .pp("2")
                .get_with_hints((channels, reduced), "weight", init(reduced))?;
        let outlayer = ConvBlock::new(channels, channels, 1, kernels, vb.pp("outlayer"))?;
        Ok(Self {
            squeeze,
            excite,
            outlayer,
        })
    }
}

impl Module for Fusion {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (b, c, _, _) = xs.dims4()?;
        let pooled = xs.mean((2, 3))?; // (B, c)
        let hidden = pooled.matmul(&self.squeeze.t()?)?.relu()?;
        let weights = sigmoid(&hidden.matmul(&self.excite.t()?)?)?.reshape((b, c, 1, 1))?;
        let ys = (xs.broadcast_mul(&weights)? + xs)?;
        self.outlayer.forward(&ys)
    }
}

/// One DCP block (`prompt_blocks.{i}`): embed-dim map in, embed-dim prompt map out (back-projection, eq. 6).
#[derive(Debug, Clone)]
pub struct DcpBlock {
    conv0: Conv2d,
    fusion: Fusion,
    emphasise_in: DarknessClue,
    undermine: DarknessClue,
    alpha: ConvBlock,
    beta: ConvBlock,
    emphasise_residual: DarknessClue,
    conv4: Conv2d,
    /// The bf16 inference path: frozen weights packed once (see [`PackedDcp`]).
    packed: Option<std::sync::Arc<PackedDcp>>,
}

impl DcpBlock {
    /// In f32.
    pub fn new(
        embed_dim: usize,
        channels: usize,
        kernels: Kernels,
        vb: VarBuilder,
    ) -> Result<Self> {
        Self::with_options(embed_dim, channels, ModelOptions::fp32(kernels), vb)
    }

    /// In bf16 on the fused kernels, a block whose parameters are all frozen also packs them for
    /// [`PackedDcp`]; any other block runs the per-layer ops.
    pub fn with_options(
        embed_dim: usize,
        channels: usize,
        options: ModelOptions,
        vb: VarBuilder,
    ) -> Result<Self> {
        let kernels = options.kernels;
        let clue =
            |direction, name: &str| DarknessClue::new(channels, direction, kernels, vb.pp(name));
        let local = |name: &str| ConvBlock::new(channels, channels, 1, kernels, vb.pp(name));
        let mut block = Self {
            conv0: Conv2d::new(embed_dim, channels, 1, (1, 0), kernels, vb.pp("conv0"))?,
            fusion: Fusion::new(channels, kernels, vb.pp("fusion"))?,
            emphasise_in: clue(ClueDirection::Emphasise, "conv1_1")?,
            undermine: clue(ClueDirection::Undermine, "conv2")?,
            alpha: local("local_weight1_1")?,
            beta: local("local_weight2_1")?,
            emphasise_residual: clue(ClueDirection::Emphasise, "conv3")?,
            conv4: Conv2d::new(channels, embed_dim, 1, (1, 0), kernels, vb.pp("conv4"))?,
            packed: None,
        };
        if kernels == Kernels::Fused && options.precision == Precision::Bf16 && !block.trainable() {
            block.packed = Some(std::sync::Arc::new(block.pack(options.backend())?));
        }
        Ok(block)
    }

    fn trainable(&self) -> bool {
        self.conv0.trainable()
            || self.conv4.trainable()
            || fused::gradient_flows(&[&self.fusion.squeeze, &self.fusion.excite])
            || self.fusion.outlayer.trainable()
            || self.alpha.trainable()
            || self.beta.trainable()
            || [
                &self.emphasise_in,
                &self.undermine,
                &self.emphasise_residual,
            ]
            .iter()
            .any(|c| c.trainable())
    }

    /// The block's weights packed for `backend` (public for the kernel tests, which also pack for
    /// [`Backend::Fp32`] to check the position-major path against the per-layer ops in f32).
    pub fn pack(&self, backend: Backend) -> Result<PackedDcp> {
        let (reduced, channels) = self.fusion.squeeze.dims2()?;
        Ok(PackedDcp {
            embed_dim: self.conv0.weight().dim(1)?,
            channels,
            reduced,
            conv0: self.conv0.pack_nhwc(backend, None)?,
            squeeze: fused::values(&self.fusion.squeeze)?,
            excite: fused::values(&self.fusion.excite)?,
            fusion_out: self.fusion.outlayer.pack(backend)?,
            emphasise_in: self.emphasise_in.pack(backend)?,
            undermine: self.undermine.pack(backend)?,
            alpha: self.alpha.pack(backend)?,
            beta: self.beta.pack(backend)?,
            emphasise_residual: self.emphasise_residual.pack(backend)?,
            conv4: self.conv4.pack_nhwc(backend, None)?,
        })
    }
}

impl DcpBlock {
    /// The embed-dim-wide middle of the block, on the c-channel map after `conv0`, up to `conv4`'s input.
    fn core(&self, xs: &Tensor) -> Result<Tensor> {
        let xs = self.fusion.forward(xs)?;
        let emphasised = self.emphasise_in.forward(&xs)?; // H_E
        let undermined = self.undermine.forward(&emphasised)?; // H_U
        let residual = (self.alpha.forward(&xs)? - undermined)?;
        self.beta.forward(&emphasised)? + self.emphasise_residual.forward(&residual)?
    }

    /// `f2t(DCP(t2f(tokens)))` for (B, s·s, D) tokens; on the inference path the two layout changes are
    /// folded into the first and last (1×1) convolutions.
    pub fn forward_tokens(&self, tokens: &Tensor) -> Result<Tensor> {
        // One visible branch: the packed position-major path where nothing needs a gradient, the per-layer
        // ops (the reference) otherwise.
        if let Some(packed) = &self.packed {
            if !tokens.track_op() {
                return packed.forward_tokens(tokens);
            }
        }
        let ys = self.core(&self.conv0.forward_from_tokens(tokens)?)?;
        self.conv4.forward_to_tokens(&ys)
    }
}

impl Module for DcpBlock {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.conv4.forward(&self.core(&self.conv0.forward(xs)?)?)
    }
}

/// A ConvBlock packed for position-major maps.
struct PackedConvBlock {
    conv: nhwc::Conv,
    slope: f32,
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

struct PackedClue {
    encoder: PackedConvBlock,
    offset: PackedConvBlock,
    decoder: PackedConvBlock,
    direction: ClueDirection,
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
/// convolution an im2row GEMM on the AMX tiles (bf16 inputs, f32 accumulation) with weights packed once, the
/// squeeze-excitation, PReLUs and adds in f32 on the (s·s × c) maps between them. Computes what
/// [`DcpBlock::forward_tokens`] computes through candle ops, without the NCHW im2col copies, the per-op
/// tensors and thread wake-ups that made the 64-channel block overhead-bound; independent branches run side
/// by side on the two halves of the pool.
pub struct PackedDcp {
    embed_dim: usize,
    channels: usize,
    reduced: usize,
    conv0: nhwc::Conv,
    squeeze: Vec<f32>,
    excite: Vec<f32>,
    fusion_out: PackedConvBlock,
    emphasise_in: PackedClue,
    undermine: PackedClue,
    alpha: PackedConvBlock,
    beta: PackedConvBlock,
    emphasise_residual: PackedClue,
    conv4: nhwc::Conv,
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

    /// The squeeze-excitation of [`Fusion`] in place on each image's `positions` × c map:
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
                .map(|w| {
                    w.iter()
                        .zip(&pooled)
                        .map(|(a, b)| a * b)
                        .sum::<f32>()
                        .max(0.0)
                })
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
