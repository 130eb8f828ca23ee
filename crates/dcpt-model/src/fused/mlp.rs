//! The MLP branch of a ViT block at inference on AMX, `residual + fc2(gelu(fc1(x)))`, with fc1's output
//! written by its GEMM epilogue (bias, GELU, bf16 rounding) straight into fc2's tile operand. Composed of two
//! packed linears, the hidden activations (M × 4D) would be written as f32, read back and rounded to bf16 as
//! fc2 packs them: the largest activation of the block, 3.75 MiB at 320 tokens, makes that round trip twice a
//! block. The values multiplied are the same bf16 numbers either way, so the result equals the composition
//! exactly (`tests/mlp.rs`).

use candle_core::{Result, Tensor};

use super::{tensor, with, PackedWeight};
use crate::cpu::amx::{self, Backend, Epilogue, PackedA};

/// `residual + fc2(gelu(fc1(x) + b1)) + b2` over the last axis; x (…, D), residual (…, N). Inference only:
/// no gradient.
pub fn packed_mlp_residual(
    xs: &Tensor,
    (fc1, b1): (&PackedWeight, &Tensor),
    (fc2, b2): (&PackedWeight, &Tensor),
    residual: &Tensor,
) -> Result<Tensor> {
    let (hidden, d) = (fc1.packed.n(), fc1.packed.k());
    let n = fc2.packed.n();
    let mut expect = xs.dims().to_vec();
    if let Some(last) = expect.last_mut() {
        *last = n;
    }
    if xs.rank() == 0
        || xs.dim(candle_core::D::Minus1)? != d
        || fc2.packed.k() != hidden
        || b1.elem_count() != hidden
        || b2.elem_count() != n
        || residual.dims() != expect
    {
        candle_core::bail!(
            "mlp: input {:?}, fc1 {hidden} × {d}, fc2 {n} × {}, biases {:?} and {:?}, residual {:?}",
            xs.dims(),
            fc2.packed.k(),
            b1.dims(),
            b2.dims(),
            residual.dims()
        )
    }
    let m = xs.elem_count() / d;
    let mut out = vec![0f32; m * n];
    let wrap = candle_core::Error::wrap;
    with(xs, |x| {
        with(b1, |b1| {
            with(b2, |b2| {
                with(residual, |r| -> Result<()> {
                    let a = PackedA::from_f32(Backend::AmxBf16, m, d, x, d).map_err(wrap)?;
                    let mut h = PackedA::new(Backend::AmxBf16, m, hidden).map_err(wrap)?;
                    amx::gemm_packed_into(&a, &fc1.packed, &mut h, Epilogue::BiasGelu(b1))
                        .map_err(wrap)?;
                    let epilogue = Epilogue::BiasResidual {
                        bias: b2,
                        residual: r,
                        ld: n,
                    };
                    amx::gemm_packed(&h, &fc2.packed, &mut out, n, epilogue).map_err(wrap)
                })
            })
        })
    })?????;
    tensor(out, expect)
}
