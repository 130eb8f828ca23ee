//! The operand packers and kernels that bf16 mixed-precision *training* adds to the AMX backend.
//!
//! A backward pass multiplies by transposes: a linear layer's dX = dY·W reads W (N × K) as the (K × N)
//! right-hand side, dW = dYᵀ·X reads both operands along the token axis, and attention's backward multiplies
//! by pᵀ, dsᵀ and by k, q and v along the token axis. Rather than copying a transpose in f32 and packing it,
//! these packers read the source once in whichever orientation it is stored and write the tile layouts of
//! the parent module directly (zero-padded as there), so a transpose costs no more than an ordinary pack.
//!
//! Nothing here caches a packed operand: each call packs from the f32 values it is given, so a weight the
//! optimiser has just updated is never multiplied in a stale bf16 copy.

use rayon::prelude::*;

use super::gemm::{gemm_packed, Epilogue};
use super::layout::{check_matrix, shape_error, Result, TILE_COLS, TILE_K, TILE_LEN, TILE_ROWS};
use super::pack::{pack_vnni_columns, pack_vnni_rows, PackedA, PackedB, Rows, Weights};
use crate::cpu::bf16::interleave_bf16;
#[cfg(target_arch = "x86_64")]
use crate::cpu::bf16::lane_mask;
#[cfg(target_arch = "x86_64")]
use crate::cpu::detect::has_avx512_bf16;
use crate::cpu::detect::Backend;
use crate::cpu::scratch::SendPtr;
use crate::cpu::simd;

/// Below this many values a pack runs on the calling thread (waking the pool costs more).
const PARALLEL_PACK_MIN: usize = 1 << 16;

/// The transpose (cols × rows, dense) of a rows × cols matrix stored with row stride `ld`: the fp32 fallback's
/// layout for operands given the other way round.
pub(super) fn transpose_strided(src: &[f32], rows: usize, cols: usize, ld: usize) -> Vec<f32> {
    let mut out = vec![0f32; rows * cols];
    for r in 0..rows {
        for (c, &v) in src[r * ld..r * ld + cols].iter().enumerate() {
            out[c * rows + r] = v;
        }
    }
    out
}

impl PackedB {
    /// B (N × K) given by rows at a stride: row `j` (the K inputs of output `j`) at `w[j·ld..]`.
    pub fn from_rows(backend: Backend, n: usize, k: usize, w: &[f32], ld: usize) -> Result<Self> {
        backend.check()?;
        check_matrix("PackedB: rows", w.len(), n, k, ld)?;
        match backend {
            Backend::Bf16 => {
                let mut b = Self::empty_tiles();
                b.repack_rows(n, k, w, ld)?;
                Ok(b)
            }
            Backend::Fp32 => Ok(Self {
                n,
                k,
                weights: Weights::fp32_rows(n, k, w, ld),
            }),
        }
    }

    /// An empty AMX operand, for scratch buffers that [`PackedB::repack_rows`] and
    /// [`PackedB::repack_transposed`] fill (only made where AMX runs).
    fn empty_tiles() -> Self {
        Self {
            n: 0,
            k: 0,
            weights: Weights::Tiles(Vec::new()),
        }
    }

    /// The tile buffer resized for N × K (every element is rewritten by the packers, padding included).
    fn tiles_for(&mut self, n: usize, k: usize) -> Result<&mut Vec<u16>> {
        let Weights::Tiles(data) = &mut self.weights else {
            return Err(shape_error(
                "PackedB: repacking in place is for AMX operands".into(),
            ));
        };
        data.resize(n.div_ceil(TILE_COLS) * k.div_ceil(TILE_K) * TILE_LEN, 0);
        self.n = n;
        self.k = k;
        Ok(data)
    }

    /// [`PackedB::from_rows`] into this AMX operand's allocation (a fresh one per GEMM costs page faults).
    pub fn repack_rows(&mut self, n: usize, k: usize, w: &[f32], ld: usize) -> Result<()> {
        check_matrix("PackedB: rows", w.len(), n, k, ld)?;
        let panel = k.div_ceil(TILE_K) * TILE_LEN;
        let data = self.tiles_for(n, k)?;
        let fill = |(nt, panel): (usize, &mut [u16])| pack_rows(panel, nt, n, k, w, ld);
        if n * k >= PARALLEL_PACK_MIN {
            data.par_chunks_mut(panel.max(1)).enumerate().for_each(fill);
        } else {
            data.chunks_mut(panel.max(1)).enumerate().for_each(fill);
        }
        Ok(())
    }

