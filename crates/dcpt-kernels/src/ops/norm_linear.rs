//! LayerNorm-fed GEMMs on packed weights, at inference: `LN(x)·wᵀ + b`, and the pre-norm MLP with its
//! residual, `x + fc2(gelu(fc1(LN(x))))`, as one op each:
//! * the LayerNorm writes its rows straight into fc1's bf16 tile operand (no f32 LayerNorm output);
//! * fc1's output goes from its GEMM epilogue (bias, GELU, bf16 rounding) straight into fc2's tile operand.
//!
//! Composed of LayerNorm and two packed linears, the normalised rows (M × D) and the hidden activations
//! (M × 4D, 3.75 MiB at 320 tokens, the largest of the block) would each be written as f32, read back and
//! rounded to bf16 as the next GEMM packs them. The values multiplied are the same bf16 numbers either way,
//! so the result equals the composition exactly (`dcpt-model/tests/mlp.rs`).

use candle_core::{Result, Tensor};
use rayon::prelude::*;

use super::linear::PackedWeight;
use super::storage::{tensor, with};
use crate::cpu::amx::{self, Epilogue, PackedA};
use crate::cpu::scratch::{with_packed_scratch, ScratchSlot};
use crate::cpu::simd;

/// A LayerNorm's weight, bias and eps.
pub type Norm<'a> = (&'a Tensor, &'a Tensor, f64);

/// `x + fc2(gelu(fc1(LN(x)) + b1)) + b2` over the last axis, x (…, D) with fc2 back to D outputs. Inference
/// only: no gradient.
pub fn layer_norm_mlp_residual(
    xs: &Tensor,
    (ln_w, ln_b, eps): Norm,
    (fc1, b1): (&PackedWeight, &Tensor),
    (fc2, b2): (&PackedWeight, &Tensor),
) -> Result<Tensor> {
    let (hidden, d) = (fc1.packed.n(), fc1.packed.k());
    let n = fc2.packed.n();
    if xs.rank() == 0
        || xs.dim(candle_core::D::Minus1)? != d
        || ln_w.elem_count() != d
        || ln_b.elem_count() != d
        || fc2.packed.k() != hidden
        || n != d
        || b1.elem_count() != hidden
        || b2.elem_count() != n
    {
        candle_core::bail!(
            "mlp: input {:?}, norm {:?} and {:?}, fc1 {hidden} × {d}, fc2 {n} × {}, biases {:?} and {:?}",
            xs.dims(),
            ln_w.dims(),
            ln_b.dims(),
            fc2.packed.k(),
            b1.dims(),
            b2.dims()
        )
    }
    let m = xs.elem_count() / d;
    let mut out = vec![0f32; m * n];
    let wrap = candle_core::Error::wrap;
    with(xs, |x| {
        with(ln_w, |w| {
            with(ln_b, |b| {
                with(b1, |b1| {
                    with(b2, |b2| {
                        with_packed_scratch(
                            fc1.packed.backend(),
                            [ScratchSlot::NormedRows, ScratchSlot::Hidden],
                            |[a, h]| -> Result<()> {
                                a.reshape(m, d);
                                normalise_into(x, (w, b, eps as f32), a)?;
                                h.reshape(m, hidden);
                                amx::gemm_packed_into(a, &fc1.packed, h, Epilogue::BiasGelu(b1))
                                    .map_err(wrap)?;
                                let epilogue = Epilogue::BiasResidual {
                                    bias: b2,
                                    residual: x,
                                    ld: n,
                                };
                                amx::gemm_packed(h, &fc2.packed, &mut out, n, epilogue)
                                    .map_err(wrap)
                            },
                        )
                    })
                })
            })
        })
    })??????;
    tensor(out, xs.dims())
}

/// `LN(x)·wᵀ + b` over the last axis, the LayerNorm writing its rows straight into the GEMM's bf16 tile
/// operand: the block's `qkv` projection of its first LayerNorm. Inference only: no gradient. Equal to the
/// composition of the LayerNorm and the packed linear (`dcpt-model/tests/mlp.rs`).
pub fn layer_norm_linear(
    xs: &Tensor,
    (ln_w, ln_b, eps): Norm,
    (weight, bias): (&PackedWeight, &Tensor),
) -> Result<Tensor> {
    let (n, d) = (weight.packed.n(), weight.packed.k());
    if xs.rank() == 0
        || xs.dim(candle_core::D::Minus1)? != d
        || ln_w.elem_count() != d
        || ln_b.elem_count() != d
        || bias.elem_count() != n
    {
        candle_core::bail!(
            "norm + linear: input {:?}, norm {:?} and {:?}, weight {n} × {d}, bias {:?}",
            xs.dims(),
            ln_w.dims(),
            ln_b.dims(),
            bias.dims()
        )
    }
    let m = xs.elem_count() / d;
    let mut out = vec![0f32; m * n];
    let wrap = candle_core::Error::wrap;
    with(xs, |x| {
        with(ln_w, |w| {
            with(ln_b, |b| {
                with(bias, |bias| {
                    with_packed_scratch(
                        weight.packed.backend(),
                        [ScratchSlot::NormedRows],
                        |[a]| -> Result<()> {
                            a.reshape(m, d);
                            normalise_into(x, (w, b, eps as f32), a)?;
                            amx::gemm_packed(a, &weight.packed, &mut out, n, Epilogue::Bias(bias))
                                .map_err(wrap)
                        },
                    )
                })
            })
        })
    })?????;
    let mut shape = xs.dims().to_vec();
    *shape.last_mut().expect("rank checked") = n;
    tensor(out, shape)
}

/// Every row of `a` ← bf16(LN(x row)), the rows' blocks in parallel.
fn normalise_into(x: &[f32], (w, b, eps): (&[f32], &[f32], f32), a: &mut PackedA) -> Result<()> {
    let d = w.len();
    a.row_blocks_mut()
        .into_par_iter()
        .try_for_each(|mut block| {
            let mut row = vec![0f32; d];
            for i in block.rows() {
                simd::layer_norm_row(&x[i * d..(i + 1) * d], w, b, eps, &mut row);
                block.write_row(i, &row).map_err(candle_core::Error::wrap)?;
            }
            Ok(())
        })
}
