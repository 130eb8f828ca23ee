//! The linear layers of `--precision int8` at inference: `act(x·wᵀ + b) (+ residual)`, the LayerNorm-fed
//! projection `LN(x)·wᵀ + b` and the pre-norm MLP with its residual, each with the activations quantised per
//! token as they are made (the LayerNorm's rows, fc1's GELU output) and the GEMM on [`crate::cpu::int8`].
//! Where a gradient flows these layers run the f32 op on the stored weight: int8 is an inference format.

use std::sync::Arc;

use candle_core::{Result, Tensor};

use super::linear::{linear, linear_residual, LinearWeight};
use super::norm_linear::Norm;
use super::storage::{gradient_flows, tensor, with};
use crate::cpu::activation::Activation;
use crate::cpu::int8::{self, PackedI8, QuantizedRows};
use crate::cpu::simd;

/// A frozen (N, K) weight quantised per output channel and packed once, with the f32 weight it came from.
#[derive(Clone)]
pub struct Int8Weight {
    pub packed: Arc<PackedI8>,
    pub stored: Tensor,
}

impl std::fmt::Debug for Int8Weight {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Int8Weight({:?})", self.stored.dims())
    }
}

impl Int8Weight {
    /// Quantises and packs a (N, K) weight.
    pub fn new(weight: &Tensor) -> Result<Self> {
        let (n, k) = weight.dims2()?;
        let packed = with(weight, |w| PackedI8::new(n, k, w))?.map_err(candle_core::Error::msg)?;
        Ok(Self {
            packed: Arc::new(packed),
            stored: weight.clone(),
        })
    }

    fn check(&self, xs: &Tensor, bias: &Tensor) -> Result<usize> {
        let (n, k) = (self.packed.n(), self.packed.k());
        if xs.rank() == 0 || xs.dim(candle_core::D::Minus1)? != k || bias.elem_count() != n {
            candle_core::bail!(
                "int8 linear: input {:?}, weight {n} × {k}, bias {:?}",
                xs.dims(),
                bias.dims()
            )
        }
        Ok(n)
    }
}

fn out_shape(xs: &Tensor, n: usize) -> Vec<usize> {
    let mut shape = xs.dims().to_vec();
    *shape.last_mut().expect("rank checked") = n;
    shape
}

fn epilogue<'a>(
    bias: &'a [f32],
    act: Activation,
    residual: Option<&'a [f32]>,
) -> int8::Epilogue<'a> {
    match (residual, act) {
        (Some(residual), _) => int8::Epilogue::BiasResidual { bias, residual },
        (None, Activation::Gelu) => int8::Epilogue::BiasGelu(bias),
        (None, _) => int8::Epilogue::Bias(bias),
    }
}

/// `act(x·wᵀ + b)` over the last axis, x (…, K) → (…, N), in int8 (f32 on the stored weight where a gradient
/// flows).
pub fn int8_linear(
    xs: &Tensor,
    weight: &Int8Weight,
    bias: &Tensor,
    act: Activation,
) -> Result<Tensor> {
    let n = weight.check(xs, bias)?;
    if gradient_flows(&[xs, bias]) {
        return linear(xs, LinearWeight::Stored(&weight.stored), bias, act);
    }
    int8_forward(xs, weight, bias, act, None, n)
}

/// `residual + x·wᵀ + b` in int8, the residual added in f32 in the GEMM's epilogue.
pub fn int8_linear_residual(
    xs: &Tensor,
    weight: &Int8Weight,
    bias: &Tensor,
    residual: &Tensor,
) -> Result<Tensor> {
    let n = weight.check(xs, bias)?;
    if residual.dims() != out_shape(xs, n) {
        candle_core::bail!(
            "int8 linear: residual {:?} does not match output {:?}",
            residual.dims(),
            out_shape(xs, n)
        )
    }
    if gradient_flows(&[xs, bias, residual]) {
        return linear_residual(xs, LinearWeight::Stored(&weight.stored), bias, residual);
    }
    int8_forward(xs, weight, bias, Activation::None, Some(residual), n)
}