    /// [`PackedB::from_transposed`] into this AMX operand's allocation.
    pub fn repack_transposed(&mut self, n: usize, k: usize, bt: &[f32], ld: usize) -> Result<()> {
        check_matrix("PackedB: transposed", bt.len(), k, n, ld)?;
        let panel = k.div_ceil(TILE_K) * TILE_LEN;
        let data = self.tiles_for(n, k)?;
        let fill = |(nt, panel): (usize, &mut [u16])| pack_columns(panel, nt, n, k, bt, ld);
        if n * k >= PARALLEL_PACK_MIN {
            data.par_chunks_mut(panel.max(1)).enumerate().for_each(fill);
        } else {
            data.chunks_mut(panel.max(1)).enumerate().for_each(fill);
        }
        Ok(())
    }

    /// B (N × K) given by its transpose: column `p` of B (the N outputs' values of input `p`) is the row
    /// `bt[p·ld..p·ld + N]`. A linear layer's weight W (N × K) is the transpose of the B that dX = dY·W
    /// needs, and the activations X (M × K) the transpose of the B of dW = dYᵀ·X.
    pub fn from_transposed(
        backend: Backend,
        n: usize,
        k: usize,
        bt: &[f32],
        ld: usize,
    ) -> Result<Self> {
        backend.check()?;
        check_matrix("PackedB: transposed", bt.len(), k, n, ld)?;
        match backend {
            Backend::Bf16 => {
                let mut b = Self::empty_tiles();
                b.repack_transposed(n, k, bt, ld)?;
                Ok(b)
            }
            Backend::Fp32 => Ok(Self {
                n,
                k,
                weights: Weights::fp32_transposed(n, k, bt, ld),
            }),
        }
    }
}

impl PackedA {
    /// A (M × K) given by rows at a stride, as [`PackedA::from_f32`]; named for symmetry with
    /// [`PackedA::from_transposed`].
    pub fn from_rows(backend: Backend, m: usize, k: usize, a: &[f32], lda: usize) -> Result<Self> {
        Self::from_f32(backend, m, k, a, lda)
    }

    /// A (M × K) given by its transpose: `A[i][p] = at[p·ld + i]` (e.g. dYᵀ of dW = dYᵀ·X from dY, M tokens ×
    /// N outputs). On AMX each pair of source rows is converted and interleaved once (the VNNI pairs of
    /// `pack_vnni_columns`) and its 16 pairs are scattered into the 16 tile rows.
    pub fn from_transposed(
        backend: Backend,
        m: usize,
        k: usize,
        at: &[f32],
        ld: usize,
    ) -> Result<Self> {
        backend.check()?;
        check_matrix("PackedA: transposed", at.len(), k, m, ld)?;
        match backend {
            Backend::Bf16 => {
                let mut a = Self::empty_tiles();
                a.repack_transposed(m, k, at, ld)?;
                Ok(a)
            }
            Backend::Fp32 => {
                let a = transpose_strided(at, k, m, ld);
                Ok(Self {
                    m,
                    k,
                    rows: Rows::Fp32(a),
                })
            }
        }
    }

    /// [`PackedA::from_transposed`] into this AMX operand's allocation.
    pub fn repack_transposed(&mut self, m: usize, k: usize, at: &[f32], ld: usize) -> Result<()> {
        check_matrix("PackedA: transposed", at.len(), k, m, ld)?;
        let Rows::Tiles(data) = &mut self.rows else {
            return Err(shape_error(
                "PackedA: repacking a transpose in place is for AMX operands".into(),
            ));
        };
        let panel = k.div_ceil(TILE_K) * TILE_LEN;
        data.resize(m.div_ceil(TILE_ROWS) * panel, 0);
        self.m = m;
        self.k = k;
        let fill =
            |(block, panel): (usize, &mut [u16])| pack_transposed_rows(panel, block, m, k, at, ld);
        if m * k >= PARALLEL_PACK_MIN {
            data.par_chunks_mut(panel.max(1)).enumerate().for_each(fill);
        } else {
            data.chunks_mut(panel.max(1)).enumerate().for_each(fill);
        }
        Ok(())
    }
}

