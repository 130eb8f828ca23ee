//! Element-wise maths written so that the compiler vectorises it, compiled for AVX-512 / AVX2 and picked at
//! run time by the process's tier ([`isa`]). The forms differ only in the instructions the compiler may use:
//! none of them fuses a multiply and an add that the portable form rounds twice, so every tier gives the same
//! bits (`every_tier_gives_the_same_bits`).

use super::detect::{isa, Isa};

const LANES: usize = 16;

/// e^x for x in float range, relative error about 2e-7 (Cephes-style polynomial on x − n·ln 2).
#[inline(always)]
fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    // 2^n without a float→int conversion (which would not vectorise): adding 1.5·2²³ leaves n in the low
    // mantissa bits; n + 127 fits in 8 bits for the clamped range, the rest shifts out.
    let magic = (n + 12_582_912.0).to_bits();
    y * f32::from_bits(magic.wrapping_add(127) << 23)
}

/// [`exp`] with fused multiply-adds: the same polynomial in half the instructions where the CPU has FMA
/// (rounding differs from [`exp`] in the last bit). Only for the bf16 path, whose inputs are rounded to 8 bits
/// anyway; the f32 path keeps [`exp`] so that its results do not change.
#[inline(always)]
fn exp_fma(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let n = x.mul_add(std::f32::consts::LOG2_E, 0.5).floor();
    let r = n.mul_add(-0.693_359_4, x);
    let r = n.mul_add(2.121_944_4e-4, r);
    let mut p = 1.987_569_1e-4_f32;
    p = p.mul_add(r, 1.398_199_9e-3);
    p = p.mul_add(r, 8.333_452e-3);
    p = p.mul_add(r, 4.166_579_6e-2);
    p = p.mul_add(r, 1.666_666_5e-1);
    p = p.mul_add(r, 0.5);
    let y = (p * r).mul_add(r, r + 1.0);
    let magic = (n + 12_582_912.0).to_bits();
    y * f32::from_bits(magic.wrapping_add(127) << 23)
}

/// Exact GELU `x·Φ(x)` with erfc from Abramowitz–Stegun 7.1.26 (absolute error below 1.5e-7), evaluated
/// on |x| so that the negative tail keeps its relative accuracy.
#[inline(always)]
fn gelu_one(x: f32) -> f32 {
    let u = x.abs() * std::f32::consts::FRAC_1_SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * u);
    let poly = t
        * (0.254_829_6
            + t * (-0.284_496_74 + t * (1.421_413_8 + t * (-1.453_152 + t * 1.061_405_4))));
    let erfc = poly * exp(-u * u);
    let phi2 = if x >= 0.0 { 2.0 - erfc } else { erfc };
    0.5 * x * phi2
}

/// [`gelu_one`] with fused multiply-adds and [`exp_fma`]: the same approximation in fewer instructions
/// (rounding differs from [`gelu_one`] by at most a few units in the last place). Only for values rounded to
/// 8 bits next (the int8 path's fc1, whose output is quantised for fc2); the f32 path keeps [`gelu_one`].
#[inline(always)]
fn gelu_fma_one(x: f32) -> f32 {
    let u = x.abs() * std::f32::consts::FRAC_1_SQRT_2;
    let t = 1.0 / 0.327_591_1f32.mul_add(u, 1.0);
    let mut p = 1.061_405_4f32;
    p = p.mul_add(t, -1.453_152);
    p = p.mul_add(t, 1.421_413_8);
    p = p.mul_add(t, -0.284_496_74);
    p = p.mul_add(t, 0.254_829_6);
    let erfc = p * t * exp_fma(-u * u);
    let phi2 = if x >= 0.0 { 2.0 - erfc } else { erfc };
    0.5 * x * phi2
}

/// d/dx [x·Φ(x)] = Φ(x) + x·φ(x), same erfc approximation as [`gelu_one`].
#[inline(always)]
fn gelu_grad_one(x: f32) -> f32 {
    let u = x.abs() * std::f32::consts::FRAC_1_SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * u);
    let poly = t
        * (0.254_829_6
            + t * (-0.284_496_74 + t * (1.421_413_8 + t * (-1.453_152 + t * 1.061_405_4))));
    let gauss = exp(-u * u);
    let erfc = poly * gauss;
    let phi2 = if x >= 0.0 { 2.0 - erfc } else { erfc };
    // φ(x) = e^{−x²/2} / √(2π)
    0.5 * phi2 + x * gauss * 0.398_942_3
}

