//! Corner head (SPEC §4): two conv towers for the top-left and bottom-right corner heat maps, soft-argmax.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::frozen::{HeadForm, PackedHead, PackedTower};
use crate::ops::Conv2d;
use dcpt_kernels::cpu::nhwc;
use dcpt_kernels::ops::{self as fused, BatchNormInput, ChannelStats};
use dcpt_kernels::Backend;
use dcpt_kernels::{Kernels, ModelOptions};

pub const BATCH_NORM_EPS: f64 = 1e-5;
pub const BATCH_NORM_MOMENTUM: f64 = 0.1;

/// Whether BatchNorm layers normalise with their running statistics or with the batch's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BatchNormMode {
    /// Running statistics (inference and the whole prompt stage).
    #[default]
    Eval,
    /// Batch statistics; the new running statistics are returned for the caller to store (foundation training).
    Train,
}

/// New running statistics of one BatchNorm layer after a training-mode forward.
#[derive(Debug, Clone)]
pub struct RunningStatsUpdate {
    /// Prefix of the layer, e.g. `box_head.conv1_tl.1`.
    pub layer: String,
    pub running_mean: Tensor,
    pub running_var: Tensor,
}

#[derive(Debug, Clone)]
pub struct BatchNorm2d {
    name: String,
    weight: Tensor,
    bias: Tensor,
    running_mean: Tensor,
    running_var: Tensor,
}

impl BatchNorm2d {
    pub fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(channels, "weight", candle_nn::Init::Const(1.0))?;
        let bias = vb.get_with_hints(channels, "bias", candle_nn::Init::Const(0.0))?;
        let running_mean =
            vb.get_with_hints(channels, "running_mean", candle_nn::Init::Const(0.0))?;
        let running_var =
            vb.get_with_hints(channels, "running_var", candle_nn::Init::Const(1.0))?;
        // Present in every checkpoint; only round trips need it.
        vb.get_with_hints_dtype(
            (),
            "num_batches_tracked",
            candle_nn::Init::Const(0.0),
            DType::I64,
        )?;
        Ok(Self {
            name: vb.prefix(),
            weight,
            bias,
            running_mean,
            running_var,
        })
    }

    /// The inference map `scale·y + shift` with the running statistics, as [`fused::conv2d_bn_relu`] folds it.
    fn folded(&self) -> Result<(Vec<f32>, Vec<f32>)> {
        let (w, b) = (fused::values(&self.weight)?, fused::values(&self.bias)?);
        let (mean, var) = (
            fused::values(&self.running_mean)?,
            fused::values(&self.running_var)?,
        );
        Ok(fused::fold_batch_norm(
            &w,
            &b,
            &mean,
            &var,
            BATCH_NORM_EPS as f32,
        ))
    }

    fn trainable(&self) -> bool {
        fused::gradient_flows(&[&self.weight, &self.bias])
    }

    /// New running statistics from a batch's (biased) statistics: momentum update with the unbiased variance.
    fn running_update(&self, stats: &ChannelStats, xs: &Tensor) -> Result<RunningStatsUpdate> {
        let (b, _, h, w) = xs.dims4()?;
        let n = (b * h * w) as f64;
        let c = stats.mean.len();
        let dev = self.running_mean.device();
        let mean = Tensor::from_vec(stats.mean.clone(), c, dev)?;
        let unbiased = (Tensor::from_vec(stats.var.clone(), c, dev)? * (n / (n - 1.0).max(1.0)))?;
        let m = BATCH_NORM_MOMENTUM;
        Ok(RunningStatsUpdate {
            layer: self.name.clone(),
            running_mean: ((&self.running_mean * (1.0 - m))? + (mean * m)?)?,
            running_var: ((&self.running_var * (1.0 - m))? + (unbiased * m)?)?,
        })
    }

    pub fn forward(
        &self,
        xs: &Tensor,
        mode: BatchNormMode,
    ) -> Result<(Tensor, Option<RunningStatsUpdate>)> {
        let c = xs.dim(1)?;
        let shape = (1, c, 1, 1);
        let (mean, var, update) = match mode {
            BatchNormMode::Eval => (self.running_mean.clone(), self.running_var.clone(), None),
            BatchNormMode::Train => {
                let (b, _, h, w) = xs.dims4()?;
                let n = (b * h * w) as f64;
                let mean = xs
                    .mean_keepdim(0)?
                    .mean_keepdim(2)?
                    .mean_keepdim(3)?
                    .flatten_all()?;
                let centred = xs.broadcast_sub(&mean.reshape(shape)?)?;
                let var = centred
                    .sqr()?
                    .mean_keepdim(0)?
                    .mean_keepdim(2)?
                    .mean_keepdim(3)?
                    .flatten_all()?;
                let unbiased = (var.detach() * (n / (n - 1.0).max(1.0)))?;
                let m = BATCH_NORM_MOMENTUM;
                let update = RunningStatsUpdate {
                    layer: self.name.clone(),
                    running_mean: ((&self.running_mean * (1.0 - m))? + (mean.detach() * m)?)?,
                    running_var: ((&self.running_var * (1.0 - m))? + (unbiased * m)?)?,
                };
                (mean, var, Some(update))
            }
        };
        let inv_std = (var + BATCH_NORM_EPS)?.sqrt()?.recip()?;
        let scale = (inv_std * &self.weight)?;
        let shift = (&self.bias - (&mean * &scale)?)?;
        let ys = xs
            .broadcast_mul(&scale.reshape(shape)?)?
            .broadcast_add(&shift.reshape(shape)?)?;
        Ok((ys, update))
    }
}

