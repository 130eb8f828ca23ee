//! Small numeric building blocks shared by the modules. Each picks candle's fused kernel when no gradient
//! flows through it (inference), and a composed, differentiable form when one does (training).

use std::sync::OnceLock;

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use crate::autograd;
use crate::kernels::{self, Epilogue};

/// A linear layer (`weight` (out, in), `bias` (out,)) whose inference forward is one GEMM with the bias and an
/// optional activation fused into it.
///
/// The inference kernels read the weight transposed, (in, out) contiguous, made on first use and kept: weights
/// that reach the fast path do not track a gradient, and the model never changes such a tensor in place.
#[derive(Debug, Clone)]
pub struct Linear {
    inner: candle_nn::Linear,
    weight_t: OnceLock<Tensor>,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self {
            inner: candle_nn::Linear::new(weight, bias),
            weight_t: OnceLock::new(),
        }
    }

    /// wᵀ (in, out), contiguous.
    fn weight_t(&self) -> Result<&Tensor> {
        if self.weight_t.get().is_none() {
            let t = kernels::transpose_2d(self.inner.weight())?;
            // A concurrent caller may have set it first; both computed the same values.
            let _ = self.weight_t.set(t);
        }
        match self.weight_t.get() {
            Some(t) => Ok(t),
            None => candle_core::bail!("linear: transposed weight cache is empty"),
        }
    }

    pub fn weight(&self) -> &Tensor {
        self.inner.weight()
    }

    pub fn bias(&self) -> Option<&Tensor> {
        self.inner.bias()
    }

    fn fast(&self, xs: &Tensor) -> bool {
        let mut ts = vec![xs, self.inner.weight()];
        ts.extend(self.inner.bias());
        kernels::usable(&ts)
    }

    /// `act(x·wᵀ + b)`; on the training path the activation is candle's differentiable one.
    pub fn forward_act(&self, xs: &Tensor, act: Epilogue) -> Result<Tensor> {
        if self.fast(xs) {
            return kernels::linear_transposed(xs, self.weight_t()?, self.inner.bias(), act);
        }
        if let Some(bias) = self.inner.bias() {
            if autograd::usable(&[xs, self.inner.weight(), bias]) {
                let ys = autograd::linear(xs, self.inner.weight(), bias)?;
                return match act {
                    Epilogue::None => Ok(ys),
                    Epilogue::Gelu => autograd::gelu(&ys),
                    Epilogue::Relu => ys.relu(),
                    Epilogue::PRelu(a) => {
                        let slope = Tensor::new(&[a], ys.device())?;
                        autograd::prelu(&ys, &slope)
                    }
                };
            }
        }
        let ys = self.inner.forward(xs)?;
        match act {
            Epilogue::None => Ok(ys),
            Epilogue::Gelu => ys.gelu_erf(),
            Epilogue::Relu => ys.relu(),
            Epilogue::PRelu(a) => {
                let negative = (ys.neg()?.relu()? * a as f64)?;
                ys.relu()? - negative
            }
        }
    }
}

impl Linear {
    /// `residual + x·wᵀ + b`; inference accumulates the GEMM into the residual stream directly.
    pub fn forward_residual(&self, xs: &Tensor, residual: &Tensor) -> Result<Tensor> {
        if self.fast(xs) && kernels::usable(&[residual]) {
            return kernels::linear_residual_transposed(
                xs,
                self.weight_t()?,
                self.inner.bias(),
                residual,
            );
        }
        let ys = self.forward(xs)?;
        if autograd::usable(&[residual, &ys]) {
            return autograd::residual_add(residual, &ys, None);
        }
        residual + ys
    }
}

impl Module for Linear {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.forward_act(xs, Epilogue::None)
    }
}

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
        if kernels::usable(&[xs, &self.weight, &self.bias]) {
            return kernels::layer_norm(xs, &self.weight, &self.bias, self.eps);
        }
        if autograd::usable(&[xs, &self.weight, &self.bias]) {
            return autograd::layer_norm(xs, &self.weight, &self.bias, self.eps);
        }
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

impl Conv2d {
    /// Whether [`Self::forward_fused`] runs the fast inference kernel for this input.
    pub fn is_fast(&self, xs: &Tensor) -> bool {
        kernels::usable(&[xs, &self.weight, &self.bias])
    }

    /// Inference only: the convolution with its bias and `act` fused in (fast kernel), or candle's
    /// convolution followed by the epilogue when the fast kernels are off.
    pub fn forward_fused(&self, xs: &Tensor, act: Epilogue) -> Result<Tensor> {
        if self.is_fast(xs) {
            return kernels::conv2d(xs, &self.weight, &self.bias, self.stride, self.padding, act);
        }
        let ys = self.forward(xs)?;
        match act {
            Epilogue::None => Ok(ys),
            Epilogue::Gelu => ys.gelu_erf(),
            Epilogue::Relu => ys.relu(),
            Epilogue::PRelu(a) => {
                let negative = (ys.neg()?.relu()? * a as f64)?;
                ys.relu()? - negative
            }
        }
    }
}