#[inline(always)]
fn gelu_backward_impl(x: &[f32], g: &mut [f32]) {
    g.iter_mut()
        .zip(x)
        .for_each(|(g, &x)| *g *= gelu_grad_one(x));
}

/// `g ← g · GELU'(x)`.
pub fn gelu_backward(x: &[f32], g: &mut [f32]) {
    gelu_backward_at(isa(), x, g)
}

fn gelu_backward_at(tier: Isa, x: &[f32], g: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma")]
        unsafe fn avx512(x: &[f32], g: &mut [f32]) {
            gelu_backward_impl(x, g)
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2(x: &[f32], g: &mut [f32]) {
            gelu_backward_impl(x, g)
        }
        if tier >= Isa::Avx512 {
            // SAFETY: the tier is at most what the CPU has, and the CPU has the features.
            return unsafe { avx512(x, g) };
        }
        if tier >= Isa::Avx2 {
            // SAFETY: as above.
            return unsafe { avx2(x, g) };
        }
    }
    let _ = tier;
    gelu_backward_impl(x, g)
}

#[inline(always)]
fn gelu_impl(xs: &mut [f32]) {
    xs.iter_mut().for_each(|x| *x = gelu_one(*x));
}

#[inline(always)]
fn gelu_fma_impl(xs: &mut [f32]) {
    xs.iter_mut().for_each(|x| *x = gelu_fma_one(*x));
}

/// GELU in place for values that are quantised to 8 bits next ([`gelu_fma_one`]): 1.4× the speed of
/// [`gelu_at`] on AVX2 (0.94 against 1.32 ns a value on one thread, AMD EPYC Zen 3). The portable tier,
/// which has no FMA (`mul_add` would be a library call), runs [`gelu_at`]'s form.
pub(crate) fn gelu_fma_at(tier: Isa, xs: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma")]
        unsafe fn avx512(xs: &mut [f32]) {
            gelu_fma_impl(xs)
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2(xs: &mut [f32]) {
            gelu_fma_impl(xs)
        }
        if tier >= Isa::Avx512 {
            // SAFETY: the tier is at most what the CPU has, and the CPU has the features.
            return unsafe { avx512(xs) };
        }
        if tier >= Isa::Avx2 {
            // SAFETY: as above.
            return unsafe { avx2(xs) };
        }
    }
    gelu_at(tier, xs)
}

#[inline(always)]
fn softmax_impl(row: &mut [f32]) {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            acc[i] = acc[i].max(c[i]);
        }
    }
    let mut max = chunks
        .remainder()
        .iter()
        .fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    max = acc.iter().fold(max, |m, &v| m.max(v));
    let mut sums = [0f32; LANES];
    let mut chunks = row.chunks_exact_mut(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            c[i] = exp(c[i] - max);
            sums[i] += c[i];
        }
    }
    let mut sum = 0f32;
    for v in chunks.into_remainder() {
        *v = exp(*v - max);
        sum += *v;
    }
    sum += sums.iter().sum::<f32>();
    let inv = 1.0 / sum;
    row.iter_mut().for_each(|v| *v *= inv);
}

/// The numerators of `softmax(scale·row)` in place — `exp(scale·x − max(scale·x))`, each in (0, 1] — and
/// their sum. For attention on AMX: the caller converts the numerators to bf16 and divides each output row of
/// p·v by the sum instead (head_dim divisions a row instead of one per key), and the scaling rides in the max
/// and exp passes instead of a pass of its own.
pub fn softmax_numerators(row: &mut [f32], scale: f32) -> f32 {
    softmax_numerators_at(isa(), row, scale)
}

