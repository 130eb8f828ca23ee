//! The layers shared by the modules. Each holds its two implementations side by side — the fused op of
//! [`dcpt_kernels::ops`] and the composed candle form (the reference, and what non-CPU devices run) — and branches
//! on the [`Kernels`] it was built with, in one place per layer.

use candle_core::{DType, Result, Tensor};
use candle_nn::VarBuilder;

use dcpt_kernels::cpu::nhwc;
use dcpt_kernels::Backend;

use crate::frozen::LinearForm;
use dcpt_kernels::ops::{self as fused, Activation, Int8Weight, PackedWeight, TokenSide};
use dcpt_kernels::{Kernels, ModelOptions};

/// A linear layer, `weight` (out, in) and `bias` (out,).
///
/// Built plain: the fused op reads the weight as stored in f32 and, in bf16, packs it from its f32 master in
/// every call (mixed-precision training, [`LinearForm::Repacked`]). [`Self::freeze`] gives a layer whose
/// weight and bias track no gradient (a checkpoint's tensors, a frozen parameter) its frozen form once, the
/// weight packed for the backend ([`LinearForm::Packed`]: such a weight cannot change): in f32 the panels of
/// the AVX2 tier's GEMM (wᵀ for the `gemm` crate on the other tiers), in bf16 the AMX tiles.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
    form: LinearForm,
    options: ModelOptions,
}

impl Linear {
    /// In f32.
    pub fn new(weight: Tensor, bias: Tensor, kernels: Kernels) -> Result<Self> {
        Self::with_options(weight, bias, ModelOptions::fp32(kernels))
    }

    pub fn with_options(weight: Tensor, bias: Tensor, options: ModelOptions) -> Result<Self> {
        Ok(Self {
            weight,
            bias,
            form: LinearForm::built(options.precision),
            options,
        })
    }

    /// The layer in its frozen form where neither its weight nor its bias tracks a gradient (on the fused
    /// kernels; the candle kernels read the weight as stored); unchanged otherwise.
    pub fn freeze(&self) -> Result<Self> {
        let frozen = self.options.kernels == Kernels::Fused
            && !fused::gradient_flows(&[&self.weight, &self.bias]);
        let form = if frozen {
            LinearForm::frozen(&self.weight, self.options.precision)?
        } else {
            self.form.clone()
        };
        Ok(Self {
            form,
            ..self.clone()
        })
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> &Tensor {
        &self.bias
    }

    /// The packed weight with the bias, where a packed op (a LayerNorm or GELU writing the GEMM's operand)
    /// may use it: the layer was frozen in f32 or bf16.
    pub fn packed(&self) -> Option<(&PackedWeight, &Tensor)> {
        self.form.packed().map(|p| (p, &self.bias))
    }

    /// The int8 weight with the bias, where the layer was frozen in int8.
    pub fn int8(&self) -> Option<(&Int8Weight, &Tensor)> {
        self.form.int8().map(|q| (q, &self.bias))
    }

    /// `x·wᵀ + b` over the last axis.
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.forward_act(xs, Activation::None)
    }

    /// `act(x·wᵀ + b)`.
    pub fn forward_act(&self, xs: &Tensor, act: Activation) -> Result<Tensor> {
        match self.options.kernels {
            Kernels::Fused => match self.form.int8() {
                Some(q) => fused::int8_linear(xs, q, &self.bias, act),
                None => fused::linear(xs, self.form.view(&self.weight), &self.bias, act),
            },
            Kernels::Candle => {
                dcpt_kernels::ops::linear_composed(xs, &self.weight, &self.bias, act)
            }
        }
    }

    /// `residual + x·wᵀ + b`.
    pub fn forward_residual(&self, xs: &Tensor, residual: &Tensor) -> Result<Tensor> {
        match self.options.kernels {
            Kernels::Fused => match self.form.int8() {
                Some(q) => fused::int8_linear_residual(xs, q, &self.bias, residual),
                None => {
                    fused::linear_residual(xs, self.form.view(&self.weight), &self.bias, residual)
                }
            },
            Kernels::Candle => residual + self.forward(xs)?,
        }
    }
}

/// A linear layer read under `<prefix>.weight` / `<prefix>.bias`, initialised as PyTorch's `nn.Linear` (bias 0
/// as timm's ViT).
pub fn linear(
    in_dim: usize,
    out_dim: usize,
    options: ModelOptions,
    vb: VarBuilder,
) -> Result<Linear> {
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
    Linear::with_options(weight, bias, options)
}