/// conv3×3 → BN → ReLU, named `<prefix>.0` (conv) and `<prefix>.1` (BN) as in the checkpoints.
#[derive(Debug, Clone)]
struct ConvBnRelu {
    conv: Conv2d,
    bn: BatchNorm2d,
}

impl ConvBnRelu {
    fn trainable(&self) -> bool {
        self.conv.trainable() || self.bn.trainable()
    }

    fn new(in_c: usize, out_c: usize, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            conv: Conv2d::new(in_c, out_c, 3, (1, 1), kernels, vb.pp("0"))?,
            bn: BatchNorm2d::new(out_c, vb.pp("1"))?,
        })
    }

    fn forward(
        &self,
        xs: &Tensor,
        mode: BatchNormMode,
        updates: &mut Vec<RunningStatsUpdate>,
    ) -> Result<Tensor> {
        let bn = &self.bn;
        match self.conv.kernels() {
            Kernels::Fused => {
                let (stride, padding) = self.conv.stride_padding();
                let input = BatchNormInput {
                    weight: &bn.weight,
                    bias: &bn.bias,
                    running_mean: &bn.running_mean,
                    running_var: &bn.running_var,
                    eps: BATCH_NORM_EPS,
                    batch_stats: mode == BatchNormMode::Train,
                };
                let (ys, stats) = fused::conv2d_bn_relu(
                    xs,
                    self.conv.weight(),
                    self.conv.bias(),
                    stride,
                    padding,
                    input,
                )?;
                if let Some(stats) = stats {
                    updates.push(bn.running_update(&stats, &ys)?);
                }
                Ok(ys)
            }
            Kernels::Candle => {
                let (ys, update) = bn.forward(&self.conv.forward(xs)?, mode)?;
                updates.extend(update);
                ys.relu()
            }
        }
    }
}

#[derive(Debug, Clone)]
struct CornerTower {
    layers: Vec<ConvBnRelu>,
    score: Conv2d,
}

