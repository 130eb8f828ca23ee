//! f32 → bf16 conversion (round to nearest even, as the AVX-512 BF16 converter does), scalar and vectorised,
//! and the pair interleaving of the VNNI tile layout.

#[cfg(target_arch = "x86_64")]
use super::detect::has_avx512_bf16;

/// bf16 bits of `x`: round to nearest even, NaN stays a (quiet) NaN, subnormals become signed zero. That is
/// what `vcvtne2ps2bf16` does, so the vector and scalar paths agree bit for bit.
#[inline(always)]
pub fn bf16_bits(x: f32) -> u16 {
    let bits = x.to_bits();
    if bits & 0x7f80_0000 == 0 {
        return ((bits >> 16) & 0x8000) as u16;
    }
    if x.is_nan() {
        return ((bits >> 16) | 0x0040) as u16;
    }
    let round = 0x7fff + ((bits >> 16) & 1);
    (bits.wrapping_add(round) >> 16) as u16
}

/// The f32 value of bf16 bits (exact).
#[inline(always)]
pub fn bf16_to_f32(bits: u16) -> f32 {
    f32::from_bits((bits as u32) << 16)
}

/// `dst[i] = bf16(src[i])`, on the AVX-512 BF16 converter where the CPU has it.
pub fn to_bf16(src: &[f32], dst: &mut [u16]) {
    assert_eq!(src.len(), dst.len(), "to_bf16: lengths differ");
    #[cfg(target_arch = "x86_64")]
    if has_avx512_bf16() {
        // SAFETY: the CPU has the features the function was compiled for; the lengths are equal.
        return unsafe { to_bf16_avx512(src, dst) };
    }
    to_bf16_scalar(src, dst)
}

pub(crate) fn to_bf16_scalar(src: &[f32], dst: &mut [u16]) {
    dst.iter_mut()
        .zip(src)
        .for_each(|(d, &s)| *d = bf16_bits(s));
}

/// Lanes `0..len` set (`len` ≤ 16).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) fn lane_mask(len: usize) -> u16 {
    (((1u32) << len) - 1) as u16
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16,avx512bw,avx512vl")]
unsafe fn to_bf16_avx512(src: &[f32], dst: &mut [u16]) {
    use std::arch::x86_64::*;
    let n = src.len();
    let mut i = 0;
    while i + 32 <= n {
        let lo = _mm512_loadu_ps(src.as_ptr().add(i));
        let hi = _mm512_loadu_ps(src.as_ptr().add(i + 16));
        let packed: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
        _mm512_storeu_si512(dst.as_mut_ptr().add(i).cast(), packed);
        i += 32;
    }
    // Tails (and the 16-value rows of the VNNI packers) through masked loads and stores.
    while i < n {
        let mask = lane_mask((n - i).min(16));
        let v = _mm512_maskz_loadu_ps(mask, src.as_ptr().add(i));
        let packed: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(v));
        _mm256_mask_storeu_epi16(dst.as_mut_ptr().add(i).cast(), mask, packed);
        i += 16;
    }
}

/// `dst[2j + t] = bf16(rows[t][j])` for j < 16, zero where `rows[t]` is shorter: two rows of up to 16 values
/// interleaved into the (k, k+1) pairs of a VNNI tile row.
pub(crate) fn interleave_bf16(r0: &[f32], r1: &[f32], dst: &mut [u16]) {
    assert!(r0.len() <= 16 && r1.len() <= 16 && dst.len() == 32);
    #[cfg(target_arch = "x86_64")]
    if has_avx512_bf16() {
        // SAFETY: the CPU has the features the function was compiled for; the lengths are checked.
        return unsafe { interleave_bf16_avx512(r0, r1, dst) };
    }
    for (j, pair) in dst.chunks_exact_mut(2).enumerate() {
        pair[0] = r0.get(j).map_or(0, |&v| bf16_bits(v));
        pair[1] = r1.get(j).map_or(0, |&v| bf16_bits(v));
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16,avx512bw,avx512vl")]
unsafe fn interleave_bf16_avx512(r0: &[f32], r1: &[f32], dst: &mut [u16]) {
    use std::arch::x86_64::*;
    let lo = _mm512_maskz_loadu_ps(lane_mask(r0.len()), r0.as_ptr());
    let hi = _mm512_maskz_loadu_ps(lane_mask(r1.len()), r1.as_ptr());
    // Words 0..16 hold r0, 16..32 hold r1; pick them alternately.
    let both: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
    let mut index = [0i16; 32];
    for (j, pair) in index.chunks_exact_mut(2).enumerate() {
        pair[0] = j as i16;
        pair[1] = 16 + j as i16;
    }
    let index = _mm512_loadu_si512(index.as_ptr().cast());
    _mm512_storeu_si512(
        dst.as_mut_ptr().cast(),
        _mm512_permutexvar_epi16(index, both),
    );
}