/// LayerNorm with weight and bias, eps as configured (1e-6 throughout the backbone).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
    kernels: Kernels,
    /// Set by [`Self::freeze`] on the fused kernels where neither weight nor bias tracks a gradient: the
    /// packed ops that normalise their own input may then take the parameters.
    frozen: bool,
}

impl LayerNorm {
    pub fn new(dim: usize, eps: f64, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?;
        Ok(Self {
            weight,
            bias,
            eps,
            kernels,
            frozen: false,
        })
    }

    /// The layer frozen: on the fused kernels, where no gradient reaches its parameters, it offers them to
    /// the fused ops that normalise their own input ([`Self::fused_parts`]).
    pub fn freeze(&self) -> Self {
        let frozen =
            self.kernels == Kernels::Fused && !fused::gradient_flows(&[&self.weight, &self.bias]);
        Self {
            frozen,
            ..self.clone()
        }
    }

    /// Weight, bias and eps for a fused op that normalises its own input: after [`Self::freeze`], on the
    /// fused kernels, where no gradient reaches them.
    pub fn fused_parts(&self) -> Option<fused::Norm<'_>> {
        self.frozen.then_some((&self.weight, &self.bias, self.eps))
    }

    pub fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (w, b, eps) = (&self.weight, &self.bias, self.eps);
        match self.kernels {
            Kernels::Fused => fused::layer_norm(xs, w, b, eps),
            // candle's fused LayerNorm has no backward.
            Kernels::Candle if fused::gradient_flows(&[xs, w, b]) || !xs.is_contiguous() => {
                candle_nn::ops::layer_norm_slow(xs, w, b, eps as f32)
            }
            Kernels::Candle => candle_nn::ops::layer_norm(xs, w, b, eps as f32),
        }
    }
}

/// Logistic sigmoid, differentiable.
pub fn sigmoid(xs: &Tensor) -> Result<Tensor> {
    candle_nn::ops::sigmoid(xs)
}

/// A convolution with bias whose weights are read under `<prefix>.weight` / `<prefix>.bias`.
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Tensor,
    padding: usize,
    stride: usize,
    kernels: Kernels,
}

impl Conv2d {
    pub fn new(
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        (stride, padding): (usize, usize),
        kernels: Kernels,
        vb: VarBuilder,
    ) -> Result<Self> {
        let fan_in = (in_channels * kernel * kernel) as f64;
        let bound = 1.0 / fan_in.sqrt();
        let init = candle_nn::Init::Uniform {
            lo: -bound,
            up: bound,
        };
        let weight =
            vb.get_with_hints((out_channels, in_channels, kernel, kernel), "weight", init)?;
        let bias = vb.get_with_hints(out_channels, "bias", init)?;
        Ok(Self {
            weight,
            bias,
            padding,
            stride,
            kernels,
        })
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> &Tensor {
        &self.bias
    }

    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    pub fn stride_padding(&self) -> (usize, usize) {
        (self.stride, self.padding)
    }

    fn is_pointwise(&self) -> bool {
        self.weight.dim(3).is_ok_and(|k| k == 1) && self.padding == 0 && self.stride == 1
    }

    pub fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        match self.kernels {
            Kernels::Fused => {
                fused::conv2d(xs, &self.weight, &self.bias, self.stride, self.padding)
            }
            Kernels::Candle => self.forward_composed(xs),
        }
    }

    fn forward_composed(&self, xs: &Tensor) -> Result<Tensor> {
        let (out_c, in_c, _, _) = self.weight.dims4()?;
        let ys = if self.is_pointwise() {
            // A 1×1 convolution is a matmul over channels; this avoids candle's im2col copy.
            let (b, _, h, w) = xs.dims4()?;
            let flat = xs.reshape((b, in_c, h * w))?;
            let weight = self.weight.reshape((out_c, in_c))?;
            weight
                .broadcast_left(b)?
                .matmul(&flat)?
                .reshape((b, out_c, h, w))?
        } else if self.stride == 1 && fused::gradient_flows(&[xs, &self.weight]) {
            fused::conv2d_unfolded(xs, &self.weight, self.padding)?
        } else {
            xs.conv2d(&self.weight, self.padding, self.stride, 1, 1)?
        };
        ys.broadcast_add(&self.bias.reshape((1, out_c, 1, 1))?)
    }

