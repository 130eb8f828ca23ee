//! The int8 GEMM of `--precision int8`: `out = epilogue(dequant(Aq · Wqᵀ))` with u8 activations quantised per
//! row (token) at run time, int8 weights quantised per output channel and packed once, int32 accumulation and
//! an f32 epilogue (scales, bias, GELU or residual).
//!
//! Number formats, and why:
//! * Activations: asymmetric u8 per row, `x ≈ s·(q − z)` with `q, z ∈ 0..=255`, over the row's range widened to
//!   hold 0. The u8 side is what `vpmaddubsw` takes; all 8 bits carry the value (a row after GELU, or a
//!   LayerNorm row with a few large channels, is far from symmetric: a symmetric s8 code would spend a bit on
//!   the side that has no values).
//! * Weights: symmetric per output channel, `w ≈ s_j·q` with `|q| ≤ 63` (7 bits). `vpmaddubsw` adds two
//!   u8 × s8 products into a saturating i16; with `|q| ≤ 63` a pair is at most 2·255·63 = 32130 < 32767, so it
//!   never saturates and every tier gives the exact integer sum (the same trade as ONNX Runtime's
//!   `reduce_range`). Full 8-bit weights would need the i16-widened `vpmaddwd` form (half the operand bytes
//!   per instruction) or VNNI; the VNNI forms keep the 7-bit codes, so that every form gives the same sums.
//! * The zero point leaves the integer product as `Σ q_x·q_w − z·Σ q_w`; the weight's column sums are
//!   computed once, at packing.
//!
//! Layout: the weight (N, K) is packed into panels of [`NR`] output channels; within a panel, for each group of
//! 4 consecutive k, the 4 bytes of each channel side by side (64 bytes a group), K padded with zeros to a
//! multiple of 4 and N to a multiple of [`NR`]. Activations are row-major u8 with the same padded K and the
//! rows padded to a multiple of [`MR`] (zero bytes: they meet zero weights or are never stored).
//!
//! Kernels ([`Int8Kernel`]): the portable (scalar) micro-kernel is the reference; the AVX2 one (`vpmaddubsw`
//! → `vpmaddwd` by ones → `vpaddd`, [`MR`] × [`NR`] i32 accumulators in 8 registers), the AVX-VNNI one
//! (`vpdpbusd`, VEX), the AVX-512BW one (the AVX2 form on 512-bit registers, for AVX-512 CPUs without VNNI)
//! and the AVX512-VNNI one (`vpdpbusd` on one 512-bit register per row; both 512-bit forms also on 8 rows × 3
//! panels at once in a wide tile, [`WideTileFn`]) give the same int32 sums bit for bit
//! (`every_tier_gives_the_portable_sums` runs every form the machine has). The form comes from the tier
//! ([`detect::isa`], with the `DCPT_CPU` cap): the best one at or below it that the CPU has, so the avx2 tier
//! takes AVX-VNNI where the CPU has it. The AMX-INT8 form (`tdpbusd` on tiles of 16 rows × 64 k, two row
//! tiles × two panels a block, [`crate::cpu::amx`]'s tile configuration) reads the same operands: the
//! row-major codes are the A tile layout and a panel's 16 groups of 64 bytes are one B tile; the rows and k
//! left over from whole tiles go to the AVX512-VNNI tile. The AVX512-VNNI form has run on an Intel Xeon (Ice
//! Lake) and an AMD EPYC (Zen 5); AVX-VNNI on the Zen 5; AVX-512BW on the Zen 5 (and there under `scripts/as-cpu
//! avx512`, as a CPU without VNNI); AMX-INT8 only under `scripts/as-amx-cpu`, which emulates the tiles (its
//! sums are tested there against the portable form's; its speed is unmeasured).

use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
use super::amx;
use super::detect::{self, Isa};
use super::simd;

/// Output channels per packed panel (two 8-lane i32 vectors).
pub const NR: usize = 16;
/// Rows per micro-kernel tile.
pub const MR: usize = 4;
/// Consecutive k per packed group (the 4 bytes one i32 broadcast carries).
const KG: usize = 4;
/// The largest weight code: 7 bits, so that `vpmaddubsw` cannot saturate (module notes).
pub const WEIGHT_MAX: i32 = 63;
/// Groups of 4 k per K block: a panel's block of K = 1024 is 16 KiB, which stays in L1 while the task's row
/// blocks stream past it (fc2's whole panel, K = 3072, would not).
const K_BLOCK_GROUPS: usize = 256;
/// Below this many values a quantisation runs on the calling thread: waking the pool costs more (the tiny
/// model's 80 × 64 rows).
const PARALLEL_VALUES: usize = 1 << 16;
/// Below this many multiply-adds a GEMM runs on the calling thread (the tiny model's 80 × 64 · 64 × 256).
const PARALLEL_MACS: usize = 1 << 22;
/// The largest activation code.
pub const ACTIVATION_MAX: i32 = 255;

/// One task's rows of [`QuantizedRows::fill_par`]: its index, codes, scales and zero points.
type RowsTask<'a> = (usize, ((&'a mut [u8], &'a mut [f32]), &'a mut [i32]));

/// Activations quantised per row: `x[i][k] ≈ scale[i] · (data[i·kp + k] − zero[i])`.
#[derive(Debug, Clone, Default)]
pub struct QuantizedRows {
    m: usize,
    k: usize,
    /// K padded to a multiple of 4.
    kp: usize,
    data: Vec<u8>,
    scale: Vec<f32>,
    zero: Vec<i32>,
}

impl QuantizedRows {
    /// Room for `m` rows of `k` values (the contents are set by [`Self::quantize_row`]).
    pub fn new(m: usize, k: usize) -> Self {
        let kp = k.div_ceil(KG) * KG;
        let mp = m.div_ceil(MR) * MR;
        Self {
            m,
            k,
            kp,
            data: vec![0; mp * kp],
            scale: vec![1.0; m],
            zero: vec![0; m],
        }
    }

    /// `x` (m × k, row-major) quantised row by row, the rows in parallel.
    pub fn quantize(x: &[f32], m: usize, k: usize) -> Self {
        assert_eq!(x.len(), m * k, "quantize: {m}×{k} from {} values", x.len());
        let mut q = Self::new(m, k);
        q.fill_par(|i, row| row.copy_from_slice(&x[i * k..(i + 1) * k]));
        q
    }

    /// Every row `i` quantised from the f32 row that `make(i, row)` writes (a LayerNorm, a copy), the rows in
    /// parallel, one f32 row buffer per task.
    pub fn fill_par(&mut self, make: impl Fn(usize, &mut [f32]) + Sync) {
        let (k, kp, m) = (self.k, self.kp, self.m);
        let tasks = if m * k >= PARALLEL_VALUES {
            super::threads()
        } else {
            1
        };
        let rows_per_task = m.div_ceil(tasks).max(1);
        let task = |(t, ((data, scale), zero)): RowsTask| {
            let mut row = vec![0f32; k];
            for (r, ((q, s), z)) in data
                .chunks_exact_mut(kp)
                .zip(scale.iter_mut())
                .zip(zero.iter_mut())
                .enumerate()
            {
                make(t * rows_per_task + r, &mut row);
                (*s, *z) = quantize_row_at(detect::isa(), &row, &mut q[..k]);
            }
        };
        if tasks == 1 {
            return task((
                0,
                ((&mut self.data[..m * kp], &mut self.scale), &mut self.zero),
            ));
        }
        self.data[..m * kp]
            .par_chunks_mut(rows_per_task * kp)
            .zip(self.scale.par_chunks_mut(rows_per_task))
            .zip(self.zero.par_chunks_mut(rows_per_task))
            .enumerate()
            .for_each(task);
    }

    pub fn rows(&self) -> usize {
        self.m
    }

    pub fn cols(&self) -> usize {
        self.k
    }

    /// Row `i`'s codes (k of them), scale and zero point.
    pub fn row(&self, i: usize) -> (&[u8], f32, i32) {
        (
            &self.data[i * self.kp..i * self.kp + self.k],
            self.scale[i],
            self.zero[i],
        )
    }

    /// The values the codes stand for (m × k).
    pub fn dequantize(&self) -> Vec<f32> {
        (0..self.m)
            .flat_map(|i| {
                let (q, s, z) = self.row(i);
                q.iter().map(move |&v| s * (v as i32 - z) as f32)
            })
            .collect()
    }
}

/// Half of the values from which f32's spacing is 2 (1.5 · 2^23): adding it to an |x| ≤ 2^22 lands where the
/// spacing is exactly 1, so the sum is x rounded to the nearest integer, ties to even.
const ROUND_SHIFT: f32 = 12_582_912.0;

/// `x.round_ties_even()` for |x| ≤ 2^22, as two additions in the default rounding mode. `round_ties_even` is a
/// call to libm's `rintf` where the build targets plain x86-64 (no SSE4.1 `roundss`): it was 3.8% of a
/// forward run's samples, in packing the int8 weights when the model is frozen (0.4 s of its start).
/// The weight codes it rounds are at most [`WEIGHT_MAX`] in magnitude. (A negative value that rounds to zero
/// gives +0 where `round_ties_even` gives −0: the same code.)
#[inline]
fn round_small_ties_even(x: f32) -> f32 {
    (x + ROUND_SHIFT) - ROUND_SHIFT
}

/// `q ← round(x/s) + z` clamped to 0..=255 over the range [min(x, 0), max(x, 0)]; returns (s, z). A row with
/// a value that is not finite gets a NaN scale, so that its outputs are NaN as the f32 product's would be.
#[inline(always)]
fn quantize_row_impl(
    x: &[f32],
    q: &mut [u8],
    range: impl FnOnce(&[f32]) -> Option<(f32, f32)>,
    encode: impl FnOnce(&[f32], f32, f32, &mut [u8]),
) -> (f32, i32) {
    let Some((lo, hi)) = range(x) else {
        q.fill(0);
        return (f32::NAN, 0);
    };
    let mut scale = (hi - lo) / ACTIVATION_MAX as f32;
    // A zero (or subnormal-sized) range: any scale represents the row; 1 keeps 1/scale finite.
    if scale < f32::MIN_POSITIVE {
        scale = 1.0;
    }
    let inv = 1.0 / scale;
    let zero = (-lo * inv)
        .round_ties_even()
        .clamp(0.0, ACTIVATION_MAX as f32);
    encode(x, inv, zero, q);
    (scale, zero as i32)
}

