//! Bicubic resampling of a positional-embedding grid, as PyTorch's `F.interpolate(mode="bicubic",
//! align_corners=False)` does it (cubic convolution with a = −0.75, border indices clamped, no antialiasing).

use candle_core::{Device, Result, Tensor};

const CUBIC_A: f64 = -0.75;

fn cubic_weights(t: f64) -> [f64; 4] {
    let a = CUBIC_A;
    let near = |x: f64| ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0;
    let far = |x: f64| ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a;
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

/// For each output index: the four source indices (clamped) and their weights.
fn taps(input: usize, output: usize) -> Vec<([usize; 4], [f64; 4])> {
    let scale = input as f64 / output as f64;
    (0..output)
        .map(|o| {
            let src = (o as f64 + 0.5) * scale - 0.5;
            let base = src.floor();
            let w = cubic_weights(src - base);
            let idx =
                [-1i64, 0, 1, 2].map(|k| (base as i64 + k).clamp(0, input as i64 - 1) as usize);
            (idx, w)
        })
        .collect()
}

/// Resamples a row-major `(side_in², C)` grid to `(side_out², C)` along both axes.
pub fn resample_grid(grid: &[f32], channels: usize, side_in: usize, side_out: usize) -> Vec<f32> {
    let t = taps(side_in, side_out);
    // rows first: (side_out, side_in, C)
    let mut rows = vec![0f64; side_out * side_in * channels];
    for (oy, (iy, wy)) in t.iter().enumerate() {
        for x in 0..side_in {
            let dst = &mut rows[(oy * side_in + x) * channels..(oy * side_in + x + 1) * channels];
            for k in 0..4 {
                let src =
                    &grid[(iy[k] * side_in + x) * channels..(iy[k] * side_in + x + 1) * channels];
                for (d, s) in dst.iter_mut().zip(src) {
                    *d += wy[k] * *s as f64;
                }
            }
        }
    }
    let mut out = vec![0f32; side_out * side_out * channels];
    for oy in 0..side_out {
        for (ox, (ix, wx)) in t.iter().enumerate() {
            let dst =
                &mut out[(oy * side_out + ox) * channels..(oy * side_out + ox + 1) * channels];
            for (c, d) in dst.iter_mut().enumerate() {
                let mut acc = 0f64;
                for k in 0..4 {
                    acc += wx[k] * rows[(oy * side_in + ix[k]) * channels + c];
                }
                *d = acc as f32;
            }
        }
    }
    out
}

/// From a timm/MAE `pos_embed` (1, 1 + g², D) with the class token first, the template and search grids
/// `(1, side², D)` for the given sides.
pub fn template_and_search_pos_embed(
    pos_embed: &Tensor,
    template_side: usize,
    search_side: usize,
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    let (_, n, d) = pos_embed.dims3()?;
    let side = ((n - 1) as f64).sqrt().round() as usize;
    if side * side + 1 != n {
        candle_core::bail!("pos_embed has {n} tokens: expected a class token plus a square grid");
    }
    let grid: Vec<f32> = pos_embed
        .narrow(1, 1, n - 1)?
        .flatten_all()?
        .to_dtype(candle_core::DType::F32)?
        .to_vec1()?;
    let make = |s: usize| -> Result<Tensor> {
        let v = if s == side {
            grid.clone()
        } else {
            resample_grid(&grid, d, side, s)
        };
        Tensor::from_vec(v, (1, s * s, d), device)
    };
    Ok((make(template_side)?, make(search_side)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one() {
        for t in [0.0, 0.1, 0.5, 0.9] {
            let s: f64 = cubic_weights(t).iter().sum();
            assert!((s - 1.0).abs() < 1e-12, "t={t} sum={s}");
        }
    }

    #[test]
    fn same_size_is_identity_and_constant_stays_constant() {
        let grid: Vec<f32> = (0..16 * 3).map(|i| i as f32).collect();
        let same = resample_grid(&grid, 3, 4, 4);
        for (a, b) in grid.iter().zip(&same) {
            assert!((a - b).abs() < 1e-4);
        }
        let constant = vec![2.5f32; 14 * 14];
        for v in resample_grid(&constant, 1, 14, 8) {
            assert!((v - 2.5).abs() < 1e-5);
        }
    }
}