    /// `prelu(conv(x))` with one shared slope.
    pub fn forward_prelu(&self, xs: &Tensor, slope: &Tensor) -> Result<Tensor> {
        match self.kernels {
            Kernels::Fused => fused::conv2d_prelu(
                xs,
                &self.weight,
                &self.bias,
                slope,
                self.stride,
                self.padding,
            ),
            Kernels::Candle => fused::prelu_composed(&self.forward_composed(xs)?, slope),
        }
    }

    /// Whether a gradient can reach this layer's parameters (they are variables being trained).
    pub fn trainable(&self) -> bool {
        fused::gradient_flows(&[&self.weight, &self.bias])
    }

    /// The weights reordered and packed once for position-major maps ([`nhwc::Conv`]), with `affine` (a
    /// per-output-channel `scale·y + shift`, an inference BatchNorm) folded in. Stride 1 only.
    pub fn pack_nhwc(
        &self,
        backend: Backend,
        affine: Option<(&[f32], &[f32])>,
    ) -> Result<nhwc::Conv> {
        if self.stride != 1 {
            candle_core::bail!("pack_nhwc: stride {} convolution", self.stride)
        }
        let dims = self.weight.dims4()?;
        let (w, b) = (fused::values(&self.weight)?, fused::values(&self.bias)?);
        nhwc::Conv::new(backend, &w, dims, &b, self.padding, affine)
            .map_err(candle_core::Error::wrap)
    }

    /// A 1×1 convolution fed with tokens (B, s·s, C): `conv(t2f(tokens))` → (B, O, s, s).
    pub fn forward_from_tokens(&self, tokens: &Tensor) -> Result<Tensor> {
        if self.kernels == Kernels::Fused && self.is_pointwise() {
            return fused::pointwise_tokens(tokens, &self.weight, &self.bias, TokenSide::Input);
        }
        self.forward(&fused::tokens_to_map(tokens)?)
    }

    /// `f2t(conv(map))` → (B, s·s, O) for a 1×1 convolution.
    pub fn forward_to_tokens(&self, map: &Tensor) -> Result<Tensor> {
        if self.kernels == Kernels::Fused && self.is_pointwise() {
            return fused::pointwise_tokens(map, &self.weight, &self.bias, TokenSide::Output);
        }
        fused::map_to_tokens(&self.forward(map)?)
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn weights() -> (Tensor, Tensor) {
        let w = Tensor::arange(0f32, 12.0, &Device::Cpu)
            .and_then(|t| t.reshape((3, 4)))
            .unwrap();
        (w, Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap())
    }

    /// Building reads the weight as stored; the freeze step packs a frozen f32 weight once (keeping the
    /// weight it came from) and leaves a weight that trains, and every weight on the candle kernels, as it is.
    #[test]
    fn freeze_gives_a_frozen_weight_its_form_once() {
        let (w, b) = weights();
        let built = Linear::new(w.clone(), b.clone(), Kernels::Fused).unwrap();
        assert!(matches!(built.form, LinearForm::Stored));
        let frozen = built.freeze().unwrap();
        let LinearForm::Packed(p) = &frozen.form else {
            panic!("a frozen f32 weight was not packed: {:?}", frozen.form)
        };
        assert_eq!(p.packed.backend(), Backend::Fp32);
        assert_eq!((p.packed.n(), p.packed.k()), (3, 4));
        assert_eq!(
            p.stored.to_vec2::<f32>().unwrap(),
            w.to_vec2::<f32>().unwrap()
        );
        let x = Tensor::arange(0f32, 8.0, &Device::Cpu)
            .and_then(|t| t.reshape((2, 4)))
            .unwrap();
        assert_eq!(
            frozen.forward(&x).unwrap().to_vec2::<f32>().unwrap(),
            built.forward(&x).unwrap().to_vec2::<f32>().unwrap()
        );
        let var = Var::from_tensor(&w).unwrap();
        let trains = Linear::new(var.as_tensor().clone(), b.clone(), Kernels::Fused).unwrap();
        assert!(matches!(trains.freeze().unwrap().form, LinearForm::Stored));
        let candle = Linear::new(w, b, Kernels::Candle).unwrap();
        assert!(matches!(candle.freeze().unwrap().form, LinearForm::Stored));
    }
}