fn int8_forward(
    xs: &Tensor,
    weight: &Int8Weight,
    bias: &Tensor,
    act: Activation,
    residual: Option<&Tensor>,
    n: usize,
) -> Result<Tensor> {
    let k = weight.packed.k();
    let m = xs.elem_count() / k;
    let a = with(xs, |x| QuantizedRows::quantize(x, m, k))?;
    let mut out = vec![0f32; m * n];
    let residual = residual.map(|r| r.contiguous()).transpose()?;
    with(bias, |b| match &residual {
        Some(r) => with(r, |r| {
            int8::linear(&a, &weight.packed, &mut out, epilogue(b, act, Some(r)))
        }),
        None => {
            int8::linear(&a, &weight.packed, &mut out, epilogue(b, act, None));
            Ok(())
        }
    })??;
    if !matches!(act, Activation::None | Activation::Gelu) {
        act.apply(&mut out);
    }
    tensor(out, out_shape(xs, n))
}

fn check_norm(xs: &Tensor, (w, b, _): Norm, d: usize) -> Result<()> {
    if xs.rank() == 0
        || xs.dim(candle_core::D::Minus1)? != d
        || w.elem_count() != d
        || b.elem_count() != d
    {
        candle_core::bail!(
            "int8 norm + linear: input {:?}, norm {:?} and {:?}, weight K = {d}",
            xs.dims(),
            w.dims(),
            b.dims()
        )
    }
    Ok(())
}

/// The rows of `LN(x)` quantised as they are normalised (no f32 LayerNorm output).
fn normalised_rows(x: &[f32], (w, b, eps): (&[f32], &[f32], f32), m: usize) -> QuantizedRows {
    let d = w.len();
    let mut a = QuantizedRows::new(m, d);
    a.fill_par(|i, row| simd::layer_norm_row(&x[i * d..(i + 1) * d], w, b, eps, row));
    a
}

/// `LN(x)·wᵀ + b` over the last axis in int8: the block's `qkv` projection of its first LayerNorm. Inference
/// only.
pub fn int8_layer_norm_linear(
    xs: &Tensor,
    norm: Norm,
    (weight, bias): (&Int8Weight, &Tensor),
) -> Result<Tensor> {
    let n = weight.check(xs, bias)?;
    let d = weight.packed.k();
    check_norm(xs, norm, d)?;
    let (ln_w, ln_b, eps) = norm;
    let m = xs.elem_count() / d;
    let mut out = vec![0f32; m * n];
    with(xs, |x| {
        with(ln_w, |w| {
            with(ln_b, |b| {
                with(bias, |bias| {
                    let a = normalised_rows(x, (w, b, eps as f32), m);
                    int8::linear(&a, &weight.packed, &mut out, int8::Epilogue::Bias(bias))
                })
            })
        })
    })????;
    tensor(out, out_shape(xs, n))
}