fn softmax_numerators_at(tier: Isa, row: &mut [f32], scale: f32) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if tier >= Isa::Avx512 {
            // SAFETY: the tier is at most what the CPU has, and the CPU has the features.
            return unsafe { softmax_numerators_avx512(row, scale) };
        }
        if tier >= Isa::Avx2 {
            // SAFETY: as above.
            return unsafe { softmax_numerators_avx2(row, scale) };
        }
    }
    let _ = tier;
    softmax_numerators_impl::<false>(row, scale)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn softmax_numerators_avx512(row: &mut [f32], scale: f32) -> f32 {
    softmax_numerators_impl::<true>(row, scale)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn softmax_numerators_avx2(row: &mut [f32], scale: f32) -> f32 {
    softmax_numerators_impl::<true>(row, scale)
}

/// `FMA`: whether the CPU has fused multiply-add (without it `mul_add` is a slow library call, so the
/// portable fallback keeps [`exp`]).
#[inline(always)]
fn softmax_numerators_impl<const FMA: bool>(row: &mut [f32], scale: f32) -> f32 {
    let e = |x: f32| if FMA { exp_fma(x) } else { exp(x) };
    let mut acc = [f32::NEG_INFINITY; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            acc[i] = acc[i].max(c[i] * scale);
        }
    }
    let max = chunks
        .remainder()
        .iter()
        .fold(f32::NEG_INFINITY, |m, &v| m.max(v * scale));
    let max = acc.iter().fold(max, |m, &v| m.max(v));
    // Not fused: `x·scale` rounds exactly as in the max above, so the largest value maps to exp(0) = 1.
    let shifted = |x: f32| x * scale - max;
    let mut sums = [0f32; LANES];
    let mut chunks = row.chunks_exact_mut(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            c[i] = e(shifted(c[i]));
            sums[i] += c[i];
        }
    }
    let mut sum = 0f32;
    for v in chunks.into_remainder() {
        *v = e(shifted(*v));
        sum += *v;
    }
    sum + sums.iter().sum::<f32>()
}

#[inline(always)]
fn layer_norm_impl(x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
    let d = x.len();
    let mut sums = [0f32; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            sums[i] += c[i];
        }
    }
    let mean = (sums.iter().sum::<f32>() + chunks.remainder().iter().sum::<f32>()) / d as f32;
    let mut sq = [0f32; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            let v = c[i] - mean;
            sq[i] += v * v;
        }
    }
    let rem: f32 = chunks
        .remainder()
        .iter()
        .map(|&v| (v - mean) * (v - mean))
        .sum();
    let var = (sq.iter().sum::<f32>() + rem) / d as f32;
    let inv = 1.0 / (var + eps).sqrt();
    for (((o, &v), &w), &b) in out.iter_mut().zip(x).zip(w).zip(b) {
        *o = (v - mean) * inv * w + b;
    }
}

/// `out = (x − mean) / √(var + eps) · w + b` over one row.
pub fn layer_norm_row(x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
    layer_norm_row_at(isa(), x, w, b, eps, out)
}

fn layer_norm_row_at(tier: Isa, x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma")]
        unsafe fn avx512(x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
            layer_norm_impl(x, w, b, eps, out)
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2(x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
            layer_norm_impl(x, w, b, eps, out)
        }
        if tier >= Isa::Avx512 {
            // SAFETY: the tier is at most what the CPU has, and the CPU has the features.
            return unsafe { avx512(x, w, b, eps, out) };
        }
        if tier >= Isa::Avx2 {
            // SAFETY: as above.
            return unsafe { avx2(x, w, b, eps, out) };
        }
    }
    let _ = tier;
    layer_norm_impl(x, w, b, eps, out)
}

macro_rules! dispatch {
    ($name:ident, $at:ident, $imp:ident) => {
        pub fn $name(xs: &mut [f32]) {
            $at(isa(), xs)
        }

        pub(crate) fn $at(tier: Isa, xs: &mut [f32]) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma")]
                unsafe fn avx512(xs: &mut [f32]) {
                    $imp(xs)
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2(xs: &mut [f32]) {
                    $imp(xs)
                }
                if tier >= Isa::Avx512 {
                    // SAFETY: the tier is at most what the CPU has, and the CPU has the features.
                    return unsafe { avx512(xs) };
                }
                if tier >= Isa::Avx2 {
                    // SAFETY: as above.
                    return unsafe { avx2(xs) };
                }
            }
            let _ = tier;
            $imp(xs)
        }
    };
}