impl Conv2d {
    /// Inference only (needs [`Self::is_fast`]): `relu(scale[o]·conv(x)[o] + shift[o])` in one kernel.
    pub fn forward_affine_relu(&self, xs: &Tensor, scale: &[f32], shift: &[f32]) -> Result<Tensor> {
        kernels::conv2d_affine_relu(
            xs,
            &self.weight,
            &self.bias,
            scale,
            shift,
            self.stride,
            self.padding,
        )
    }
}

impl Conv2d {
    /// A 1×1 convolution fed with tokens (B, s·s, C): `conv(t2f(tokens))` → (B, O, s, s).
    pub fn forward_from_tokens(&self, tokens: &Tensor) -> Result<Tensor> {
        if self.kernel_size() == 1 && self.padding == 0 && self.stride == 1 && self.is_fast(tokens)
        {
            return kernels::pointwise_tokens(
                tokens,
                &self.weight,
                &self.bias,
                kernels::TokenSide::Input,
            );
        }
        self.forward(&tokens_to_map(tokens)?)
    }

    /// `f2t(conv(map))` → (B, s·s, O) for a 1×1 convolution.
    pub fn forward_to_tokens(&self, map: &Tensor) -> Result<Tensor> {
        if self.kernel_size() == 1 && self.padding == 0 && self.stride == 1 && self.is_fast(map) {
            return kernels::pointwise_tokens(
                map,
                &self.weight,
                &self.bias,
                kernels::TokenSide::Output,
            );
        }
        map_to_tokens(&self.forward(map)?)
    }
}

impl Module for Conv2d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        if self.is_fast(xs) {
            return kernels::conv2d(
                xs,
                &self.weight,
                &self.bias,
                self.stride,
                self.padding,
                Epilogue::None,
            );
        }
        if autograd::usable(&[xs, &self.weight, &self.bias]) {
            return autograd::conv2d(xs, &self.weight, &self.bias, self.stride, self.padding);
        }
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
        } else if self.stride == 1 && needs_grad(&[xs, &self.weight]) {
            conv2d_unfolded(xs, &self.weight, self.padding)?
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

/// A stride-1 k×k convolution as shifted views + one matmul. Used when gradients flow: every piece
/// (pad, narrow, stack, matmul) has a GEMM-speed backward, whereas candle's conv2d backward computes the input
/// gradient with a direct transposed-convolution loop that dominates a training step.
pub fn conv2d_unfolded(xs: &Tensor, weight: &Tensor, padding: usize) -> Result<Tensor> {
    let (b, c, h, w) = xs.dims4()?;
    let (o, _, k, _) = weight.dims4()?;
    let (out_h, out_w) = (h + 2 * padding + 1 - k, w + 2 * padding + 1 - k);
    let padded = xs
        .pad_with_zeros(2, padding, padding)?
        .pad_with_zeros(3, padding, padding)?;
    let mut shifted = Vec::with_capacity(k * k);
    for dy in 0..k {
        for dx in 0..k {
            shifted.push(padded.narrow(2, dy, out_h)?.narrow(3, dx, out_w)?);
        }
    }
    // (B, C, k·k, oh, ow): the column index c·k·k + dy·k + dx matches the kernel's (C, k, k) layout.
    let columns = Tensor::stack(&shifted, 2)?.reshape((b, c * k * k, out_h * out_w))?;
    weight
        .reshape((o, c * k * k))?
        .broadcast_left(b)?
        .matmul(&columns)?
        .reshape((b, o, out_h, out_w))
}

#[cfg(test)]
mod conv_tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn unfolded_convolution_matches_candle_and_its_gradients() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 5, 7, 6), &dev).unwrap()).unwrap();
        let w = Var::from_tensor(&Tensor::randn(0f32, 1.0, (4, 5, 3, 3), &dev).unwrap()).unwrap();
        let ours = conv2d_unfolded(&x, &w, 1).unwrap();
        let theirs = x.conv2d(&w, 1, 1, 1, 1).unwrap();
        let diff = |a: &Tensor, b: &Tensor| {
            (a - b)
                .unwrap()
                .abs()
                .unwrap()
                .flatten_all()
                .unwrap()
                .max(0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        assert!(diff(&ours, &theirs) < 1e-4);
        let g1 = ours.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = theirs.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        assert!(diff(g1.get(&x).unwrap(), g2.get(&x).unwrap()) < 1e-3);
        assert!(diff(g1.get(&w).unwrap(), g2.get(&w).unwrap()) < 1e-3);
    }
}