impl CornerTower {
    fn new(
        in_c: usize,
        channels: usize,
        corner: &str,
        kernels: Kernels,
        vb: VarBuilder,
    ) -> Result<Self> {
        let widths = [in_c, channels, channels / 2, channels / 4, channels / 8];
        let layers = (0..4)
            .map(|i| {
                ConvBnRelu::new(
                    widths[i],
                    widths[i + 1],
                    kernels,
                    vb.pp(format!("conv{}_{corner}", i + 1)),
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let score = Conv2d::new(
            widths[4],
            1,
            1,
            (1, 0),
            kernels,
            vb.pp(format!("conv5_{corner}")),
        )?;
        Ok(Self { layers, score })
    }

    fn forward(
        &self,
        xs: &Tensor,
        mode: BatchNormMode,
        updates: &mut Vec<RunningStatsUpdate>,
    ) -> Result<Tensor> {
        let mut h = xs.clone();
        for layer in &self.layers {
            h = layer.forward(&h, mode, updates)?;
        }
        self.score.forward(&h)
    }
}

/// What the head produces for a batch.
#[derive(Debug, Clone)]
pub struct CornerPrediction {
    /// (B, 1, s, s) pre-softmax corner scores.
    pub score_map_tl: Tensor,
    pub score_map_br: Tensor,
    /// (B, 4) normalised (x_tl, y_tl, x_br, y_br).
    pub corners: Tensor,
    pub running_stats: Vec<RunningStatsUpdate>,
}

#[derive(Debug, Clone)]
pub struct CornerHead {
    top_left: CornerTower,
    bottom_right: CornerTower,
    /// (s·s,) column and row coordinates of each cell, in pixels of the search crop.
    coord_x: Tensor,
    coord_y: Tensor,
    image_size: f64,
    options: ModelOptions,
    /// In [`BatchNormMode::Eval`]: the per-layer ops, or, frozen ([`Self::freeze`]), both towers
    /// position-major with the BatchNorms folded in.
    form: HeadForm,
}

impl CornerHead {
    /// In f32.
    pub fn new(
        embed_dim: usize,
        channels: usize,
        grid: usize,
        image_size: usize,
        kernels: Kernels,
        vb: VarBuilder,
    ) -> Result<Self> {
        let options = ModelOptions::fp32(kernels);
        Self::with_options(embed_dim, channels, grid, image_size, options, vb)
    }

    /// The plain head on `options.kernels`, running its per-layer ops; [`Self::freeze`] packs it.
    pub fn with_options(
        embed_dim: usize,
        channels: usize,
        grid: usize,
        image_size: usize,
        options: ModelOptions,
        vb: VarBuilder,
    ) -> Result<Self> {
        let kernels = options.kernels;
        let stride = image_size as f32 / grid as f32;
        let xs: Vec<f32> = (0..grid * grid)
            .map(|k| (k % grid) as f32 * stride)
            .collect();
        let ys: Vec<f32> = (0..grid * grid)
            .map(|k| (k / grid) as f32 * stride)
            .collect();
        Ok(Self {
            top_left: CornerTower::new(embed_dim, channels, "tl", kernels, vb.clone())?,
            bottom_right: CornerTower::new(embed_dim, channels, "br", kernels, vb.clone())?,
            coord_x: Tensor::from_vec(xs, grid * grid, vb.device())?,
            coord_y: Tensor::from_vec(ys, grid * grid, vb.device())?,
            image_size: image_size as f64,
            options,
            form: HeadForm::Layers,
        })
    }

    /// The head frozen: on the fused kernels, a head whose parameters are all frozen folds its BatchNorms
    /// (running statistics) in and packs once, for [`BatchNormMode::Eval`] ([`PackedHead`]: bf16 on the AMX
    /// tiles, f32 otherwise); any other head keeps its per-layer ops.
    pub fn freeze(&self) -> Result<Self> {
        let options = self.options;
        let form = if options.kernels == Kernels::Fused && !self.trainable() {
            HeadForm::PositionMajor(std::sync::Arc::new(self.pack(options.backend())?))
        } else {
            self.form.clone()
        };
        Ok(Self {
            form,
            ..self.clone()
        })
    }

    fn trainable(&self) -> bool {
        [&self.top_left, &self.bottom_right]
            .iter()
            .any(|t| t.score.trainable() || t.layers.iter().any(ConvBnRelu::trainable))
    }

    /// The head's weights with the BatchNorms (running statistics) folded in, packed for `backend` (public
    /// for the kernel tests, which also pack for [`Backend::Fp32`]).
    pub fn pack(&self, backend: Backend) -> Result<PackedHead> {
        let towers = [&self.top_left, &self.bottom_right];
        // The towers' first layers read the same input: one GEMM with both sets of outputs gathers its
        // patches (the largest A of the head, 9·D wide) once.
        let (mut w, mut b, mut scale, mut shift) = (vec![], vec![], vec![], vec![]);
        let mut dims = towers[0].layers[0].conv.weight().dims4()?;
        for tower in towers {
            let first = &tower.layers[0];
            w.extend(fused::values(first.conv.weight())?);
            b.extend(fused::values(first.conv.bias())?);
            let (k, m) = first.bn.folded()?;
            scale.extend(k);
            shift.extend(m);
        }
        dims.0 *= 2;
        let (stride, padding) = towers[0].layers[0].conv.stride_padding();
        if stride != 1 {
            candle_core::bail!("corner head: packing needs stride-1 convolutions, got {stride}")
        }
        let first = nhwc::Conv::new(backend, &w, dims, &b, padding, Some((&scale, &shift)))
            .map_err(candle_core::Error::wrap)?;
        let pack_tower = |tower: &CornerTower| -> Result<PackedTower> {
            let layers = tower.layers[1..]
                .iter()
                .map(|l| {
                    let (k, m) = l.bn.folded()?;
                    l.conv.pack_nhwc(backend, Some((&k, &m)))
                })
                .collect::<Result<_>>()?;
            let score_bias = match fused::values(tower.score.bias())?[..] {
                [v] => v,
                _ => candle_core::bail!("corner head: the score layer must have one output"),
            };
            Ok(PackedTower {
                layers,
                score: fused::values(tower.score.weight())?,
                score_bias,
            })
        };
        Ok(PackedHead {
            embed_dim: dims.1,
            first,
            towers: [pack_tower(towers[0])?, pack_tower(towers[1])?],
        })
    }

    /// [`Self::forward`] on the search tokens (B, s·s, D): the packed position-major path where it applies
    /// (frozen, running statistics, nothing needs a gradient), the per-layer ops on `t2f(tokens)` otherwise.
    pub fn forward_tokens(&self, tokens: &Tensor, mode: BatchNormMode) -> Result<CornerPrediction> {
        match &self.form {
            HeadForm::PositionMajor(packed)
                if mode == BatchNormMode::Eval && !tokens.track_op() =>
            {
                let (tl, br) = packed.score_maps(tokens)?;
                self.predict(tl, br, Vec::new())
            }
            _ => self.forward(&fused::tokens_to_map(tokens)?.contiguous()?, mode),
        }
    }

    fn soft_argmax(&self, scores: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, _, h, w) = scores.dims4()?;
        let prob = dcpt_kernels::ops::softmax_last_dim(&scores.reshape((b, h * w))?)?;
        let x = prob.broadcast_mul(&self.coord_x)?.sum_keepdim(1)?;
        let y = prob.broadcast_mul(&self.coord_y)?.sum_keepdim(1)?;
        Ok(((x / self.image_size)?, (y / self.image_size)?))
    }

    /// `search_map`: (B, D, s, s).
    pub fn forward(&self, search_map: &Tensor, mode: BatchNormMode) -> Result<CornerPrediction> {
        let mut running_stats = Vec::new();
        let (score_map_tl, score_map_br) =
            if mode == BatchNormMode::Eval && self.options.kernels == Kernels::Fused {
                // Inference: the two towers are independent; running them side by side keeps both cores busy
                // through their small late layers, which one thread computes faster than two share.
                let (tl, br) = rayon::join(
                    || self.top_left.forward(search_map, mode, &mut Vec::new()),
                    || self.bottom_right.forward(search_map, mode, &mut Vec::new()),
                );
                (tl?, br?)
            } else {
                let tl = self
                    .top_left
                    .forward(search_map, mode, &mut running_stats)?;
                let br = self
                    .bottom_right
                    .forward(search_map, mode, &mut running_stats)?;
                (tl, br)
            };
        self.predict(score_map_tl, score_map_br, running_stats)
    }

    /// Corners from the two score maps.
    fn predict(
        &self,
        score_map_tl: Tensor,
        score_map_br: Tensor,
        running_stats: Vec<RunningStatsUpdate>,
    ) -> Result<CornerPrediction> {
        let (x_tl, y_tl) = self.soft_argmax(&score_map_tl)?;
        let (x_br, y_br) = self.soft_argmax(&score_map_br)?;
        let corners = Tensor::cat(&[x_tl, y_tl, x_br, y_br], 1)?;
        Ok(CornerPrediction {
            score_map_tl,
            score_map_br,
            corners,
            running_stats,
        })
    }
}

impl Module for CornerHead {
    fn forward(&self, search_map: &Tensor) -> Result<Tensor> {
        Ok(CornerHead::forward(self, search_map, BatchNormMode::Eval)?.corners)
    }
}