dispatch!(gelu, gelu_at, gelu_impl);
dispatch!(softmax, softmax_at, softmax_impl);

#[cfg(test)]
mod tests {
    use super::*;

    /// The tiers up to what this CPU has (the others cannot run here).
    fn tiers_here() -> Vec<Isa> {
        Isa::ALL
            .into_iter()
            .filter(|&t| t <= crate::cpu::detect::cpu_isa())
            .collect()
    }

    /// The fallback stays exact: each routine gives the portable form's bits on every tier this CPU has.
    #[test]
    fn every_tier_gives_the_same_bits() {
        let xs: Vec<f32> = (0..1000)
            .map(|i| ((i * 7919) % 1013) as f32 * 0.013 - 6.5)
            .collect();
        let w: Vec<f32> = (0..1000).map(|i| 1.0 + (i % 7) as f32 * 0.1).collect();
        let b: Vec<f32> = (0..1000).map(|i| (i % 5) as f32 * 0.01).collect();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let run = |tier: Isa| {
            let mut g = xs.clone();
            gelu_at(tier, &mut g);
            let mut s = xs[..333].to_vec();
            softmax_at(tier, &mut s);
            let mut gb = vec![0.7f32; xs.len()];
            gelu_backward_at(tier, &xs, &mut gb);
            let mut ln = vec![0f32; 997];
            layer_norm_row_at(tier, &xs[..997], &w[..997], &b[..997], 1e-5, &mut ln);
            // The numerators are only defined per FMA class (the portable form has no FMA).
            [bits(&g), bits(&s), bits(&gb), bits(&ln)]
        };
        let portable = run(Isa::Portable);
        for tier in tiers_here() {
            assert_eq!(run(tier), portable, "tier {tier}");
        }
    }