/// `x + fc2(gelu(fc1(LN(x)) + b1)) + b2` over the last axis in int8: LN rows quantised for fc1, fc1's GELU
/// output (f32) quantised per token for fc2, the residual added in fc2's epilogue. Inference only.
pub fn int8_layer_norm_mlp_residual(
    xs: &Tensor,
    norm: Norm,
    (fc1, b1): (&Int8Weight, &Tensor),
    (fc2, b2): (&Int8Weight, &Tensor),
) -> Result<Tensor> {
    let (hidden, d) = (fc1.packed.n(), fc1.packed.k());
    fc1.check(xs, b1)?;
    check_norm(xs, norm, d)?;
    if fc2.packed.k() != hidden || fc2.packed.n() != d || b2.elem_count() != d {
        candle_core::bail!(
            "int8 mlp: fc1 {hidden} × {d}, fc2 {} × {}, bias {:?}",
            fc2.packed.n(),
            fc2.packed.k(),
            b2.dims()
        )
    }
    let (ln_w, ln_b, eps) = norm;
    let m = xs.elem_count() / d;
    let mut out = vec![0f32; m * d];
    with(xs, |x| {
        with(ln_w, |w| {
            with(ln_b, |b| {
                with(b1, |b1| {
                    with(b2, |b2| {
                        let a = normalised_rows(x, (w, b, eps as f32), m);
                        let h = int8::linear_gelu_quantized(&a, &fc1.packed, b1);
                        let epilogue = int8::Epilogue::BiasResidual {
                            bias: b2,
                            residual: x,
                        };
                        int8::linear(&h, &fc2.packed, &mut out, epilogue)
                    })
                })
            })
        })
    })?????;
    tensor(out, xs.dims())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    /// The int8 linear against the f32 one within the bound its scales give: per output,
    /// |err| ≤ Σ_k (|x_k|·Δw/2 + |w_k|·Δx/2 + Δx·Δw/4), Δx the row's step and Δw the channel's.
    #[test]
    fn int8_linear_is_within_its_quantisation_bound_of_f32() {
        let dev = Device::Cpu;
        let (m, n, k) = (19, 37, 130);
        let x = (Tensor::randn(0f32, 1.0, (m, k), &dev).unwrap() * 2.0).unwrap();
        let w = (Tensor::randn(0f32, 1.0, (n, k), &dev).unwrap() * 0.05).unwrap();
        let b = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
        let q = Int8Weight::new(&w).unwrap();
        let ours = values(&int8_linear(&x, &q, &b, Activation::None).unwrap());
        let f32 = values(&linear(&x, LinearWeight::Stored(&w), &b, Activation::None).unwrap());
        let (xv, wv) = (values(&x), values(&w));
        let a = QuantizedRows::quantize(&xv, m, k);
        let mut worst = 0f32;
        for i in 0..m {
            let dx = a.row(i).1;
            for j in 0..n {
                let dw = q.packed.scale(j);
                let bound: f32 = (0..k)
                    .map(|kk| {
                        xv[i * k + kk].abs() * dw / 2.0
                            + wv[j * k + kk].abs() * dx / 2.0
                            + dx * dw / 4.0
                    })
                    .sum::<f32>()
                    * 1.001
                    + 1e-5;
                let err = (ours[i * n + j] - f32[i * n + j]).abs();
                assert!(
                    err <= bound,
                    "({i}, {j}): {} vs {} beyond {bound}",
                    ours[i * n + j],
                    f32[i * n + j]
                );
                worst = worst.max(err / bound);
            }
        }
        // The bound is a worst case; the errors must not be zero (the int8 path ran).
        assert!(worst > 0.0 && worst < 1.0, "{worst}");
    }

    /// The fused LayerNorm + int8 linear and the int8 MLP equal their composition from the int8 linear on
    /// the f32 LayerNorm (the same codes are multiplied), residual and GELU included.
    #[test]
    fn fused_int8_forms_equal_their_composition() {
        let dev = Device::Cpu;
        let (m, d, h) = (21, 48, 96);
        let x = Tensor::randn(0f32, 1.0, (1, m, d), &dev).unwrap();
        let ln_w = (Tensor::randn(0f32, 0.2, d, &dev).unwrap() + 1.0).unwrap();
        let ln_b = Tensor::randn(0f32, 0.2, d, &dev).unwrap();
        let w1 = (Tensor::randn(0f32, 1.0, (h, d), &dev).unwrap() * 0.1).unwrap();
        let b1 = Tensor::randn(0f32, 0.1, h, &dev).unwrap();
        let w2 = (Tensor::randn(0f32, 1.0, (d, h), &dev).unwrap() * 0.1).unwrap();
        let b2 = Tensor::randn(0f32, 0.1, d, &dev).unwrap();
        let (q1, q2) = (Int8Weight::new(&w1).unwrap(), Int8Weight::new(&w2).unwrap());
        let norm = (&ln_w, &ln_b, 1e-6);
        let normed = super::super::layer_norm(&x, &ln_w, &ln_b, 1e-6).unwrap();
        let fused = int8_layer_norm_linear(&x, norm, (&q1, &b1)).unwrap();
        let composed = int8_linear(&normed, &q1, &b1, Activation::None).unwrap();
        assert_eq!(values(&fused), values(&composed));
        let fused = int8_layer_norm_mlp_residual(&x, norm, (&q1, &b1), (&q2, &b2)).unwrap();
        let hidden = int8_linear(&normed, &q1, &b1, Activation::Gelu).unwrap();
        let composed = int8_linear_residual(&hidden, &q2, &b2, &x).unwrap();
        assert_eq!(values(&fused), values(&composed));
    }
}