/// `(min(x, 0), max(x, 0))` of a row whose values are all finite, `None` otherwise. Over finite values the
/// minimum and maximum do not depend on the order they are taken in, so every form gives the same pair.
#[inline(always)]
fn range_portable(x: &[f32]) -> Option<(f32, f32)> {
    // One accumulator per lane, then across the lanes.
    const L: usize = 8;
    let (mut lo, mut hi, mut finite) = ([0f32; L], [0f32; L], [0f32; L]);
    let chunks = x.chunks_exact(L);
    let tail = chunks.remainder();
    for c in chunks {
        for l in 0..L {
            lo[l] = lo[l].min(c[l]);
            hi[l] = hi[l].max(c[l]);
            // 0 for a finite value, NaN for ±inf or NaN.
            finite[l] += c[l] * 0.0;
        }
    }
    for (l, &v) in tail.iter().enumerate() {
        lo[l] = lo[l].min(v);
        hi[l] = hi[l].max(v);
        finite[l] += v * 0.0;
    }
    if finite.iter().any(|f| f.is_nan()) {
        return None;
    }
    let lo = lo.iter().fold(0f32, |a, &b| a.min(b));
    let hi = hi.iter().fold(0f32, |a, &b| a.max(b));
    Some((lo, hi))
}

/// [`range_portable`] on 8-lane registers, four of each accumulator. `f32::min` (IEEE minNum, which ignores a
/// NaN) compiles to scalar compare-and-blend chains that took about 3 ns a value; `vminps` differs from it
/// only where a NaN is involved, and a row with one is rejected by the finiteness sum.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn range_avx2(x: &[f32]) -> Option<(f32, f32)> {
    use std::arch::x86_64::*;
    const U: usize = 4;
    let zero = _mm256_setzero_ps();
    let (mut lo, mut hi, mut finite) = ([zero; U], [zero; U], [zero; U]);
    let mut i = 0;
    while i + 8 * U <= x.len() {
        for u in 0..U {
            let v = _mm256_loadu_ps(x.as_ptr().add(i + 8 * u));
            lo[u] = _mm256_min_ps(lo[u], v);
            hi[u] = _mm256_max_ps(hi[u], v);
            finite[u] = _mm256_add_ps(finite[u], _mm256_mul_ps(v, zero));
        }
        i += 8 * U;
    }
    let (mut l, mut h, mut f) = (lo[0], hi[0], finite[0]);
    for u in 1..U {
        l = _mm256_min_ps(l, lo[u]);
        h = _mm256_max_ps(h, hi[u]);
        f = _mm256_add_ps(f, finite[u]);
    }
    let (mut lv, mut hv, mut fv) = ([0f32; 8], [0f32; 8], [0f32; 8]);
    _mm256_storeu_ps(lv.as_mut_ptr(), l);
    _mm256_storeu_ps(hv.as_mut_ptr(), h);
    _mm256_storeu_ps(fv.as_mut_ptr(), f);
    let (tail_lo, tail_hi) = range_portable(&x[i..])?;
    if fv.iter().any(|f| f.is_nan()) {
        return None;
    }
    let lo = lv.iter().fold(tail_lo, |a, &b| a.min(b));
    let hi = hv.iter().fold(tail_hi, |a, &b| a.max(b));
    Some((lo, hi))
}

/// The codes of a finite row: `q = clamp(round_ties_even(v·inv + zero), 0, 255)` (the product and the sum
/// rounded separately).
#[inline(always)]
fn encode_portable(x: &[f32], inv: f32, zero: f32, q: &mut [u8]) {
    for (q, &v) in q.iter_mut().zip(x) {
        let r = (v * inv + zero)
            .round_ties_even()
            .clamp(0.0, ACTIVATION_MAX as f32);
        // SAFETY: `r` is finite (the row is) and within 0..=255 after the clamp.
        *q = unsafe { r.to_int_unchecked::<i32>() } as u8;
    }
}

/// [`encode_portable`] 32 values at a time: `vcvtps2dq` rounds half to even (the default MXCSR mode) and the
/// two saturating packs clamp to 0..=255, so the bytes are the portable form's; `v·inv + zero` stays in
/// about −1..256 for a row inside its own range, far from where the conversion would overflow.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn encode_avx2(x: &[f32], inv: f32, zero: f32, q: &mut [u8]) {
    use std::arch::x86_64::*;
    let len = x.len().min(q.len());
    let (vi, vz) = (_mm256_set1_ps(inv), _mm256_set1_ps(zero));
    // packs/packus work within 128-bit lanes: this puts the 8 groups of 4 bytes back in order.
    let order = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
    let code = |p: *const f32| {
        // SAFETY: the caller reads 8 values at `p`, inside `x`.
        let v = unsafe { _mm256_loadu_ps(p) };
        _mm256_cvtps_epi32(_mm256_add_ps(_mm256_mul_ps(v, vi), vz))
    };
    let mut i = 0;
    while i + 32 <= len {
        let p = x.as_ptr().add(i);
        let ab = _mm256_packs_epi32(code(p), code(p.add(8)));
        let cd = _mm256_packs_epi32(code(p.add(16)), code(p.add(24)));
        let bytes = _mm256_permutevar8x32_epi32(_mm256_packus_epi16(ab, cd), order);
        _mm256_storeu_si256(q.as_mut_ptr().add(i) as *mut __m256i, bytes);
        i += 32;
    }
    encode_portable(&x[i..len], inv, zero, &mut q[i..len]);
}

fn quantize_row_at(tier: Isa, x: &[f32], q: &mut [u8]) -> (f32, i32) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2(x: &[f32], q: &mut [u8]) -> (f32, i32) {
            // SAFETY: this function runs only where the CPU has AVX2.
            quantize_row_impl(
                x,
                q,
                |x| unsafe { range_avx2(x) },
                |x, inv, zero, q| unsafe { encode_avx2(x, inv, zero, q) },
            )
        }
        if tier >= Isa::Avx2 {
            // SAFETY: the tier is at most what the CPU has, and the CPU has the features.
            return unsafe { avx2(x, q) };
        }
    }
    let _ = tier;
    quantize_row_impl(x, q, range_portable, encode_portable)
}

/// A (N, K) weight quantised per output channel (`w[j][k] ≈ scale[j]·q`, `|q| ≤ 63`) and packed into panels.
#[derive(Debug, Clone)]
pub struct PackedI8 {
    n: usize,
    k: usize,
    kp: usize,
    panels: Vec<i8>,
    scale: Vec<f32>,
    /// Σ_k q[j][k]: the zero point's correction.
    col_sums: Vec<i32>,
}