/// `dst[2j + t]` ← word `j` of row `t` of a pair: the VNNI interleave of [`interleave_bf16`].
#[cfg(target_arch = "x86_64")]
static INTERLEAVE: [i16; 32] = {
    let mut index = [0i16; 32];
    let mut j = 0;
    while j < 16 {
        index[2 * j] = j as i16;
        index[2 * j + 1] = 16 + j as i16;
        j += 1;
    }
    index
};

/// Column tile `nt` of B (N × K) given by rows (`w[j·ld..]`): [`pack_vnni_rows`], vectorised where the CPU has
/// AVX-512 BF16: the tile's 16 rows are converted into a 1 KiB buffer, and each (k, k+1) pair row of the VNNI
/// tile is one 16-lane gather from it (a 16 × 16 transpose of 32-bit pairs).
fn pack_rows(panel: &mut [u16], nt: usize, n: usize, k: usize, w: &[f32], ld: usize) {
    #[cfg(target_arch = "x86_64")]
    if has_avx512_bf16() {
        // SAFETY: the CPU has the features; `w` holds n rows of k values at stride ld (checked by the caller),
        // and the panel holds ⌈k/32⌉ tiles.
        return unsafe { pack_rows_avx512(panel, nt, n, k, w, ld) };
    }
    pack_vnni_rows(panel, nt, n, k, |j| &w[j * ld..j * ld + k])
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16,avx512bw,avx512vl")]
unsafe fn pack_rows_avx512(panel: &mut [u16], nt: usize, n: usize, k: usize, w: &[f32], ld: usize) {
    use std::arch::x86_64::*;
    #[repr(C, align(64))]
    struct Rows([u16; TILE_LEN]);
    let mut rows = Rows([0; TILE_LEN]);
    let j0 = nt * TILE_COLS;
    let count = TILE_COLS.min(n - j0);
    // Row j's pair p is 32-bit word j·16 + p of the buffer.
    let rows_apart = _mm512_mullo_epi32(
        _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0),
        _mm512_set1_epi32((TILE_K / 2) as i32),
    );
    for (kt, tile) in panel.chunks_exact_mut(TILE_LEN).enumerate() {
        let k0 = kt * TILE_K;
        let len = (k - k0).min(TILE_K);
        let (lo_mask, hi_mask) = (lane_mask(len.min(16)), lane_mask(len.saturating_sub(16)));
        for r in 0..TILE_COLS {
            let dst = rows.0.as_mut_ptr().add(r * TILE_K).cast();
            if r < count {
                let src = w.as_ptr().add((j0 + r) * ld + k0);
                let lo = _mm512_maskz_loadu_ps(lo_mask, src);
                let hi = _mm512_maskz_loadu_ps(hi_mask, src.add(16));
                let both: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
                _mm512_store_si512(dst, both);
            } else {
                _mm512_store_si512(dst, _mm512_setzero_si512());
            }
        }
        for pair in 0..TILE_K / 2 {
            let offsets = _mm512_add_epi32(rows_apart, _mm512_set1_epi32(pair as i32));
            let v = _mm512_i32gather_epi32::<4>(offsets, rows.0.as_ptr().cast());
            _mm512_storeu_si512(tile.as_mut_ptr().add(pair * TILE_K).cast(), v);
        }
    }
}