    #[test]
    fn softmax_numerators_agree_on_every_tier() {
        let row: Vec<f32> = (0..300)
            .map(|i| ((i * 31) % 97) as f32 * 0.2 - 9.0)
            .collect();
        let mut base = row.clone();
        let base_sum = softmax_numerators_at(Isa::Portable, &mut base, 0.125);
        for tier in tiers_here() {
            let mut r = row.clone();
            let sum = softmax_numerators_at(tier, &mut r, 0.125);
            assert!((sum - base_sum).abs() <= 1e-5 * base_sum, "tier {tier}");
            for (a, b) in r.iter().zip(&base) {
                assert!((a - b).abs() <= 1e-6, "tier {tier}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn tiers_parse_and_order() {
        for t in Isa::ALL {
            assert_eq!(Isa::parse(t.name()).unwrap(), t);
        }
        assert!(Isa::Portable < Isa::Avx2 && Isa::Avx2 < Isa::Avx512 && Isa::Avx512 < Isa::Amx);
        let e = Isa::parse("sse4").unwrap_err();
        assert!(e.contains("DCPT_CPU") && e.contains("avx2"), "{e}");
        assert!(crate::cpu::detect::isa() <= crate::cpu::detect::cpu_isa());
    }

    #[test]
    fn exp_matches_std() {
        for i in -2000..=2000 {
            let x = i as f32 * 0.04;
            let (ours, std) = (exp(x), x.exp());
            assert!(
                (ours - std).abs() <= 4e-7 * std,
                "exp({x}): {ours} vs {std}"
            );
            let fma = exp_fma(x);
            assert!(
                (fma - std).abs() <= 4e-7 * std,
                "exp_fma({x}): {fma} vs {std}"
            );
        }
    }

    #[test]
    fn gelu_matches_erf_form() {
        let xs: Vec<f32> = (-1200..=1200).map(|i| i as f32 * 0.01).collect();
        let mut ys = xs.clone();
        gelu(&mut ys);
        for (&x, &y) in xs.iter().zip(&ys) {
            let exact = 0.5 * x as f64 * (1.0 + erf_f64(x as f64 / std::f64::consts::SQRT_2));
            assert!(
                (y as f64 - exact).abs() < 2e-6 * (1.0 + x.abs() as f64),
                "gelu({x}): {y} vs {exact}"
            );
        }
    }

    /// The FMA form is the same approximation: within a few ulps of [`gelu`] (and so of the erf form), on
    /// every tier; the FMA tiers agree to the bit, the portable tier is [`gelu`] itself.
    #[test]
    fn fma_gelu_is_the_erf_form_to_a_few_ulps() {
        let xs: Vec<f32> = (-1200..=1200).map(|i| i as f32 * 0.01 + 0.003).collect();
        let mut exact = xs.clone();
        gelu(&mut exact);
        let mut fma_bits = None;
        for tier in tiers_here() {
            let mut ys = xs.clone();
            gelu_fma_at(tier, &mut ys);
            for ((&x, &y), &e) in xs.iter().zip(&ys).zip(&exact) {
                assert!(
                    (y - e).abs() <= 4.0 * f32::EPSILON * (1.0 + x.abs()),
                    "{tier}: gelu_fma({x}) = {y}, gelu = {e}"
                );
            }
            let bits: Vec<u32> = ys.iter().map(|y| y.to_bits()).collect();
            if tier == Isa::Portable {
                let exact: Vec<u32> = exact.iter().map(|y| y.to_bits()).collect();
                assert_eq!(bits, exact, "the portable tier runs the exact form");
            } else if let Some(first) = &fma_bits {
                assert_eq!(&bits, first, "{tier} against the other FMA tier");
            } else {
                fma_bits = Some(bits);
            }
        }
    }

    #[test]
    fn softmax_rows_sum_to_one_and_match() {
        let mut row: Vec<f32> = (0..37)
            .map(|i| ((i * 7919) % 101) as f32 * 0.3 - 12.0)
            .collect();
        let max = row.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        let denom: f64 = row.iter().map(|&v| ((v - max) as f64).exp()).sum();
        let expect: Vec<f64> = row
            .iter()
            .map(|&v| ((v - max) as f64).exp() / denom)
            .collect();
        softmax(&mut row);
        for (a, b) in row.iter().zip(&expect) {
            assert!((*a as f64 - b).abs() < 1e-6, "{a} vs {b}");
        }
    }

    /// The numerators over their sum are the softmax of the scaled row, for either sign of the scale.
    #[test]
    fn softmax_numerators_over_their_sum_are_the_scaled_softmax() {
        for (len, scale) in [(37, 0.125f32), (320, 0.125), (16, 1.0), (5, -0.7)] {
            let row: Vec<f32> = (0..len)
                .map(|i| ((i * 7919) % 101) as f32 * 0.3 - 12.0)
                .collect();
            let max = row
                .iter()
                .map(|&v| v as f64 * scale as f64)
                .fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = row
                .iter()
                .map(|&v| (v as f64 * scale as f64 - max).exp())
                .collect();
            let denom: f64 = e.iter().sum();
            let mut ours = row.clone();
            let sum = softmax_numerators(&mut ours, scale);
            assert!(
                ((sum as f64) - denom).abs() < 1e-5 * denom,
                "{sum} vs {denom}"
            );
            for (a, b) in ours.iter().zip(&e) {
                assert!(*a > 0.0 && *a <= 1.0, "{a}");
                assert!(
                    (*a as f64 - b).abs() < 1e-6,
                    "{a} vs {b} (len {len}, scale {scale})"
                );
            }
        }
    }

    /// erf by its Taylor series (|x| < 3) or continued-fraction tail, in f64.
    fn erf_f64(x: f64) -> f64 {
        let ax = x.abs();
        let v = if ax < 3.0 {
            let mut term = ax;
            let mut sum = ax;
            for n in 1..200 {
                term *= -ax * ax / n as f64;
                sum += term / (2 * n + 1) as f64;
            }
            sum * 2.0 / std::f64::consts::PI.sqrt()
        } else {
            // erfc(x) ≈ e^{-x²}/(x√π) · continued fraction
            let mut f = 0.0;
            for k in (1..60).rev() {
                f = (k as f64 / 2.0) / (ax + f);
            }
            1.0 - (-ax * ax).exp() / (std::f64::consts::PI.sqrt() * (ax + f))
        };
        v.copysign(x)
    }
}
