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

use super::{
    check_matrix, interleave_bf16, pack_vnni_columns, pack_vnni_rows, shape_error, Backend,
    Epilogue, PackedA, PackedB, Result, Rows, Shared, Weights, TILE_COLS, TILE_K, TILE_LEN,
    TILE_ROWS,
};

/// Below this many values a pack runs on the calling thread (waking the pool costs more).
const PARALLEL_PACK_MIN: usize = 1 << 16;

impl PackedB {
    /// B (N × K) given by rows at a stride: row `j` (the K inputs of output `j`) at `w[j·ld..]`.
    pub fn from_rows(backend: Backend, n: usize, k: usize, w: &[f32], ld: usize) -> Result<Self> {
        backend.check()?;
        check_matrix("PackedB: rows", w.len(), n, k, ld)?;
        let weights = match backend {
            Backend::AmxBf16 => {
                let panel = k.div_ceil(TILE_K) * TILE_LEN;
                let mut data = vec![0u16; n.div_ceil(TILE_COLS) * panel];
                let fill = |(nt, panel): (usize, &mut [u16])| {
                    pack_vnni_rows(panel, nt, n, k, |j| &w[j * ld..j * ld + k])
                };
                if n * k >= PARALLEL_PACK_MIN {
                    data.par_chunks_mut(panel.max(1)).enumerate().for_each(fill);
                } else {
                    data.chunks_mut(panel.max(1)).enumerate().for_each(fill);
                }
                Weights::Tiles(data)
            }
            Backend::Fp32 => {
                let mut wt = vec![0f32; n * k];
                for j in 0..n {
                    for (p, &v) in w[j * ld..j * ld + k].iter().enumerate() {
                        wt[p * n + j] = v;
                    }
                }
                Weights::Fp32(wt)
            }
        };
        Ok(Self { n, k, weights })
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
        let weights = match backend {
            Backend::AmxBf16 => {
                let panel = k.div_ceil(TILE_K) * TILE_LEN;
                let mut data = vec![0u16; n.div_ceil(TILE_COLS) * panel];
                let fill = |(nt, panel): (usize, &mut [u16])| {
                    pack_vnni_columns(panel, nt, n, k, |p| &bt[p * ld..p * ld + n])
                };
                if n * k >= PARALLEL_PACK_MIN {
                    data.par_chunks_mut(panel.max(1)).enumerate().for_each(fill);
                } else {
                    data.chunks_mut(panel.max(1)).enumerate().for_each(fill);
                }
                Weights::Tiles(data)
            }
            Backend::Fp32 => {
                let mut wt = vec![0f32; n * k];
                for (p, row) in wt.chunks_exact_mut(n.max(1)).enumerate().take(k) {
                    row.copy_from_slice(&bt[p * ld..p * ld + n]);
                }
                Weights::Fp32(wt)
            }
        };
        Ok(Self { n, k, weights })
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
    /// [`pack_vnni_columns`]) and its 16 pairs are scattered into the 16 tile rows.
    pub fn from_transposed(
        backend: Backend,
        m: usize,
        k: usize,
        at: &[f32],
        ld: usize,
    ) -> Result<Self> {
        backend.check()?;
        check_matrix("PackedA: transposed", at.len(), k, m, ld)?;
        let rows = match backend {
            Backend::AmxBf16 => {
                let panel = k.div_ceil(TILE_K) * TILE_LEN;
                let mut data = vec![0u16; m.div_ceil(TILE_ROWS) * panel];
                let fill = |(block, panel): (usize, &mut [u16])| {
                    let (i0, rows) = (block * TILE_ROWS, TILE_ROWS.min(m - block * TILE_ROWS));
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
                };
                if m * k >= PARALLEL_PACK_MIN {
                    data.par_chunks_mut(panel.max(1)).enumerate().for_each(fill);
                } else {
                    data.chunks_mut(panel.max(1)).enumerate().for_each(fill);
                }
                Rows::Tiles(data)
            }
            Backend::Fp32 => {
                let mut a = vec![0f32; m * k];
                for p in 0..k {
                    for (i, &v) in at[p * ld..p * ld + m].iter().enumerate() {
                        a[i * k + p] = v;
                    }
                }
                Rows::Fp32(a)
            }
        };
        Ok(Self { m, k, rows })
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
    Backend::AmxBf16.check()?;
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
    let bf16 = Backend::AmxBf16;
    let out = Shared(out.as_mut_ptr());
    probs.par_chunks_mut(n * n).enumerate().try_for_each_init(
        || vec![0f32; n * head_dim],
        |part, (task, p)| -> Result<()> {
            let (b, h) = (task / heads, task % heads);
            let src = &qkv[b * n * 3 * d..(b + 1) * n * 3 * d];
            let (q, k, v) = (
                &src[h * head_dim..],
                &src[d + h * head_dim..],
                &src[2 * d + h * head_dim..],
            );
            // p = softmax(scale·q·kᵀ): A = q (n × hd), B = k (n keys × hd) by rows.
            let qa = PackedA::from_rows(bf16, n, head_dim, q, 3 * d)?;
            let kb = PackedB::from_rows(bf16, n, head_dim, k, 3 * d)?;
            super::gemm_packed(&qa, &kb, p, n, Epilogue::None)?;
            for row in p.chunks_exact_mut(n) {
                row.iter_mut().for_each(|x| *x *= scale);
                super::simd::softmax(row);
            }
            // out = p·v: B (hd × n keys) given by its transpose v.
            let pa = PackedA::from_rows(bf16, n, n, p, n)?;
            let vb = PackedB::from_transposed(bf16, head_dim, n, v, 3 * d)?;
            super::gemm_packed(&pa, &vb, part, head_dim, Epilogue::None)?;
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
    Backend::AmxBf16.check()?;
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
    let bf16 = Backend::AmxBf16;
    let out = Shared(dqkv.as_mut_ptr());
    (0..batch * heads).into_par_iter().try_for_each_init(
        || (vec![0f32; n * n], vec![0f32; n * head_dim]),
        |(dp, part), task| -> Result<()> {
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
            let got = PackedA::from_transposed(bf16, head_dim, n, go, d)?;
            let pb = PackedB::from_transposed(bf16, n, n, p, n)?;
            super::gemm_packed(&got, &pb, part, n, Epilogue::None)?;
            store_t(vc, part);
            // dp (n × n) = dO · vᵀ: A = dO by rows, B = v (n keys × hd) by rows.
            let goa = PackedA::from_rows(bf16, n, head_dim, go, d)?;
            let vb = PackedB::from_rows(bf16, n, head_dim, v, 3 * d)?;
            super::gemm_packed(&goa, &vb, dp, n, Epilogue::None)?;
            // ds = scale · p ⊙ (dp − Σⱼ dp·p), in f32, over dp.
            for (dpr, pr) in dp.chunks_exact_mut(n).zip(p.chunks_exact(n)) {
                let dot: f32 = dpr.iter().zip(pr).map(|(a, b)| a * b).sum();
                dpr.iter_mut()
                    .zip(pr)
                    .for_each(|(a, b)| *a = scale * b * (*a - dot));
            }
            // dq (n × hd) = ds · k: B (hd × n keys) given by its transpose k.
            let dsa = PackedA::from_rows(bf16, n, n, dp, n)?;
            let kt = PackedB::from_transposed(bf16, head_dim, n, k, 3 * d)?;
            super::gemm_packed(&dsa, &kt, part, head_dim, Epilogue::None)?;
            for (i, r) in part.chunks_exact(head_dim).enumerate() {
                row_out(i, qc).copy_from_slice(r);
            }
            // dkᵀ (hd × n) = qᵀ · ds: A = qᵀ from q, B (n × n) with B[j][i] = ds[i][j]: ds's transpose.
            let qta = PackedA::from_transposed(bf16, head_dim, n, q, 3 * d)?;
            let dsb = PackedB::from_transposed(bf16, n, n, dp, n)?;
            super::gemm_packed(&qta, &dsb, part, n, Epilogue::None)?;
            store_t(kc, part);
            Ok(())
        },
    )
}
