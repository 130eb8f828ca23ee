//! The darkness clue prompter (DCP) block of SPEC §3: one per transformer layer, on the search map.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::frozen::{DcpForm, PackedClue, PackedConvBlock, PackedDcp};
use crate::ops::{sigmoid, Conv2d};
use dcpt_kernels::ops as fused;
use dcpt_kernels::Backend;
use dcpt_kernels::{Kernels, ModelOptions};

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
    options: ModelOptions,
    /// The per-layer ops, or, frozen ([`Self::freeze`]), the whole block position-major.
    form: DcpForm,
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

    /// The plain block on `options.kernels`, running its per-layer ops; [`Self::freeze`] packs it.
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
        Ok(Self {
            conv0: Conv2d::new(embed_dim, channels, 1, (1, 0), kernels, vb.pp("conv0"))?,
            fusion: Fusion::new(channels, kernels, vb.pp("fusion"))?,
            emphasise_in: clue(ClueDirection::Emphasise, "conv1_1")?,
            undermine: clue(ClueDirection::Undermine, "conv2")?,
            alpha: local("local_weight1_1")?,
            beta: local("local_weight2_1")?,
            emphasise_residual: clue(ClueDirection::Emphasise, "conv3")?,
            conv4: Conv2d::new(channels, embed_dim, 1, (1, 0), kernels, vb.pp("conv4"))?,
            options,
            form: DcpForm::Layers,
        })
    }

    /// The block frozen: on the fused kernels, a block whose parameters are all frozen packs them once and
    /// runs position-major ([`PackedDcp`] on the precision's `dcp_backend`: the bf16 unit in bf16, f32 in
    /// the other precisions, where it also saves the NCHW im2col copies and the per-op tensors); any other
    /// block keeps its per-layer ops.
    pub fn freeze(&self) -> Result<Self> {
        let options = self.options;
        let form = if options.kernels == Kernels::Fused && !self.trainable() {
            DcpForm::PositionMajor(std::sync::Arc::new(
                self.pack(options.precision.dcp_backend())?,
            ))
        } else {
            self.form.clone()
        };
        Ok(Self {
            form,
            ..self.clone()
        })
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
        // One branch: the frozen position-major form where nothing needs a gradient, the per-layer ops (the
        // reference) otherwise.
        match &self.form {
            DcpForm::PositionMajor(packed) if !tokens.track_op() => packed.forward_tokens(tokens),
            _ => {
                let ys = self.core(&self.conv0.forward_from_tokens(tokens)?)?;
                self.conv4.forward_to_tokens(&ys)
            }
        }
    }
}

impl Module for DcpBlock {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.conv4.forward(&self.core(&self.conv0.forward(xs)?)?)
    }
}