/// Column tile `nt` of B (N × K) whose column `p` is `bt[p·ld..p·ld + N]`: [`pack_vnni_columns`] with the
/// source read directly, in one vectorised loop where the CPU has AVX-512 BF16.
fn pack_columns(panel: &mut [u16], nt: usize, n: usize, k: usize, bt: &[f32], ld: usize) {
    #[cfg(target_arch = "x86_64")]
    if has_avx512_bf16() {
        // SAFETY: the CPU has the features; `bt` holds k rows of n values at stride ld (checked by the caller),
        // and the panel holds ⌈k/32⌉ tiles.
        return unsafe { pack_columns_avx512(panel, nt, n, k, bt, ld) };
    }
    pack_vnni_columns(panel, nt, n, k, |p| &bt[p * ld..p * ld + n])
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16,avx512bw,avx512vl")]
unsafe fn pack_columns_avx512(
    panel: &mut [u16],
    nt: usize,
    n: usize,
    k: usize,
    bt: &[f32],
    ld: usize,
) {
    use std::arch::x86_64::*;
    let j0 = nt * TILE_COLS;
    let mask = lane_mask(TILE_COLS.min(n - j0));
    let index = _mm512_loadu_si512(INTERLEAVE.as_ptr().cast());
    let load = |p: usize| {
        if p < k {
            _mm512_maskz_loadu_ps(mask, bt.as_ptr().add(p * ld + j0))
        } else {
            _mm512_setzero_ps()
        }
    };
    for (kt, tile) in panel.chunks_exact_mut(TILE_LEN).enumerate() {
        for pair in 0..TILE_K / 2 {
            let p = kt * TILE_K + 2 * pair;
            let both: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(load(p + 1), load(p)));
            _mm512_storeu_si512(
                tile.as_mut_ptr().add(pair * TILE_K).cast(),
                _mm512_permutexvar_epi16(index, both),
            );
        }
    }
}

