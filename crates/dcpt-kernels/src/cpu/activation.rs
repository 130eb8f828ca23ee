//! The element-wise function that follows the bias of a linear layer or convolution, applied in place to an
//! output buffer while it is hot (the fused ops' epilogue), and the one definition of PReLU.

use rayon::prelude::*;

/// PReLU of one value with slope `a`: `x` where `x ≥ 0` (and for NaN), `a·x` below.
#[inline(always)]
pub fn prelu(x: f32, a: f32) -> f32 {
    if x < 0.0 {
        a * x
    } else {
        x
    }
}

/// What happens to each output element of a linear layer or convolution after its bias.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Activation {
    None,
    /// Exact (erf) GELU, as PyTorch's `nn.GELU()`.
    Gelu,
    Relu,
    /// PReLU with one shared slope.
    PRelu(f32),
}

impl Activation {
    /// In place, on a CPU buffer (the fused ops' epilogue).
    pub fn apply(self, xs: &mut [f32]) {
        let apply = |c: &mut [f32]| match self {
            Activation::None => {}
            Activation::Gelu => super::simd::gelu(c),
            Activation::PRelu(a) => c.iter_mut().for_each(|x| *x = prelu(*x, a)),
            Activation::Relu => c.iter_mut().for_each(|x| *x = x.max(0.0)),
        };
        if self == Activation::None {
            return;
        }
        // Below ~32k elements waking the pool costs more than the pass itself (the DCP maps are 16k).
        let chunk = xs.len().div_ceil(super::threads()).max(1 << 15);
        xs.par_chunks_mut(chunk).for_each(apply);
    }
}
