//! Small numeric building blocks shared by the modules. Each picks candle's fused kernel when no gradient
//! flows through it (inference), and a composed, differentiable form when one does (training).

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

/// LayerNorm with weight and bias, eps as configured (1e-6 throughout the backbone).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?;
        Ok(Self { weight, bias, eps })
    }
}

impl Module for LayerNorm {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        if needs_grad(&[xs, &self.weight, &self.bias]) || !xs.is_contiguous() {
            candle_nn::ops::layer_norm_slow(xs, &self.weight, &self.bias, self.eps as f32)
        } else {
            candle_nn::ops::layer_norm(xs, &self.weight, &self.bias, self.eps as f32)
        }
    }
}

/// Softmax over the last dimension.
pub fn softmax_last_dim(xs: &Tensor) -> Result<Tensor> {
    if xs.track_op() {
        candle_nn::ops::softmax(xs, D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(&xs.contiguous()?)
    }
}

pub fn needs_grad(ts: &[&Tensor]) -> bool {
    ts.iter().any(|t| t.track_op())
}

/// Logistic sigmoid, differentiable.
pub fn sigmoid(xs: &Tensor) -> Result<Tensor> {
    candle_nn::ops::sigmoid(xs)
}

/// `t2f`: tokens (B, N, C) → map (B, C, s, s) with `map[b, c, r, col] = tokens[b, r·s + col, c]`.
pub fn tokens_to_map(tokens: &Tensor) -> Result<Tensor> {
    let (b, n, c) = tokens.dims3()?;
    let s = (n as f64).sqrt().round() as usize;
    if s * s != n {
        candle_core::bail!("t2f needs a square token count, got {n}");
    }
    tokens.transpose(1, 2)?.reshape((b, c, s, s))
}

/// `f2t`: the inverse of [`tokens_to_map`].
pub fn map_to_tokens(map: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = map.dims4()?;
    map.reshape((b, c, h * w))?.transpose(1, 2)
}

/// A convolution with bias whose weights are read under `<prefix>.weight` / `<prefix>.bias`.
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Tensor,
    padding: usize,
    stride: usize,
}

impl Conv2d {
    pub fn new(
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let fan_in = (in_channels * kernel * kernel) as f64;
        let bound = 1.0 / fan_in.sqrt();
        let weight = vb.get_with_hints(
            (out_channels, in_channels, kernel, kernel),
            "weight",
            candle_nn::Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        let bias = vb.get_with_hints(
            out_channels,
            "bias",
            candle_nn::Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        Ok(Self {
            weight,
            bias,
            padding,
            stride,
        })
    }

    pub fn kernel_size(&self) -> usize {
        self.weight.dim(3).unwrap_or(0)
    }
}

impl Module for Conv2d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (out_c, in_c, kh, _) = self.weight.dims4()?;
        let ys = if kh == 1 && self.stride == 1 && self.padding == 0 {
            // A 1×1 convolution is a matmul over channels; this avoids candle's im2col copy.
            let (b, _, h, w) = xs.dims4()?;
            let flat = xs.reshape((b, in_c, h * w))?;
            let weight = self.weight.reshape((out_c, in_c))?;
            weight
                .broadcast_left(b)?
                .matmul(&flat)?
                .reshape((b, out_c, h, w))?
        } else {
            xs.conv2d(&self.weight, self.padding, self.stride, 1, 1)?
        };
        ys.broadcast_add(&self.bias.reshape((1, out_c, 1, 1))?)
    }
}

/// Casts to f32 when a stored tensor is half precision or integer.
pub fn to_f32(t: &Tensor) -> Result<Tensor> {
    if t.dtype() == DType::F32 {
        Ok(t.clone())
    } else {
        t.to_dtype(DType::F32)
    }
}
