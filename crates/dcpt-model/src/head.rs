//! Corner head (SPEC §4): two conv towers for the top-left and bottom-right corner heat maps, soft-argmax.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::fused::{self, BatchNormInput, ChannelStats, Kernels};
use crate::ops::{softmax_last_dim, Conv2d};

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
    kernels: Kernels,
}

impl CornerHead {
    pub fn new(
        embed_dim: usize,
        channels: usize,
        grid: usize,
        image_size: usize,
        kernels: Kernels,
        vb: VarBuilder,
    ) -> Result<Self> {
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
            kernels,
        })
    }

    fn soft_argmax(&self, scores: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, _, h, w) = scores.dims4()?;
        let prob = softmax_last_dim(&scores.reshape((b, h * w))?)?;
        let x = prob.broadcast_mul(&self.coord_x)?.sum_keepdim(1)?;
        let y = prob.broadcast_mul(&self.coord_y)?.sum_keepdim(1)?;
        Ok(((x / self.image_size)?, (y / self.image_size)?))
    }

    /// `search_map`: (B, D, s, s).
    pub fn forward(&self, search_map: &Tensor, mode: BatchNormMode) -> Result<CornerPrediction> {
        let mut running_stats = Vec::new();
        let (score_map_tl, score_map_br) =
            if mode == BatchNormMode::Eval && self.kernels == Kernels::Fused {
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
