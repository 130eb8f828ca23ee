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

/// ReLU of one value: `x` where `x ≥ 0` and for NaN (as PyTorch's `relu`), 0 below. `x.max(0.0)` would turn a
/// NaN into 0 and hide it from everything after (a NaN activation would still give a plausible box).
#[inline(always)]
pub fn relu(x: f32) -> f32 {
    if x < 0.0 {
        0.0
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
            Activation::Relu => c.iter_mut().for_each(|x| *x = relu(*x)),
        };
        if self == Activation::None {
            return;
        }
        // Below ~32k elements waking the pool costs more than the pass itself (the DCP maps are 16k).
        let chunk = xs.len().div_ceil(super::threads()).max(1 << 15);
        xs.par_chunks_mut(chunk).for_each(apply);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A NaN passes through ReLU and PReLU (as in PyTorch), so that it reaches the box instead of becoming a
    /// plausible 0; everything else is `max(x, 0)`.
    #[test]
    fn relu_keeps_nan_and_clamps_the_rest() {
        let mut xs = vec![f32::NAN, -2.0, 0.0, 3.5, f32::NEG_INFINITY, f32::INFINITY];
        Activation::Relu.apply(&mut xs);
        assert!(xs[0].is_nan());
        assert_eq!(&xs[1..], &[0.0, 0.0, 3.5, 0.0, f32::INFINITY]);
        let mut ys = vec![f32::NAN, -2.0, 4.0];
        Activation::PRelu(0.25).apply(&mut ys);
        assert!(ys[0].is_nan());
        assert_eq!(&ys[1..], &[-0.5, 4.0]);
    }
}