impl PackedI8 {
    /// Quantises and packs the row-major (N, K) weight `w`. A non-finite weight is an error naming its place.
    pub fn new(n: usize, k: usize, w: &[f32]) -> Result<Self, String> {
        if w.len() != n * k || n == 0 || k == 0 {
            return Err(format!(
                "int8 weight: {n}×{k} from {} values (expected a non-empty N × K)",
                w.len()
            ));
        }
        if let Some(at) = w.iter().position(|v| !v.is_finite()) {
            return Err(format!(
                "int8 weight: value {} at row {}, column {} is not finite",
                w[at],
                at / k,
                at % k
            ));
        }
        let kp = k.div_ceil(KG) * KG;
        let np = n.div_ceil(NR) * NR;
        let mut panels = vec![0i8; np * kp];
        let mut scale = vec![1f32; n];
        let mut col_sums = vec![0i32; n];
        for j in 0..n {
            let row = &w[j * k..(j + 1) * k];
            let max = row.iter().fold(0f32, |m, v| m.max(v.abs()));
            let s = if max > 0.0 {
                max / WEIGHT_MAX as f32
            } else {
                1.0
            };
            let inv = 1.0 / s;
            let (p, c) = (j / NR, j % NR);
            let panel = &mut panels[p * kp * NR..(p + 1) * kp * NR];
            let mut sum = 0i32;
            for (kk, &v) in row.iter().enumerate() {
                let q = round_small_ties_even(v * inv).clamp(-WEIGHT_MAX as f32, WEIGHT_MAX as f32)
                    as i32;
                sum += q;
                panel[(kk / KG) * KG * NR + c * KG + kk % KG] = q as i8;
            }
            scale[j] = s;
            col_sums[j] = sum;
        }
        Ok(Self {
            n,
            k,
            kp,
            panels,
            scale,
            col_sums,
        })
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn k(&self) -> usize {
        self.k
    }

    /// Channel `j`'s scale.
    pub fn scale(&self, j: usize) -> f32 {
        self.scale[j]
    }

    /// Weight code (j, k), read back from the panels.
    pub fn code(&self, j: usize, k: usize) -> i8 {
        self.panels[(j / NR) * self.kp * NR + (k / KG) * KG * NR + (j % NR) * KG + k % KG]
    }

    /// The values the codes stand for (N × K, row-major).
    pub fn dequantize(&self) -> Vec<f32> {
        (0..self.n)
            .flat_map(|j| (0..self.k).map(move |k| self.scale[j] * self.code(j, k) as f32))
            .collect()
    }

    fn panel(&self, p: usize) -> &[i8] {
        &self.panels[p * self.panel_len()..(p + 1) * self.panel_len()]
    }

    /// Codes per panel.
    fn panel_len(&self) -> usize {
        self.kp * NR
    }

    fn panels(&self) -> usize {
        self.n.div_ceil(NR)
    }
}

/// One tile of integer sums added to `acc`: [`MR`] rows of `a` (stride `lda` bytes) against one panel, over
/// `groups` groups of 4 k.
type TileFn = unsafe fn(a: &[u8], lda: usize, b: &[i8], groups: usize, acc: &mut Tile);

/// [`MR`] rows × [`NR`] channels of int32 sums.
type Tile = [[i32; NR]; MR];

/// The reference: exact integer sums.
fn tile_portable(a: &[u8], lda: usize, b: &[i8], groups: usize, acc: &mut Tile) {
    for g in 0..groups {
        let bg = &b[g * KG * NR..(g + 1) * KG * NR];
        for (r, acc) in acc.iter_mut().enumerate() {
            let ar = &a[r * lda + g * KG..r * lda + (g + 1) * KG];
            for (c, acc) in acc.iter_mut().enumerate() {
                let bc = &bg[c * KG..(c + 1) * KG];
                *acc += ar
                    .iter()
                    .zip(bc)
                    .map(|(&x, &w)| x as i32 * w as i32)
                    .sum::<i32>();
            }
        }
    }
}

/// A 256-bit tile: [`MR`] rows × 16 channels in two 8-lane i32 accumulators per row, `$dot(acc, a, b)` adding
/// to each lane the four products of the broadcast activation bytes `a` and its channel's weight bytes in `b`.
/// The AVX2 and AVX-VNNI forms differ only in that step.
macro_rules! tile_256 {
    ($(#[$doc:meta])* $name:ident, $features:literal, $dot:expr) => {
        $(#[$doc])*
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        unsafe fn $name(a: &[u8], lda: usize, b: &[i8], groups: usize, out: &mut Tile) {
            use std::arch::x86_64::*;
            assert!(a.len() >= (MR - 1) * lda + groups * KG && b.len() >= groups * KG * NR);
            let dot = $dot;
            let mut acc = [[_mm256_setzero_si256(); 2]; MR];
            for (acc, o) in acc.iter_mut().zip(out.iter()) {
                acc[0] = _mm256_loadu_si256(o.as_ptr() as *const __m256i);
                acc[1] = _mm256_loadu_si256(o.as_ptr().add(8) as *const __m256i);
            }
            let (ap, bp) = (a.as_ptr(), b.as_ptr());
            for g in 0..groups {
                // SAFETY: the assert above bounds every offset read here.
                let b0 = _mm256_loadu_si256(bp.add(g * KG * NR) as *const __m256i);
                let b1 = _mm256_loadu_si256(bp.add(g * KG * NR + 32) as *const __m256i);
                for (r, acc) in acc.iter_mut().enumerate() {
                    let av =
                        _mm256_set1_epi32((ap.add(r * lda + g * KG) as *const i32).read_unaligned());
                    acc[0] = dot(acc[0], av, b0);
                    acc[1] = dot(acc[1], av, b1);
                }
            }
            for (o, acc) in out.iter_mut().zip(&acc) {
                _mm256_storeu_si256(o.as_mut_ptr() as *mut __m256i, acc[0]);
                _mm256_storeu_si256(o.as_mut_ptr().add(8) as *mut __m256i, acc[1]);
            }
        }
    };
}

tile_256!(
    /// `vpmaddubsw` (u8 × s8 pairs → i16, exact for |w| ≤ 63) → `vpmaddwd` by ones (→ i32 sums of 4) →
    /// `vpaddd`.
    ///
    /// What bounds it: its multiplies, two per 32 multiply-adds (80–91 GMAC/s a thread on an AMD EPYC Zen 3;
    /// a 6-row tile, with fewer loads per multiply-add, ran no faster, and fewer multiplies did). Adding two
    /// groups' `vpmaddubsw` in i16 before one `vpmaddwd` (three multiplies per 64) ran at 92–98 GMAC/s on one
    /// thread, but the forward on both only 0.97× as long (283 against 291 ms), and two pairs fit i16 only
    /// with weights |w| ≤ 32 (or activations ≤ 181 and weights ≤ 45): on the quickstart's models either cost
    /// DCPT at night about half a success point against these codes (`scripts/precision_shift.py`, 1200
    /// scenes, int8 − fp32 −0.60 and −0.63 against −0.09; NOTES, tenth session), leaving the gate of `auto`
    /// unresolved. Not kept.
    tile_avx2,
    "avx2,fma",
    {
        let ones = _mm256_set1_epi16(1);
        move |acc, a, b| _mm256_add_epi32(acc, _mm256_madd_epi16(_mm256_maddubs_epi16(a, b), ones))
    }
);

tile_256!(
    /// `vpdpbusd` (AVX-VNNI, the VEX form: u8 × s8, four products summed into each i32 lane without
    /// intermediate saturation): one instruction where the AVX2 form takes three.
    tile_avx_vnni,
    "avx2,fma,avxvnni",
    |acc, a, b| _mm256_dpbusd_avx_epi32(acc, a, b)
);

/// A 512-bit tile: [`MR`] rows × 16 channels, a group's 16 channels × 4 k in one register, so one `$dot(acc,
/// a, b)` per row and group (adding to each lane the four products of the broadcast activation bytes `a` and
/// its channel's weight bytes in `b`). The AVX512-VNNI and AVX-512BW forms differ only in that step.
macro_rules! tile_512 {
    ($(#[$doc:meta])* $name:ident, $features:literal, $dot:expr) => {
        $(#[$doc])*
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        unsafe fn $name(a: &[u8], lda: usize, b: &[i8], groups: usize, out: &mut Tile) {
            use std::arch::x86_64::*;
            assert!(a.len() >= (MR - 1) * lda + groups * KG && b.len() >= groups * KG * NR);
            let dot = $dot;
            let mut acc = [_mm512_setzero_si512(); MR];
            for (acc, o) in acc.iter_mut().zip(out.iter()) {
                *acc = _mm512_loadu_si512(o.as_ptr() as *const _);
            }
            let (ap, bp) = (a.as_ptr(), b.as_ptr());
            for g in 0..groups {
                // SAFETY: the assert above bounds every offset read here.
                let bv = _mm512_loadu_si512(bp.add(g * KG * NR) as *const _);
                for (r, acc) in acc.iter_mut().enumerate() {
                    let av = _mm512_set1_epi32((ap.add(r * lda + g * KG) as *const i32).read_unaligned());
                    *acc = dot(*acc, av, bv);
                }
            }
            for (o, acc) in out.iter_mut().zip(&acc) {
                _mm512_storeu_si512(o.as_mut_ptr() as *mut _, *acc);
            }
        }
    };
}

tile_512!(
    /// `vpdpbusd` on 512-bit registers (AVX512-VNNI).
    tile_avx512_vnni,
    "avx512f,avx512vnni",
    |acc, a, b| _mm512_dpbusd_epi32(acc, a, b)
);

tile_512!(
    /// `vpmaddubsw` → `vpmaddwd` by ones → `vpaddd` on 512-bit registers (AVX-512BW: the AVX2 form at twice
    /// the width, for AVX-512 CPUs without VNNI such as Intel Skylake-SP).
    tile_avx512bw,
    "avx512f,avx512bw",
    {
        let ones = _mm512_set1_epi16(1);
        move |acc, a, b| _mm512_add_epi32(acc, _mm512_madd_epi16(_mm512_maddubs_epi16(a, b), ones))
    }
);

/// Rows of the 512-bit forms' wide tile ([`WideTileFn`]): two [`MR`]-row tiles at once.
#[cfg(target_arch = "x86_64")]
const WIDE_ROWS: usize = 2 * MR;
/// The most neighbouring panels the 512-bit forms' wide tile spans.
#[cfg(target_arch = "x86_64")]
const WIDE_PANELS: usize = 3;
/// The int32 sums the 512-bit forms' wide tile carries from a block of K to the next (rows × panels × lanes).
#[cfg(target_arch = "x86_64")]
const WIDE_SUMS: usize = WIDE_ROWS * WIDE_PANELS * NR;
/// Rows of the AVX-VNNI form's wide tile: two halves of 6 rows against one panel, each half 12 accumulators
/// (6 rows × 2 registers: enough independent sums to cover `vpdpbusd`'s latency at two a cycle, with the two
/// weight registers and the broadcast in the 16 that AVX2 has); 12 is a multiple of [`MR`].
#[cfg(target_arch = "x86_64")]
const AVX_VNNI_WIDE_ROWS: usize = 12;

/// A form's wide tile and its shape.
#[derive(Clone, Copy)]
struct WideForm {
    tile: WideTileFn,
    /// Rows one tile takes (a multiple of [`MR`]), their codes interleaved by [`interleave_rows`].
    rows: usize,
    /// The most neighbouring panels one tile spans.
    panels: usize,
}

impl WideForm {
    /// The int32 sums one tile carries from a block of K to the next (rows × panels × lanes).
    fn sums(&self) -> usize {
        self.rows * self.panels * NR
    }
}
/// Groups of 4 k per block of K for the wide tiles: a span's block of weights (3 panels × K = 768, 36 KiB)
/// stays in L1 while the chunk's four wide tiles pass it. Over the whole of fc2's K = 3072 (144 KiB) each
/// tile streamed the span from L2, and fc2 ran at 199–209 GMAC/s a thread against 222–250 for the
/// K = 768 shapes (Intel Xeon, Ice Lake).
const WIDE_K_GROUPS: usize = 192;

/// The int32 sums of a form's rows ([`WideForm::rows`], R) against `span` (≤ [`WideForm::panels`])
/// neighbouring panels over a block of K (`groups` groups of 4 k; panel `q` of the span at `b[q·panel_len..]`),
/// from the rows' codes interleaved by [`interleave_rows`] (`a[(g·R + r)·4..]` holds row `r`'s group `g`), so
/// that the broadcasts come from one stream at fixed offsets; the sums start from `carried` (a previous block
/// of K's [`WideOut::Carry`]) or from zero, and go to `out`.
type WideTileFn = unsafe fn(
    a: &[u8],
    b: &[i8],
    panel_len: usize,
    span: usize,
    groups: usize,
    carried: Option<&[i32]>,
    out: WideOut,
);

/// Where a wide tile's sums go.
enum WideOut<'a> {
    /// Into the [`MR`]-row tiles of a span of one panel (what the forms are compared by).
    Sums(&'a mut [Tile]),
    /// Kept for the next block of K: [`WideForm::sums`] values, row by row, each row's span of panels.
    Carry(&'a mut [i32]),
    /// Dequantised straight from the registers, as [`dequant_portable`] computes them, into `cols` (≤ 16 ·
    /// span) columns of the form's rows at `dst` (stride `ld`): the rows' zero points and scales, the span's
    /// columns' weights.
    Dequant {
        zero: &'a [i32],
        scale: &'a [f32],
        weights: PanelWeights<'a>,
        dst: *mut f32,
        ld: usize,
        cols: usize,
    },
}

/// A wide tile ([`WideTileFn`]) on 8 rows and up to three panels: up to 24 accumulators, one weight load per
/// panel and 8 broadcasts per group (11 loads to 24 `$dot`s), kept in registers over a block of K (up to
/// [`WIDE_K_GROUPS`] groups; the span's block of panels stays in L1 for the chunk's wide tiles) and
/// dequantised from there after the last block. `$span` is the form on `P` panels, `$name` picks it.
macro_rules! wide_tile_512 {
    ($(#[$doc:meta])* $name:ident, $span:ident, $features:literal, $dot:expr) => {
        $(#[$doc])*
        ///
        /// # Safety
        /// The CPU has the form's instructions; `Dequant`'s `dst` addresses [`WIDE_ROWS`] rows of `cols`
        /// writable values `ld` apart.
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        unsafe fn $name(
            a: &[u8],
            b: &[i8],
            panel_len: usize,
            span: usize,
            groups: usize,
            carried: Option<&[i32]>,
            out: WideOut,
        ) {
            match span {
                3 => $span::<3>(a, b, panel_len, groups, carried, out),
                2 => $span::<2>(a, b, panel_len, groups, carried, out),
                _ => $span::<1>(a, b, panel_len, groups, carried, out),
            }
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        unsafe fn $span<const P: usize>(
            a: &[u8],
            b: &[i8],
            panel_len: usize,
            groups: usize,
            carried: Option<&[i32]>,
            out: WideOut,
        ) {
            use std::arch::x86_64::*;
            assert!(
                a.len() >= groups * KG * WIDE_ROWS
                    && b.len() >= (P - 1) * panel_len + groups * KG * NR
                    && panel_len >= groups * KG * NR
                    && carried.is_none_or(|c| c.len() >= WIDE_SUMS)
            );
            let dot = $dot;
            let mut acc = [[_mm512_setzero_si512(); P]; WIDE_ROWS];
            if let Some(c) = carried {
                for (r, acc) in acc.iter_mut().enumerate() {
                    for (q, acc) in acc.iter_mut().enumerate() {
                        *acc = _mm512_loadu_si512(c.as_ptr().add((r * WIDE_PANELS + q) * NR) as *const _);
                    }
                }
            }
            let (ap, bp) = (a.as_ptr(), b.as_ptr());
            for g in 0..groups {
                // SAFETY: the assert above bounds every offset read here.
                let mut w = [_mm512_setzero_si512(); P];
                for (q, w) in w.iter_mut().enumerate() {
                    *w = _mm512_loadu_si512(bp.add(q * panel_len + g * KG * NR) as *const _);
                }
                let ag = ap.add(g * KG * WIDE_ROWS);
                for (r, acc) in acc.iter_mut().enumerate() {
                    let av = _mm512_set1_epi32((ag.add(r * KG) as *const i32).read_unaligned());
                    for (acc, w) in acc.iter_mut().zip(&w) {
                        *acc = dot(*acc, av, *w);
                    }
                }
            }
            match out {
                WideOut::Sums(tiles) => {
                    assert!(P == 1 && tiles.len() == WIDE_ROWS / MR);
                    for (r, acc) in acc.iter().enumerate() {
                        _mm512_storeu_si512(tiles[r / MR][r % MR].as_mut_ptr() as *mut _, acc[0]);
                    }
                }
                WideOut::Carry(c) => {
                    assert!(c.len() >= WIDE_SUMS);
                    for (r, acc) in acc.iter().enumerate() {
                        for (q, acc) in acc.iter().enumerate() {
                            _mm512_storeu_si512(
                                c.as_mut_ptr().add((r * WIDE_PANELS + q) * NR) as *mut _,
                                *acc,
                            );
                        }
                    }
                }
                WideOut::Dequant {
                    zero,
                    scale,
                    weights: (w_scale, col_sums, bias),
                    dst,
                    ld,
                    cols,
                } => {
                    assert!(
                        zero.len() >= WIDE_ROWS
                            && scale.len() >= WIDE_ROWS
                            && cols > (P - 1) * NR
                            && cols <= P * NR
                            && w_scale.len() >= cols
                            && col_sums.len() >= cols
                            && bias.len() >= cols
                    );
                    for q in 0..P {
                        let c0 = q * NR;
                        let n = (cols - c0).min(NR);
                        let mask: __mmask16 = ((1u32 << n) - 1) as u16;
                        let w_scale = _mm512_maskz_loadu_ps(mask, w_scale.as_ptr().add(c0));
                        let col_sums = _mm512_maskz_loadu_epi32(mask, col_sums.as_ptr().add(c0));
                        let bias = _mm512_maskz_loadu_ps(mask, bias.as_ptr().add(c0));
                        for (r, acc) in acc.iter().enumerate() {
                            let z = _mm512_mullo_epi32(_mm512_set1_epi32(zero[r]), col_sums);
                            let v = _mm512_cvtepi32_ps(_mm512_sub_epi32(acc[q], z));
                            let k = _mm512_mul_ps(_mm512_set1_ps(scale[r]), w_scale);
                            let y = _mm512_add_ps(_mm512_mul_ps(v, k), bias);
                            _mm512_mask_storeu_ps(dst.add(r * ld + c0), mask, y);
                        }
                    }
                }
            }
        }
    };
}

wide_tile_512!(
    /// The AVX512-VNNI form on 8 rows and up to three panels: up to 24 accumulators, one weight load per panel
    /// and 8 broadcasts per group (11 loads to 24 `vpdpbusd`), kept in registers over a block of K (up to
    /// [`WIDE_K_GROUPS`] groups; the span's block of panels stays in L1 for the chunk's wide tiles) and
    /// dequantised from there after the last block: 199–250 GMAC/s a thread on the ViT-B block shapes. With the
    /// 4-row tile of one panel (4 accumulators) `vpdpbusd`'s latency left the form at 73–115, and 16 rows of one
    /// panel (17 loads to 16 `vpdpbusd`) at 125–150 (Intel Xeon, Ice Lake, `cargo bench -p dcpt-kernels --bench
    /// int8_gemm`).
    wide_tile_avx512_vnni,
    wide_tile_avx512_vnni_span,
    "avx512f,avx512vnni",
    |acc, a, b| _mm512_dpbusd_epi32(acc, a, b)
);

wide_tile_512!(
    /// The AVX-512BW form (`vpmaddubsw` → `vpmaddwd` by ones → `vpaddd`) of the wide tile: two multiplies where
    /// VNNI has one, for AVX-512 CPUs without VNNI (Intel Skylake-SP and -X).
    wide_tile_avx512bw,
    wide_tile_avx512bw_span,
    "avx512f,avx512bw",
    {
        let ones = _mm512_set1_epi16(1);
        move |acc, a, b| _mm512_add_epi32(acc, _mm512_madd_epi16(_mm512_maddubs_epi16(a, b), ones))
    }
);

/// `count` rows of codes from `rows` (stride `kp` bytes, `kp` a multiple of 4) interleaved group by group
/// into `out` for a [`WideTileFn`].
fn interleave_rows(rows: &[u8], kp: usize, count: usize, out: &mut [u8]) {
    for r in 0..count {
        let row = &rows[r * kp..(r + 1) * kp];
        for (g, group) in row.chunks_exact(KG).enumerate() {
            out[(g * count + r) * KG..][..KG].copy_from_slice(group);
        }
    }
}

/// The AVX-VNNI form's wide tile ([`AVX_VNNI_WIDE_ROWS`] rows × one panel, in two halves of 6 rows): 12
/// accumulators a half where its 4-row tile has 8, which leaves `vpdpbusd`'s latency uncovered. The sums go
/// through memory once at the end of a block of K (12 × 16 values) and are dequantised by [`dequant_avx2`].
///
/// # Safety
/// The CPU has AVX2, FMA and AVX-VNNI; `Dequant`'s `dst` addresses [`AVX_VNNI_WIDE_ROWS`] rows of `cols`
/// writable values `ld` apart.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,avxvnni")]
unsafe fn wide_tile_avx_vnni(
    a: &[u8],
    b: &[i8],
    panel_len: usize,
    span: usize,
    groups: usize,
    carried: Option<&[i32]>,
    out: WideOut,
) {
    use std::arch::x86_64::*;
    const ROWS: usize = AVX_VNNI_WIDE_ROWS;
    const HALF: usize = ROWS / 2;
    assert!(
        span == 1
            && a.len() >= groups * KG * ROWS
            && b.len() >= groups * KG * NR
            && panel_len >= groups * KG * NR
            && carried.is_none_or(|c| c.len() >= ROWS * NR)
    );
    let mut sums = [[0i32; NR]; ROWS];
    if let Some(c) = carried {
        for (r, row) in sums.iter_mut().enumerate() {
            row.copy_from_slice(&c[r * NR..(r + 1) * NR]);
        }
    }
    let (ap, bp) = (a.as_ptr(), b.as_ptr());
    for (h, half) in sums.chunks_exact_mut(HALF).enumerate() {
        let r0 = h * HALF;
        let mut acc = [[_mm256_setzero_si256(); 2]; HALF];
        for (acc, row) in acc.iter_mut().zip(half.iter()) {
            acc[0] = _mm256_loadu_si256(row.as_ptr() as *const __m256i);
            acc[1] = _mm256_loadu_si256(row.as_ptr().add(8) as *const __m256i);
        }
        for g in 0..groups {
            // SAFETY: the assert above bounds every offset read here.
            let b0 = _mm256_loadu_si256(bp.add(g * KG * NR) as *const __m256i);
            let b1 = _mm256_loadu_si256(bp.add(g * KG * NR + 32) as *const __m256i);
            let ag = ap.add((g * ROWS + r0) * KG);
            for (r, acc) in acc.iter_mut().enumerate() {
                let av = _mm256_set1_epi32((ag.add(r * KG) as *const i32).read_unaligned());
                acc[0] = _mm256_dpbusd_avx_epi32(acc[0], av, b0);
                acc[1] = _mm256_dpbusd_avx_epi32(acc[1], av, b1);
            }
        }
        for (acc, row) in acc.iter().zip(half.iter_mut()) {
            _mm256_storeu_si256(row.as_mut_ptr() as *mut __m256i, acc[0]);
            _mm256_storeu_si256(row.as_mut_ptr().add(8) as *mut __m256i, acc[1]);
        }
    }
    match out {
        WideOut::Sums(tiles) => {
            assert!(tiles.len() == ROWS / MR);
            for (r, row) in sums.iter().enumerate() {
                tiles[r / MR][r % MR] = *row;
            }
        }
        WideOut::Carry(c) => {
            assert!(c.len() >= ROWS * NR);
            for (r, row) in sums.iter().enumerate() {
                c[r * NR..(r + 1) * NR].copy_from_slice(row);
            }
        }
        WideOut::Dequant {
            zero,
            scale,
            weights,
            dst,
            ld,
            cols,
        } => {
            assert!(zero.len() >= ROWS && scale.len() >= ROWS && (1..=NR).contains(&cols));
            for (r, row) in sums.iter().enumerate() {
                let dst = std::slice::from_raw_parts_mut(dst.add(r * ld), cols);
                dequant_avx2(&row[..cols], zero[r], scale[r], weights, dst);
            }
        }
    }
}

/// The forms of the int8 micro-kernel. Each gives the portable form's int32 sums exactly (the products are
/// exact and `vpmaddubsw` cannot saturate with 7-bit weights), so which one runs changes no output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Int8Kernel {
    Portable,
    /// `vpmaddubsw` → `vpmaddwd` → `vpaddd` (AVX2).
    Avx2,
    /// `vpdpbusd`, VEX form (AVX-VNNI: Alder Lake and later, Sapphire Rapids, Zen 5).
    AvxVnni,
    /// `vpmaddubsw` → `vpmaddwd` → `vpaddd` on 512-bit registers (AVX-512BW without VNNI: Skylake-SP/X).
    Avx512Bw,
    /// `vpdpbusd`, EVEX form on 512-bit registers (AVX512-VNNI: Cascade Lake and later, Zen 4).
    Avx512Vnni,
    /// `tdpbusd` on AMX tiles (AMX-INT8: Sapphire Rapids and later) for whole tiles of 16 rows × 64 k, the
    /// AVX512-VNNI form for the rows and k left over.
    AmxInt8,
}

impl Int8Kernel {
    /// Every form, slowest first.
    pub const ALL: [Int8Kernel; 6] = [
        Int8Kernel::Portable,
        Int8Kernel::Avx2,
        Int8Kernel::AvxVnni,
        Int8Kernel::Avx512Bw,
        Int8Kernel::Avx512Vnni,
        Int8Kernel::AmxInt8,
    ];

    /// The fastest form at `tier` (AMX-INT8 at the amx tier, the AVX-512 ones from avx512, VNNI before BW,
    /// AVX-VNNI from avx2), where the CPU has its instructions (and, for the tiles, the process their
    /// permission).
    pub fn for_tier(tier: Isa) -> Self {
        Self::ALL
            .into_iter()
            .rev()
            .find(|k| k.tier() <= tier && k.cpu_has())
            .unwrap_or(Int8Kernel::Portable)
    }

    /// The lowest tier this form runs at.
    fn tier(self) -> Isa {
        match self {
            Int8Kernel::Portable => Isa::Portable,
            Int8Kernel::Avx2 | Int8Kernel::AvxVnni => Isa::Avx2,
            Int8Kernel::Avx512Bw | Int8Kernel::Avx512Vnni => Isa::Avx512,
            Int8Kernel::AmxInt8 => Isa::Amx,
        }
    }

    /// Whether this process may run it: the CPU has its instructions and the `DCPT_CPU` cap allows its tier.
    pub fn runs_here(self) -> bool {
        self.tier() <= detect::isa() && self.cpu_has()
    }

    /// Whether the CPU (whatever the cap) has its instructions; for the AMX form also whether this process may
    /// run the tiles at all (Linux's permission, and `DCPT_NO_AMX`, which [`detect::amx_available`] probes).
    fn cpu_has(self) -> bool {
        match self {
            Int8Kernel::Portable => true,
            Int8Kernel::Avx2 => detect::cpu_isa() >= Isa::Avx2,
            Int8Kernel::AvxVnni => detect::cpu_has_avx_vnni(),
            // The avx512 tier is F, BW and VL.
            Int8Kernel::Avx512Bw => detect::cpu_isa() >= Isa::Avx512,
            Int8Kernel::Avx512Vnni => detect::cpu_has_avx512_vnni(),
            Int8Kernel::AmxInt8 => detect::cpu_has_amx_int8() && detect::amx_available(),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Int8Kernel::Portable => "portable",
            Int8Kernel::Avx2 => "avx2 (vpmaddubsw)",
            Int8Kernel::AvxVnni => "avx-vnni (vpdpbusd)",
            Int8Kernel::Avx512Bw => "avx512bw (vpmaddubsw)",
            Int8Kernel::Avx512Vnni => "avx512-vnni (vpdpbusd)",
            Int8Kernel::AmxInt8 => "amx-int8 (tdpbusd)",
        }
    }

    /// The form's wide tile, where it has one (the VNNI forms and the 512-bit ones, whose 4-row tile leaves
    /// part of the multiplies' throughput unused).
    fn wide_tile(self) -> Option<WideForm> {
        #[cfg(target_arch = "x86_64")]
        {
            let wide_512 = |tile| WideForm {
                tile,
                rows: WIDE_ROWS,
                panels: WIDE_PANELS,
            };
            match self {
                Int8Kernel::Avx512Vnni => return Some(wide_512(wide_tile_avx512_vnni)),
                Int8Kernel::Avx512Bw => return Some(wide_512(wide_tile_avx512bw)),
                Int8Kernel::AvxVnni => {
                    return Some(WideForm {
                        tile: wide_tile_avx_vnni,
                        rows: AVX_VNNI_WIDE_ROWS,
                        panels: 1,
                    })
                }
                _ => {}
            }
        }
        None
    }

    fn tile(self) -> TileFn {
        #[cfg(target_arch = "x86_64")]
        match self {
            Int8Kernel::Portable => {}
            Int8Kernel::Avx2 => return tile_avx2,
            Int8Kernel::AvxVnni => return tile_avx_vnni,
            Int8Kernel::Avx512Bw => return tile_avx512bw,
            Int8Kernel::Avx512Vnni | Int8Kernel::AmxInt8 => return tile_avx512_vnni,
        }
        tile_portable
    }
}

impl std::fmt::Display for Int8Kernel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The int32 sums `Σ_k a[i][k]·q[j][k]` (m × n, row-major) with `kernel`: what the kernels are compared by.
///
/// # Panics
/// Where `kernel` cannot run here ([`Int8Kernel::runs_here`]).
pub fn gemm_i32_with(kernel: Int8Kernel, a: &QuantizedRows, b: &PackedI8) -> Vec<i32> {
    assert_eq!(a.k, b.k, "int8 gemm: K of {} against {}", a.k, b.k);
    assert!(
        kernel.runs_here(),
        "int8 gemm: the {kernel} kernel cannot run here"
    );
    let (m, n) = (a.m, b.n);
    let sums_of = Sums::new(kernel);
    let mut out = vec![0i32; m * n];
    let mut scratch = ChunkScratch::new(&sums_of, a.kp);
    let chunk = sums_of.chunk_rows();
    for first in (0..m).step_by(chunk) {
        let rows = chunk.min(m - first);
        scratch.load(&sums_of, a, first, rows);
        for p in 0..b.panels() {
            let sums = &mut scratch.sums[..rows.div_ceil(MR)];
            sums_of.accumulate(a, b.panel(p), (first, rows), &scratch.interleaved, sums);
            let cols = (n - p * NR).min(NR);
            for r in 0..rows {
                out[(first + r) * n + p * NR..][..cols]
                    .copy_from_slice(&sums[r / MR][r % MR][..cols]);
            }
        }
    }
    out
}

/// How one kernel form sums a chunk of rows against a panel: wide tiles while their rows remain (where the
/// form has them), then [`MR`]-row tiles.
struct Sums {
    tile: TileFn,
    wide: Option<WideForm>,
    /// Whole tiles of [`AMX_ROWS`] rows on AMX-INT8 ([`Int8Kernel::AmxInt8`]).
    amx: bool,
}

/// Rows of one AMX tile of sums (and of activation codes).
const AMX_ROWS: usize = 16;
/// Groups of 4 k in one `tdpbusd` step: a tile row of 64 activation codes.
const AMX_STEP_GROUPS: usize = 16;

impl Sums {
    fn new(kernel: Int8Kernel) -> Self {
        Self {
            tile: kernel.tile(),
            wide: kernel.wide_tile(),
            amx: kernel == Int8Kernel::AmxInt8,
        }
    }

    /// Rows of a chunk of `rows` that AMX tiles take: whole tiles of [`AMX_ROWS`], where K (padded to `kp`)
    /// holds at least one whole step.
    fn amx_rows(&self, rows: usize, kp: usize) -> usize {
        if self.amx && kp / KG >= AMX_STEP_GROUPS {
            rows / AMX_ROWS * AMX_ROWS
        } else {
            0
        }
    }

    /// `out` ← the int32 sums of `rows` rows from `first` (a multiple of [`AMX_ROWS`]) against `nt` (1 or 2)
    /// neighbouring panels from `panels` (`panel_len` bytes apart), as [`MR`]-row tiles, one panel's
    /// `rows / MR` tiles after the other's: AMX-INT8 over the whole steps of 64 k, the 4-row tile adding the
    /// groups left over.
    ///
    /// # Safety
    /// The form is [`Int8Kernel::AmxInt8`] and runs here; the tiles are configured on this thread
    /// (`amx::Tiles::configure`).
    #[cfg(target_arch = "x86_64")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn amx_sums(
        &self,
        a: &QuantizedRows,
        panels: &[i8],
        panel_len: usize,
        nt: usize,
        first: usize,
        rows: usize,
        out: &mut [Tile],
    ) {
        let groups = a.kp / KG;
        let steps = groups / AMX_STEP_GROUPS;
        let done = steps * AMX_STEP_GROUPS;
        let per_panel = rows / MR;
        assert!(
            (1..=2).contains(&nt)
                && rows.is_multiple_of(AMX_ROWS)
                && steps > 0
                && first + rows <= a.m
                && out.len() >= nt * per_panel
                && panel_len >= groups * KG * NR
                && panels.len() >= (nt - 1) * panel_len + groups * KG * NR,
            "int8 amx sums: {rows} rows from {first} of {}, {nt} panels of {panel_len} bytes in {}",
            a.m,
            panels.len()
        );
        let (out0, out1) = out.split_at_mut(per_panel);
        let b = panels.as_ptr();
        for r0 in (0..rows).step_by(2 * AMX_ROWS) {
            let rows_a = a.data[(first + r0) * a.kp..].as_ptr();
            let t0 = r0 / MR;
            let o = [
                out0[t0..].as_mut_ptr() as *mut i32,
                if nt == 2 {
                    out1[t0..].as_mut_ptr() as *mut i32
                } else {
                    std::ptr::null_mut()
                },
            ];
            // SAFETY: the assert above bounds the rows, panels and tiles the block reads and writes.
            match (rows - r0 >= 2 * AMX_ROWS, nt == 2) {
                (true, true) => amx::int8_tile_block::<2, 2>(rows_a, a.kp, b, panel_len, steps, o),
                (true, false) => amx::int8_tile_block::<2, 1>(rows_a, a.kp, b, panel_len, steps, o),
                (false, true) => amx::int8_tile_block::<1, 2>(rows_a, a.kp, b, panel_len, steps, o),
                (false, false) => {
                    amx::int8_tile_block::<1, 1>(rows_a, a.kp, b, panel_len, steps, o)
                }
            }
        }
        if done < groups {
            for (q, tiles) in [out0, &mut out1[..]].into_iter().take(nt).enumerate() {
                let panel = &panels[q * panel_len + done * KG * NR..];
                for (t, acc) in tiles[..per_panel].iter_mut().enumerate() {
                    let i0 = first + t * MR;
                    (self.tile)(
                        &a.data[i0 * a.kp + done * KG..],
                        a.kp,
                        panel,
                        groups - done,
                        acc,
                    );
                }
            }
        }
    }

    /// Rows of a chunk of `rows` that the wide tiles take.
    fn wide_rows(&self, rows: usize) -> usize {
        self.wide.map_or(0, |w| rows / w.rows * w.rows)
    }

    /// Rows a task takes at a time ([`MC`] rounded up to whole wide tiles).
    fn chunk_rows(&self) -> usize {
        self.wide.map_or(MC, |w| MC.div_ceil(w.rows) * w.rows)
    }

    /// `sums` (zeroed here; one tile per [`MR`] rows) ← the int32 sums of rows `first..first + rows` of `a`
    /// against `panel`. `interleaved` holds the wide tiles' rows ([`ChunkScratch::load`]).
    fn accumulate(
        &self,
        a: &QuantizedRows,
        panel: &[i8],
        (first, rows): (usize, usize),
        interleaved: &[u8],
        sums: &mut [Tile],
    ) {
        let wide_tiles = self.wide_rows(rows) / MR;
        if let Some(wide) = self.wide {
            for (w, acc) in sums[..wide_tiles]
                .chunks_exact_mut(wide.rows / MR)
                .enumerate()
            {
                let rows_a = &interleaved[w * wide.rows * a.kp..];
                // SAFETY: `wide_tile` hands out the form of a kernel that runs here.
                unsafe {
                    (wide.tile)(
                        rows_a,
                        panel,
                        panel.len(),
                        1,
                        a.kp / KG,
                        None,
                        WideOut::Sums(acc),
                    )
                };
            }
        }
        let amx_tiles = self.amx_rows(rows, a.kp) / MR;
        #[cfg(target_arch = "x86_64")]
        if amx_tiles > 0 {
            // SAFETY: `amx` is set only for the AMX form, and the caller runs forms that run here; the tiles
            // are configured for these products.
            unsafe {
                let _tiles = amx::Tiles::configure();
                self.amx_sums(a, panel, panel.len(), 1, first, amx_tiles * MR, sums);
            }
        }
        let done = wide_tiles + amx_tiles;
        self.narrow(a, panel, first, &mut sums[done..], done);
    }

    /// `sums` (zeroed here) ← the int32 sums of the [`MR`]-row tiles from tile `skip` of the rows from
    /// `first`, K block by K block: a panel's K block stays in L1 while the chunk's tiles pass it.
    fn narrow(
        &self,
        a: &QuantizedRows,
        panel: &[i8],
        first: usize,
        sums: &mut [Tile],
        skip: usize,
    ) {
        let groups = a.kp / KG;
        sums.iter_mut().for_each(|t| *t = [[0; NR]; MR]);
        for g0 in (0..groups).step_by(K_BLOCK_GROUPS) {
            let g1 = (g0 + K_BLOCK_GROUPS).min(groups);
            let part = &panel[g0 * KG * NR..g1 * KG * NR];
            for (blk, acc) in sums.iter_mut().enumerate() {
                let i0 = first + (skip + blk) * MR;
                let rows_a = &a.data[i0 * a.kp + g0 * KG..];
                // SAFETY: the tile is the form of a kernel that runs here (`Int8Kernel::for_tier` or the caller's
                // check).
                unsafe { (self.tile)(rows_a, a.kp, part, g1 - g0, acc) };
            }
        }
    }
}

/// A task's buffers for its chunks of rows ([`Sums::chunk_rows`]): the tiles of sums and the wide tiles'
/// interleaved codes.
struct ChunkScratch {
    sums: Vec<Tile>,
    /// The AMX form's tiles of sums for two panels.
    amx: Vec<Tile>,
    interleaved: Vec<u8>,
    /// Each wide tile's sums between blocks of K ([`WIDE_K_GROUPS`]), in two halves (read one, write the
    /// other).
    carried: Vec<i32>,
}

impl ChunkScratch {
    /// For `sums_of`'s form at K padded to `kp` (the interleaved codes and the carried sums only where the
    /// form has wide tiles, the latter only where K spans more than one block).
    fn new(sums_of: &Sums, kp: usize) -> Self {
        let chunk = sums_of.chunk_rows();
        let interleaved = if sums_of.wide.is_some() {
            chunk * kp
        } else {
            0
        };
        let carried = match sums_of.wide {
            Some(w) if kp / KG > WIDE_K_GROUPS => 2 * chunk / w.rows * w.sums(),
            _ => 0,
        };
        Self {
            sums: vec![[[0i32; NR]; MR]; chunk / MR],
            amx: vec![[[0i32; NR]; MR]; if sums_of.amx { 2 * chunk / MR } else { 0 }],
            interleaved: vec![0u8; interleaved],
            carried: vec![0i32; carried],
        }
    }

    /// Interleaves the chunk's rows that the wide tiles take (once per chunk: every panel reads them).
    fn load(&mut self, sums_of: &Sums, a: &QuantizedRows, first: usize, rows: usize) {
        let Some(wide) = sums_of.wide else { return };
        let block = wide.rows * a.kp;
        for w in 0..sums_of.wide_rows(rows) / wide.rows {
            let src = &a.data[(first + w * wide.rows) * a.kp..][..block];
            interleave_rows(
                src,
                a.kp,
                wide.rows,
                &mut self.interleaved[w * block..(w + 1) * block],
            );
        }
    }
}

/// What is applied to each output element after dequantisation.
#[derive(Debug, Clone, Copy)]
pub enum Epilogue<'a> {
    Bias(&'a [f32]),
    /// Bias, then exact GELU.
    BiasGelu(&'a [f32]),
    /// Bias, then the residual's element (m × n, row-major) added.
    BiasResidual {
        bias: &'a [f32],
        residual: &'a [f32],
    },
}

/// `out (m × n) = epilogue(scale_a[i]·scale_b[j]·(Σ a·q − z_i·Σ_k q[j]))`: the rows split over the pool's
/// threads, each thread taking its rows [`MC`] at a time and walking the weight panel by panel for them (a
/// panel's K block stays in L1 while the chunk's tiles pass it, and the chunk's codes stay in L1/L2), then
/// applying the GELU or the residual to the chunk's whole rows while they are in cache.
pub fn linear(a: &QuantizedRows, b: &PackedI8, out: &mut [f32], epilogue: Epilogue) {
    linear_at(detect::isa(), a, b, out, epilogue)
}

/// Rows per chunk of a task (a multiple of [`MR`]): 32 rows of codes are 24 KiB at K = 768, and 32 output
/// rows of fc1 (N = 3072) are 384 KiB, which stay in L2 for the GELU pass.
const MC: usize = 32;

pub fn linear_at(tier: Isa, a: &QuantizedRows, b: &PackedI8, out: &mut [f32], epilogue: Epilogue) {
    let (m, n) = (a.m, b.n);
    assert_eq!(a.k, b.k, "int8 linear: K of {} against {}", a.k, b.k);
    assert_eq!(out.len(), m * n, "int8 linear: output of {}", out.len());
    let bias = match epilogue {
        Epilogue::Bias(b) | Epilogue::BiasGelu(b) | Epilogue::BiasResidual { bias: b, .. } => b,
    };
    assert_eq!(bias.len(), n, "int8 linear: {} biases for {n}", bias.len());
    if let Epilogue::BiasResidual { residual, .. } = epilogue {
        assert_eq!(
            residual.len(),
            m * n,
            "int8 linear: residual of {}",
            residual.len()
        );
    }
    let products = Products::new(tier, a, b, bias);
    let task = |(t, out): (usize, &mut [f32])| {
        let first = t * products.rows_per_task;
        let mut scratch = ChunkScratch::new(&products.sums_of, a.kp);
        let rows = products.sums_of.chunk_rows();
        for (c, chunk) in out.chunks_mut(rows * n).enumerate() {
            let first = first + c * rows;
            products.run(first, chunk, &mut scratch);
            match epilogue {
                Epilogue::Bias(_) => {}
                Epilogue::BiasGelu(_) => simd::gelu_fma_at(tier, chunk),
                Epilogue::BiasResidual { residual, .. } => chunk
                    .iter_mut()
                    .zip(&residual[first * n..])
                    .for_each(|(d, r)| *d += r),
            }
        }
    };
    if products.tasks == 1 {
        return task((0, out));
    }
    out.par_chunks_mut(products.rows_per_task * n)
        .enumerate()
        .for_each(task);
}

/// `gelu(dequant(A·Wᵀ) + bias)` quantised per row for the next int8 GEMM (the MLP's fc1 feeding fc2): each
/// chunk of [`MC`] rows is finished, passed through the GELU and quantised while it is in L2, so the m × n
/// f32 activations are never stored. The codes equal [`QuantizedRows::quantize`] of [`linear`]'s output.
pub fn linear_gelu_quantized(a: &QuantizedRows, b: &PackedI8, bias: &[f32]) -> QuantizedRows {
    linear_gelu_quantized_at(detect::isa(), a, b, bias)
}

pub fn linear_gelu_quantized_at(
    tier: Isa,
    a: &QuantizedRows,
    b: &PackedI8,
    bias: &[f32],
) -> QuantizedRows {
    let (m, n) = (a.m, b.n);
    assert_eq!(a.k, b.k, "int8 linear: K of {} against {}", a.k, b.k);
    assert_eq!(bias.len(), n, "int8 linear: {} biases for {n}", bias.len());
    let products = Products::new(tier, a, b, bias);
    let mut h = QuantizedRows::new(m, n);
    let kp = h.kp;
    let task = |(t, ((data, scale), zero)): RowsTask| {
        let first = t * products.rows_per_task;
        let mut scratch = ChunkScratch::new(&products.sums_of, a.kp);
        let chunk_rows = products.sums_of.chunk_rows();
        let mut chunk = vec![0f32; chunk_rows * n];
        let rows = scale.len();
        for r0 in (0..rows).step_by(chunk_rows) {
            let chunk = &mut chunk[..chunk_rows.min(rows - r0) * n];
            products.run(first + r0, chunk, &mut scratch);
            simd::gelu_fma_at(tier, chunk);
            for (r, row) in chunk.chunks_exact(n).enumerate() {
                let i = r0 + r;
                (scale[i], zero[i]) = quantize_row_at(tier, row, &mut data[i * kp..i * kp + n]);
            }
        }
    };
    let rows_per_task = products.rows_per_task;
    let (data, scale, zero) = (&mut h.data[..m * kp], &mut h.scale, &mut h.zero);
    if products.tasks == 1 {
        task((0, ((data, scale), zero)));
    } else {
        data.par_chunks_mut(rows_per_task * kp)
            .zip(scale.par_chunks_mut(rows_per_task))
            .zip(zero.par_chunks_mut(rows_per_task))
            .enumerate()
            .for_each(task);
    }
    h
}

/// The integer products and their dequantisation on one tier, and how the rows are split into tasks.
struct Products<'a> {
    sums_of: Sums,
    dequant: DequantFn,
    a: &'a QuantizedRows,
    b: &'a PackedI8,
    bias: &'a [f32],
    tasks: usize,
    /// Rows per task, a multiple of [`MR`] (so that every chunk starts on a tile).
    rows_per_task: usize,
}

impl<'a> Products<'a> {
    fn new(tier: Isa, a: &'a QuantizedRows, b: &'a PackedI8, bias: &'a [f32]) -> Self {
        let tasks = if a.m * b.n * a.k >= PARALLEL_MACS {
            super::threads()
        } else {
            1
        };
        Self {
            sums_of: Sums::new(Int8Kernel::for_tier(tier)),
            dequant: dequant_fn(tier),
            a,
            b,
            bias,
            tasks,
            rows_per_task: a.m.div_ceil(MR).div_ceil(tasks).max(1) * MR,
        }
    }

    /// `chunk` (rows × N, rows ≤ [`MC`]) ← `dequant(A·Wᵀ) + bias` for the rows from `first` (a multiple of
    /// [`MR`]), panel by panel.
    fn run(&self, first: usize, chunk: &mut [f32], scratch: &mut ChunkScratch) {
        let (a, b, n) = (self.a, self.b, self.b.n);
        let rows = chunk.len() / n;
        let wide_rows = self.sums_of.wide_rows(rows);
        scratch.load(&self.sums_of, a, first, rows);
        if let Some(wide) = self.sums_of.wide {
            // The wide tiles: spans of up to `wide.panels` panels, block of K by block of K, the sums carried
            // in between and dequantised after the last block.
            let (groups, sums_len) = (a.kp / KG, wide.sums());
            for p0 in (0..b.panels()).step_by(wide.panels) {
                let span = wide.panels.min(b.panels() - p0);
                let (c0, cols) = (p0 * NR, (n - p0 * NR).min(span * NR));
                let weights = (
                    &b.scale[c0..c0 + cols],
                    &b.col_sums[c0..c0 + cols],
                    &self.bias[c0..c0 + cols],
                );
                for (block, g0) in (0..groups.max(1)).step_by(WIDE_K_GROUPS).enumerate() {
                    let g1 = (g0 + WIDE_K_GROUPS).min(groups);
                    let panels = &b.panels[p0 * b.panel_len() + g0 * KG * NR..];
                    // The carried sums alternate between two halves: this block reads the previous block's
                    // half and writes the other.
                    let half = scratch.carried.len() / 2;
                    let (even, odd) = scratch.carried.split_at_mut(half);
                    let (from, to) = if block % 2 == 0 {
                        (odd, even)
                    } else {
                        (even, odd)
                    };
                    for w in 0..wide_rows / wide.rows {
                        let (r0, i0) = (w * wide.rows, first + w * wide.rows);
                        let carried = (block > 0).then(|| &from[w * sums_len..(w + 1) * sums_len]);
                        let out = if g1 < groups {
                            WideOut::Carry(&mut to[w * sums_len..(w + 1) * sums_len])
                        } else {
                            WideOut::Dequant {
                                zero: &a.zero[i0..i0 + wide.rows],
                                scale: &a.scale[i0..i0 + wide.rows],
                                weights,
                                dst: chunk[r0 * n + c0..].as_mut_ptr(),
                                ld: n,
                                cols,
                            }
                        };
                        let rows_a = &scratch.interleaved[(w * a.kp + g0 * KG) * wide.rows..];
                        // SAFETY: `wide_tile` hands out the form of a kernel that runs here; the tile's rows
                        // and columns lie inside the chunk.
                        unsafe {
                            (wide.tile)(rows_a, panels, b.panel_len(), span, g1 - g0, carried, out)
                        };
                    }
                }
            }
        }
        // The AMX form: whole tiles of 16 rows against two panels at a time.
        let amx_rows = self.sums_of.amx_rows(rows, a.kp);
        #[cfg(target_arch = "x86_64")]
        if amx_rows > 0 {
            let per_panel = amx_rows / MR;
            // SAFETY: `amx` is set only for the AMX form, which `for_tier` hands out where it runs.
            let _tiles = unsafe { amx::Tiles::configure() };
            for p0 in (0..b.panels()).step_by(2) {
                let nt = 2.min(b.panels() - p0);
                let sums = &mut scratch.amx[..nt * per_panel];
                let panels = &b.panels[p0 * b.panel_len()..];
                // SAFETY: as above; the tiles were configured on this thread.
                unsafe {
                    self.sums_of
                        .amx_sums(a, panels, b.panel_len(), nt, first, amx_rows, sums)
                };
                for (q, tiles) in sums.chunks_exact(per_panel).enumerate() {
                    self.dequantise(tiles, 0, p0 + q, (first, amx_rows), chunk);
                }
            }
        }
        // The rows left to the MR-row tiles, panel by panel.
        let block_rows = wide_rows + amx_rows;
        if block_rows == rows {
            return;
        }
        let skip = block_rows / MR;
        for p in 0..b.panels() {
            let sums = &mut scratch.sums[..rows.div_ceil(MR) - skip];
            self.sums_of.narrow(a, b.panel(p), first, sums, skip);
            self.dequantise(sums, skip, p, (first, rows), chunk);
        }
    }

    /// The chunk's rows of `tiles` (the [`MR`]-row tiles from tile `skip` of the chunk's `rows` rows from
    /// `first`, against panel `p`) dequantised into `chunk`, with the bias.
    fn dequantise(
        &self,
        tiles: &[Tile],
        skip: usize,
        p: usize,
        (first, rows): (usize, usize),
        chunk: &mut [f32],
    ) {
        let (a, b, n) = (self.a, self.b, self.b.n);
        let (c0, cols) = (p * NR, (n - p * NR).min(NR));
        let weights = (
            &b.scale[c0..c0 + cols],
            &b.col_sums[c0..c0 + cols],
            &self.bias[c0..c0 + cols],
        );
        for (blk, acc) in tiles.iter().enumerate() {
            let r0 = (skip + blk) * MR;
            for (r, sums) in acc.iter().enumerate().take(rows - r0) {
                let i = first + r0 + r;
                let dst = &mut chunk[(r0 + r) * n + c0..][..cols];
                // SAFETY: `dequant_fn` hands out the AVX2 form only where the tier has it.
                unsafe { (self.dequant)(&sums[..cols], a.zero[i], a.scale[i], weights, dst) };
            }
        }
    }
}

/// A panel's scales, column sums and biases (the tile's columns of each).
type PanelWeights<'a> = (&'a [f32], &'a [i32], &'a [f32]);

/// One tile row dequantised into `dst`: `dst[c] = (sums[c] − z·col_sums[c]) as f32 · (s·scale[c]) + bias[c]`.
type DequantFn = unsafe fn(sums: &[i32], z: i32, s: f32, w: PanelWeights, dst: &mut [f32]);

/// The reference epilogue (each product and sum rounded on its own, as in the AVX2 form).
fn dequant_portable(sums: &[i32], z: i32, s: f32, w: PanelWeights, dst: &mut [f32]) {
    let (scale, col_sums, bias) = w;
    for (c, d) in dst.iter_mut().enumerate() {
        *d = sums[c].wrapping_sub(z.wrapping_mul(col_sums[c])) as f32 * (s * scale[c]) + bias[c];
    }
}

/// [`dequant_portable`] on a whole panel's 16 columns in two 8-lane steps (a multiply and an add, not fused).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dequant_avx2(sums: &[i32], z: i32, s: f32, w: PanelWeights, dst: &mut [f32]) {
    use std::arch::x86_64::*;
    let (scale, col_sums, bias) = w;
    if dst.len() != NR
        || sums.len() < NR
        || scale.len() < NR
        || col_sums.len() < NR
        || bias.len() < NR
    {
        return dequant_portable(sums, z, s, w, dst);
    }
    let (vz, vs) = (_mm256_set1_epi32(z), _mm256_set1_ps(s));
    for h in [0, 8] {
        let sum = _mm256_loadu_si256(sums.as_ptr().add(h) as *const __m256i);
        let cs = _mm256_loadu_si256(col_sums.as_ptr().add(h) as *const __m256i);
        let v = _mm256_cvtepi32_ps(_mm256_sub_epi32(sum, _mm256_mullo_epi32(vz, cs)));
        let k = _mm256_mul_ps(vs, _mm256_loadu_ps(scale.as_ptr().add(h)));
        let y = _mm256_add_ps(_mm256_mul_ps(v, k), _mm256_loadu_ps(bias.as_ptr().add(h)));
        _mm256_storeu_ps(dst.as_mut_ptr().add(h), y);
    }
}

fn dequant_fn(tier: Isa) -> DequantFn {
    #[cfg(target_arch = "x86_64")]
    if tier >= Isa::Avx2 {
        return dequant_avx2;
    }
    let _ = tier;
    dequant_portable
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The micro-kernel forms this process can run (the others are tested where the CPU has them).
    fn kernels_here() -> Vec<Int8Kernel> {
        let here: Vec<_> = Int8Kernel::ALL
            .into_iter()
            .filter(|k| k.runs_here())
            .collect();
        eprintln!(
            "int8 kernels tested here: {}",
            here.iter().map(|k| k.name()).collect::<Vec<_>>().join(", ")
        );
        here
    }

    /// Every tier picks a kernel that runs here, and the best one it may.
    #[test]
    fn each_tier_picks_the_best_kernel_it_may_run() {
        for tier in tiers_here() {
            let k = Int8Kernel::for_tier(tier);
            assert!(k.runs_here() && k.tier() <= tier, "{tier}: {k}");
            // The allowed form latest in `ALL` (which lists them slowest first).
            let rank = |o: &Int8Kernel| Int8Kernel::ALL.iter().position(|x| x == o);
            let better = Int8Kernel::ALL
                .into_iter()
                .filter(|o| o.tier() <= tier && o.cpu_has())
                .max_by_key(rank);
            assert_eq!(Some(k), better, "{tier}");
        }
        assert_eq!(Int8Kernel::for_tier(Isa::Portable), Int8Kernel::Portable);
    }

    /// The tiers this process may run: up to the CPU's, under the `DCPT_CPU` cap.
    fn tiers_here() -> Vec<Isa> {
        Isa::ALL
            .into_iter()
            .filter(|&t| t <= detect::isa())
            .collect()
    }

    fn random(len: usize, seed: u64, scale: f32) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..len)
            .map(|_| rng.random_range(-1.0f32..1.0) * scale)
            .collect()
    }

    /// The exact sums from the dequantised codes, in i64.
    fn reference_sums(a: &QuantizedRows, b: &PackedI8) -> Vec<i32> {
        let mut out = vec![0i32; a.m * b.n];
        for i in 0..a.m {
            let (q, _, _) = a.row(i);
            for j in 0..b.n {
                let s: i64 = (0..a.k).map(|k| q[k] as i64 * b.code(j, k) as i64).sum();
                out[i * b.n + j] = i32::try_from(s).unwrap();
            }
        }
        out
    }

    /// The int32 sums of every tier this CPU has equal the portable one's, and the definition's, on odd sizes
    /// (rows not a multiple of MR, channels not of NR, K not of 4) and on the codes' extremes, where a
    /// saturating i16 pair would show.
    #[test]
    fn every_tier_gives_the_portable_sums() {
        let kernels = kernels_here();
        for (m, n, k, seed) in [
            (1, 1, 1, 1),
            (3, 17, 5, 2),
            (4, 16, 4, 3),
            (7, 33, 67, 4),
            (13, 48, 768, 5),
            (5, 31, 3071, 6),
            // Past one chunk of rows, with wide tiles and 4-row ones after them, K over one block.
            (53, 40, 1100, 7),
            (32, 16, 64, 8),
        ] {
            let x = random(m * k, seed, 3.0);
            let w = random(n * k, seed + 100, 0.2);
            let a = QuantizedRows::quantize(&x, m, k);
            let b = PackedI8::new(n, k, &w).unwrap();
            let portable = gemm_i32_with(Int8Kernel::Portable, &a, &b);
            assert_eq!(portable, reference_sums(&a, &b), "{m}×{n}×{k}");
            for &kernel in &kernels {
                assert_eq!(
                    gemm_i32_with(kernel, &a, &b),
                    portable,
                    "{kernel} at {m}×{n}×{k}"
                );
            }
        }
        // All activations 255 against all weights ±63: the largest pair sums of both signs.
        let (m, n, k) = (5, 18, 37);
        let mut a = QuantizedRows::new(m, k);
        a.fill_par(|i, row| {
            row.iter_mut()
                .enumerate()
                .for_each(|(j, v)| *v = if (i + j) % 7 == 0 { 0.0 } else { 1.0 })
        });
        let w: Vec<f32> = (0..n * k)
            .map(|i| if (i / k) % 2 == 0 { 1.0 } else { -1.0 })
            .collect();
        let b = PackedI8::new(n, k, &w).unwrap();
        assert_eq!(b.code(0, 0), 63);
        assert_eq!(b.code(1, 0), -63);
        let portable = gemm_i32_with(Int8Kernel::Portable, &a, &b);
        assert_eq!(portable, reference_sums(&a, &b));
        for &kernel in &kernels {
            assert_eq!(
                gemm_i32_with(kernel, &a, &b),
                portable,
                "{kernel} at the extremes"
            );
        }
    }

    /// The packer's rounding is `round_ties_even` on the whole range of weight codes and beyond: every tie
    /// (k + 0.5) to even, the neighbours of each tie, random values, signed zeros, and the range's ends.
    #[test]
    fn small_rounding_is_round_ties_even() {
        let mut xs: Vec<f32> = (-600..=600)
            .flat_map(|i| {
                let tie = i as f32 * 0.5;
                [
                    tie,
                    f32::from_bits(tie.to_bits() + 1),
                    f32::from_bits(tie.to_bits().saturating_sub(1)),
                ]
            })
            .collect();
        xs.extend(random(5000, 12, 200.0));
        xs.extend([
            0.0,
            -0.0,
            4_194_304.0,
            -4_194_304.0,
            4_194_303.5,
            -4_194_303.5,
            1e-30,
            -1e-30,
        ]);
        for x in xs {
            assert_eq!(
                round_small_ties_even(x),
                x.round_ties_even(),
                "{x:e} ({:#x})",
                x.to_bits()
            );
        }
    }

    /// The quantiser's codes are the same bytes on every tier.
    #[test]
    fn every_tier_quantises_to_the_same_codes() {
        // Random values (31 blocks of 32 and a tail), and 0, 0.5, ..., 255: a scale of exactly 1, so that every
        // other value is a tie that must round to even.
        let halves: Vec<f32> = (0..=510).map(|i| i as f32 * 0.5).collect();
        for x in [random(1000, 9, 5.0), halves] {
            let mut q0 = vec![0u8; x.len()];
            let s0 = quantize_row_at(Isa::Portable, &x, &mut q0);
            for tier in tiers_here() {
                let mut q = vec![0u8; x.len()];
                assert_eq!(quantize_row_at(tier, &x, &mut q), s0, "{tier}");
                assert_eq!(q, q0, "{tier}");
            }
        }
        // A value that is not finite, in the vector body or in the tail: a NaN scale on every tier.
        for (at, bad) in [(5, f32::NAN), (40, f32::INFINITY), (98, f32::NEG_INFINITY)] {
            let mut x = random(100, 10, 5.0);
            x[at] = bad;
            for tier in tiers_here() {
                let mut q = vec![7u8; x.len()];
                let (scale, _) = quantize_row_at(tier, &x, &mut q);
                assert!(scale.is_nan(), "{tier}: {bad} at {at}");
            }
        }
        let mut q = vec![0u8; 511];
        let halves: Vec<f32> = (0..=510).map(|i| i as f32 * 0.5).collect();
        assert_eq!(quantize_row_at(Isa::Portable, &halves, &mut q), (1.0, 0));
        assert_eq!((q[1], q[3], q[5]), (0, 2, 2), "0.5 → 0, 1.5 → 2, 2.5 → 2");
    }

    /// Round trips: an activation comes back within half a step (s/2) of itself, 0 exactly; a weight within
    /// half its channel's step; a row of one value and a zero row are kept exactly.
    #[test]
    fn quantise_dequantise_round_trips_within_half_a_step() {
        let (m, k) = (6, 301);
        let mut x = random(m * k, 11, 4.0);
        x[k..2 * k].iter_mut().for_each(|v| *v = v.abs() + 0.5); // all positive
        x[2 * k..3 * k].iter_mut().for_each(|v| *v = -v.abs()); // all negative
        x[3 * k..4 * k].fill(0.0);
        x[4 * k..5 * k].fill(2.5);
        x[5 * k + 7] = 0.0;
        let a = QuantizedRows::quantize(&x, m, k);
        let back = a.dequantize();
        for i in 0..m {
            let (_, s, _) = a.row(i);
            for j in 0..k {
                let (v, r) = (x[i * k + j], back[i * k + j]);
                assert!(
                    (v - r).abs() <= s * 0.5 * (1.0 + 1e-5),
                    "row {i}: {v} → {r} (step {s})"
                );
                if v == 0.0 {
                    assert_eq!(r, 0.0, "row {i}: zero must stay zero");
                }
            }
        }
        assert!(back[4 * k..5 * k].iter().all(|&v| (v - 2.5).abs() < 1e-6));
        let (n, k) = (21, 77);
        let w = random(n * k, 12, 0.3);
        let b = PackedI8::new(n, k, &w).unwrap();
        let back = b.dequantize();
        for j in 0..n {
            let max = w[j * k..(j + 1) * k]
                .iter()
                .fold(0f32, |m, v| m.max(v.abs()));
            assert!((b.scale(j) - max / 63.0).abs() <= 1e-7 * max);
            for kk in 0..k {
                let (v, r) = (w[j * k + kk], back[j * k + kk]);
                assert!(
                    (v - r).abs() <= b.scale(j) * 0.5 * (1.0 + 1e-5),
                    "{v} → {r}"
                );
            }
        }
    }

    #[test]
    fn bad_inputs_are_refused_or_propagate() {
        let e = PackedI8::new(2, 3, &[0.0; 5]).unwrap_err();
        assert!(e.contains("2×3 from 5"), "{e}");
        let e = PackedI8::new(2, 2, &[0.0, 1.0, f32::NAN, 0.0]).unwrap_err();
        assert!(e.contains("row 1, column 0"), "{e}");
        // A NaN activation makes its row's outputs NaN, as in f32; the other rows are untouched.
        let mut x = random(2 * 8, 13, 1.0);
        x[3] = f32::INFINITY;
        let a = QuantizedRows::quantize(&x, 2, 8);
        let b = PackedI8::new(3, 8, &random(24, 14, 1.0)).unwrap();
        let mut out = vec![0f32; 6];
        linear(&a, &b, &mut out, Epilogue::Bias(&[0.0; 3]));
        assert!(out[..3].iter().all(|v| v.is_nan()), "{out:?}");
        assert!(out[3..].iter().all(|v| v.is_finite()), "{out:?}");
    }

    /// The dequantised product: the fused epilogue equals scale·(sums − z·colsum) + bias (then GELU or the
    /// residual) from the portable sums, on every tier.
    #[test]
    fn epilogues_apply_scales_bias_gelu_and_residual() {
        // One chunk of rows; and two tasks (m·n·k above PARALLEL_MACS) of several chunks, the last one short.
        let two_tasks = (2 * MC + 5 * MR + 3, 40, 1300);
        assert!(two_tasks.0 * two_tasks.1 * two_tasks.2 >= PARALLEL_MACS);
        // And spans of three, two and one panel for the wide tiles, with a short last panel (n = 100: 3 + 3 + 1).
        for (m, n, k) in [(9, 35, 1100), two_tasks, (21, 100, 64), (40, 80, 300)] {
            epilogues_match_their_definition(m, n, k);
        }
    }

    /// fc1 → GELU → codes chunk by chunk gives the codes of the f32 output quantised afterwards, on every
    /// tier, for one chunk, and for two tasks of several chunks with a short last one.
    #[test]
    fn gelu_quantised_output_equals_quantising_the_gelu_output() {
        let two_tasks = (2 * MC + 5 * MR + 3, 40, 1300);
        assert!(two_tasks.0 * two_tasks.1 * two_tasks.2 >= PARALLEL_MACS);
        for (m, n, k, seed) in [
            (9, 35, 100, 21),
            (two_tasks.0, two_tasks.1, two_tasks.2, 22),
        ] {
            let a = QuantizedRows::quantize(&random(m * k, seed, 2.0), m, k);
            let b = PackedI8::new(n, k, &random(n * k, seed + 1, 0.1)).unwrap();
            let bias = random(n, seed + 2, 0.5);
            for tier in tiers_here() {
                let mut h = vec![0f32; m * n];
                linear_at(tier, &a, &b, &mut h, Epilogue::BiasGelu(&bias));
                let want = QuantizedRows::quantize(&h, m, n);
                let got = linear_gelu_quantized_at(tier, &a, &b, &bias);
                assert_eq!(got.data, want.data, "{tier} at {m}×{n}×{k}");
                assert_eq!(got.scale, want.scale, "{tier} at {m}×{n}×{k}");
                assert_eq!(got.zero, want.zero, "{tier} at {m}×{n}×{k}");
            }
        }
    }

    fn epilogues_match_their_definition(m: usize, n: usize, k: usize) {
        let x = random(m * k, 15, 2.0);
        let w = random(n * k, 16, 0.1);
        let bias = random(n, 17, 0.5);
        let residual = random(m * n, 18, 1.0);
        let a = QuantizedRows::quantize(&x, m, k);
        let b = PackedI8::new(n, k, &w).unwrap();
        let sums = gemm_i32_with(Int8Kernel::Portable, &a, &b);
        let plain: Vec<f32> = (0..m * n)
            .map(|e| {
                let (i, j) = (e / n, e % n);
                let (_, s, z) = a.row(i);
                (sums[e] - z * b.col_sums[j]) as f32 * (s * b.scale(j)) + bias[j]
            })
            .collect();
        for tier in tiers_here() {
            let mut out = vec![0f32; m * n];
            linear_at(tier, &a, &b, &mut out, Epilogue::Bias(&bias));
            assert_eq!(out, plain, "{tier}");
            let mut gelu = plain.clone();
            simd::gelu_fma_at(tier, &mut gelu);
            linear_at(tier, &a, &b, &mut out, Epilogue::BiasGelu(&bias));
            assert_eq!(out, gelu, "{tier}");
            let with_res: Vec<f32> = plain.iter().zip(&residual).map(|(p, r)| p + r).collect();
            let epilogue = Epilogue::BiasResidual {
                bias: &bias,
                residual: &residual,
            };
            linear_at(tier, &a, &b, &mut out, epilogue);
            assert_eq!(out, with_res, "{tier}");
        }
    }
}