/// Row block `block` (16 rows) of A (M × K) with `A[i][p] = at[p·ld + i]`: each pair of source rows is
/// converted and interleaved once, and its 16 (k, k+1) pairs go to the 16 tile rows.
fn pack_transposed_rows(
    panel: &mut [u16],
    block: usize,
    m: usize,
    k: usize,
    at: &[f32],
    ld: usize,
) {
    let (i0, rows) = (block * TILE_ROWS, TILE_ROWS.min(m - block * TILE_ROWS));
    #[cfg(target_arch = "x86_64")]
    if has_avx512_bf16() {
        // SAFETY: as in `pack_columns`, with the roles of rows and columns exchanged.
        return unsafe { pack_transposed_rows_avx512(panel, i0, rows, k, at, ld) };
    }
    let source = |p: usize| {
        if p < k {
            &at[p * ld + i0..p * ld + i0 + rows]
        } else {
            &[][..]
        }
    };
    let mut pairs = [0u16; 2 * TILE_ROWS];
    for (kt, tile) in panel.chunks_exact_mut(TILE_LEN).enumerate() {
        for pair in 0..TILE_K / 2 {
            let p = kt * TILE_K + 2 * pair;
            interleave_bf16(source(p), source(p + 1), &mut pairs);
            for (r, two) in pairs.chunks_exact(2).enumerate() {
                tile[r * TILE_K + 2 * pair..][..2].copy_from_slice(two);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16,avx512bw,avx512vl")]
unsafe fn pack_transposed_rows_avx512(
    panel: &mut [u16],
    i0: usize,
    rows: usize,
    k: usize,
    at: &[f32],
    ld: usize,
) {
    use std::arch::x86_64::*;
    let mask = lane_mask(rows);
    let index = _mm512_loadu_si512(INTERLEAVE.as_ptr().cast());
    // Row r's pair sits at 32-bit word r·16 + pair of the tile.
    let rows_apart = _mm512_mullo_epi32(
        _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0),
        _mm512_set1_epi32((TILE_K / 2) as i32),
    );
    let load = |p: usize| {
        if p < k {
            _mm512_maskz_loadu_ps(mask, at.as_ptr().add(p * ld + i0))
        } else {
            _mm512_setzero_ps()
        }
    };
    for (kt, tile) in panel.chunks_exact_mut(TILE_LEN).enumerate() {
        for pair in 0..TILE_K / 2 {
            let p = kt * TILE_K + 2 * pair;
            let both: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(load(p + 1), load(p)));
            let pairs = _mm512_permutexvar_epi16(index, both);
            let offsets = _mm512_add_epi32(rows_apart, _mm512_set1_epi32(pair as i32));
            _mm512_i32scatter_epi32::<4>(tile.as_mut_ptr().cast(), offsets, pairs);
        }
    }
}

/// The forward of attention for training: [`super::attention`]'s recipe (q, k, probabilities and v rounded to
/// bf16 as GEMM inputs; scores and softmax in f32), which also keeps the probabilities, in f32, for
/// [`attention_backward`]: `probs` holds `batch·heads` blocks of tokens × tokens, (sample, head) in order.
/// Keeping them spares the backward the scores GEMM and the softmax's exponentials.
#[allow(clippy::too_many_arguments)]
pub fn attention_train(
    batch: usize,
    tokens: usize,
    heads: usize,
    head_dim: usize,
    scale: f32,
    qkv: &[f32],
    out: &mut [f32],
    probs: &mut [f32],
) -> Result<()> {
    Backend::Bf16.check()?;
    let d = heads * head_dim;
    let (rows, n) = (batch * tokens, tokens);
    if qkv.len() != rows * 3 * d || out.len() != rows * d || probs.len() != batch * heads * n * n {
        return Err(shape_error(format!(
            "attention (training): {batch} × {tokens} tokens of {heads} heads × {head_dim} need qkv of {}, out \
             of {} and probabilities of {} values, got {}, {} and {}",
            rows * 3 * d,
            rows * d,
            batch * heads * n * n,
            qkv.len(),
            out.len(),
            probs.len()
        )));
    }
    if rows == 0 || d == 0 {
        return Ok(());
    }
    let out = SendPtr(out.as_mut_ptr());
    probs.par_chunks_mut(n * n).enumerate().try_for_each_init(
        || {
            (
                PackedA::empty_tiles(),
                PackedB::empty_tiles(),
                vec![0f32; n * head_dim],
            )
        },
        |(a, bm, part), (task, p)| -> Result<()> {
            let (b, h) = (task / heads, task % heads);
            let src = &qkv[b * n * 3 * d..(b + 1) * n * 3 * d];
            let (q, k, v) = (
                &src[h * head_dim..],
                &src[d + h * head_dim..],
                &src[2 * d + h * head_dim..],
            );
            // p = softmax(scale·q·kᵀ): A = q (n × hd), B = k (n keys × hd) by rows.
            a.repack(n, head_dim, q, 3 * d)?;
            bm.repack_rows(n, head_dim, k, 3 * d)?;
            gemm_packed(a, bm, p, n, Epilogue::None)?;
            for row in p.chunks_exact_mut(n) {
                row.iter_mut().for_each(|x| *x *= scale);
                simd::softmax(row);
            }
            // out = p·v: B (hd × n keys) given by its transpose v.
            a.repack(n, n, p, n)?;
            bm.repack_transposed(head_dim, n, v, 3 * d)?;
            gemm_packed(a, bm, part, head_dim, Epilogue::None)?;
            for (i, r) in part.chunks_exact(head_dim).enumerate() {
                // SAFETY: row i of this sample, this head's columns: written by this task only.
                unsafe {
                    let dst = out.get().add((b * n + i) * d + h * head_dim);
                    std::ptr::copy_nonoverlapping(r.as_ptr(), dst, head_dim);
                }
            }
            Ok(())
        },
    )
}

/// The gradient of [`attention_train`] (the same bf16 recipe: probabilities, q, k, v and gradients rounded
/// to bf16 as GEMM inputs; the softmax's backward and every accumulation in f32). `qkv` and `probs` as the
/// forward read and wrote them, `grad` (batch·tokens × heads·head_dim) the gradient of its output; writes
/// `dqkv` in `qkv`'s layout. Per (sample, head), on one thread each:
///
/// * dvᵀ = dOᵀ·p, dp = dO·vᵀ, ds = scale · p ⊙ (dp − rowsum(dp ⊙ p));
/// * dq = ds·k, dkᵀ = qᵀ·ds.
///
/// dv and dk are computed transposed so that the tokens × tokens operands (p, ds) are packed as the right-hand
/// side from their rows, the packer's fast direction; the (head_dim × tokens) results are small to transpose.
#[allow(clippy::too_many_arguments)]
pub fn attention_backward(
    batch: usize,
    tokens: usize,
    heads: usize,
    head_dim: usize,
    qkv: &[f32],
    probs: &[f32],
    scale: f32,
    grad: &[f32],
    dqkv: &mut [f32],
) -> Result<()> {
    Backend::Bf16.check()?;
    let d = heads * head_dim;
    let (rows, n) = (batch * tokens, tokens);
    if qkv.len() != rows * 3 * d
        || dqkv.len() != rows * 3 * d
        || grad.len() != rows * d
        || probs.len() != batch * heads * n * n
    {
        return Err(shape_error(format!(
            "attention backward: {batch} × {tokens} tokens of {heads} heads × {head_dim} need qkv and dqkv of \
             {}, grad of {} and probabilities of {} values, got {}, {}, {} and {}",
            rows * 3 * d,
            rows * d,
            batch * heads * n * n,
            qkv.len(),
            dqkv.len(),
            grad.len(),
            probs.len()
        )));
    }
    if rows == 0 || d == 0 {
        return Ok(());
    }
    let out = SendPtr(dqkv.as_mut_ptr());
    (0..batch * heads).into_par_iter().try_for_each_init(
        || {
            (
                PackedA::empty_tiles(),
                PackedB::empty_tiles(),
                vec![0f32; n * n],
                vec![0f32; n * head_dim],
            )
        },
        |(a, bm, dp, part), task| -> Result<()> {
            let (b, h) = (task / heads, task % heads);
            let p = &probs[task * n * n..(task + 1) * n * n];
            let src = &qkv[b * n * 3 * d..(b + 1) * n * 3 * d];
            let go = &grad[b * n * d + h * head_dim..(b + 1) * n * d];
            let [qc, kc, vc] = [h * head_dim, d + h * head_dim, 2 * d + h * head_dim];
            let (q, k, v) = (&src[qc..], &src[kc..], &src[vc..]);
            // Row i of this sample, columns column..column + head_dim: written by this task only.
            let row_out = |i: usize, column: usize| unsafe {
                std::slice::from_raw_parts_mut(
                    out.get().add((b * n + i) * 3 * d + column),
                    head_dim,
                )
            };
            // (hd × n) results, transposed into the sample's rows.
            let store_t = |column: usize, part_t: &[f32]| {
                for i in 0..n {
                    let dst = row_out(i, column);
                    for (c, x) in dst.iter_mut().enumerate() {
                        *x = part_t[c * n + i];
                    }
                }
            };
            // dvᵀ (hd × n) = dOᵀ · p: A = dOᵀ from dO, B (n × n keys) with B[j][i] = p[i][j]: p's transpose.
            a.repack_transposed(head_dim, n, go, d)?;
            bm.repack_transposed(n, n, p, n)?;
            gemm_packed(a, bm, part, n, Epilogue::None)?;
            store_t(vc, part);
            // dp (n × n) = dO · vᵀ: A = dO by rows, B = v (n keys × hd) by rows.
            a.repack(n, head_dim, go, d)?;
            bm.repack_rows(n, head_dim, v, 3 * d)?;
            gemm_packed(a, bm, dp, n, Epilogue::None)?;
            // ds = scale · p ⊙ (dp − Σⱼ dp·p), in f32, over dp.
            for (dpr, pr) in dp.chunks_exact_mut(n).zip(p.chunks_exact(n)) {
                let dot: f32 = dpr.iter().zip(pr).map(|(a, b)| a * b).sum();
                dpr.iter_mut()
                    .zip(pr)
                    .for_each(|(a, b)| *a = scale * b * (*a - dot));
            }
            // dq (n × hd) = ds · k: B (hd × n keys) given by its transpose k.
            a.repack(n, n, dp, n)?;
            bm.repack_transposed(head_dim, n, k, 3 * d)?;
            gemm_packed(a, bm, part, head_dim, Epilogue::None)?;
            for (i, r) in part.chunks_exact(head_dim).enumerate() {
                row_out(i, qc).copy_from_slice(r);
            }
            // dkᵀ (hd × n) = qᵀ · ds: A = qᵀ from q, B (n × n) with B[j][i] = ds[i][j]: ds's transpose.
            a.repack_transposed(head_dim, n, q, 3 * d)?;
            bm.repack_transposed(n, n, dp, n)?;
            gemm_packed(a, bm, part, n, Epilogue::None)?;
            store_t(kc, part);
            Ok(())
        },
    )
}
