//! Multi-head self-attention at inference on AMX tiles (bf16 operands, f32 scores and softmax).

use rayon::prelude::*;

use super::gemm::Block;
use super::layout::*;
use super::pack::{pack_vnni_columns, pack_vnni_rows, write_panel_row, zero_panel_row};
use super::tiles::*;
use crate::cpu::detect::Backend;
use crate::cpu::scratch::SendPtr;
use crate::cpu::simd;

/// Multi-head self-attention core on AMX tiles: for each batch item and head, `softmax(scale·q·kᵀ)·v`, with
/// q, k and v read strided out of the output of the `qkv` projection (`[batch·tokens, 3·heads·head_dim]`, each
/// token laid out as (3, heads, head_dim)) and the heads written side by side into `out`
/// (`[batch·tokens, heads·head_dim]`). q, k, the probabilities and v are bf16; scores, softmax and
/// accumulation are f32. Heads run in parallel, each on one thread. AMX only: the fp32 path is
/// `ops::attention`.
#[allow(clippy::too_many_arguments)]
pub fn attention(
    batch: usize,
    tokens: usize,
    heads: usize,
    head_dim: usize,
    scale: f32,
    qkv: &[f32],
    out: &mut [f32],
) -> Result<()> {
    Backend::Bf16.check()?;
    let d = heads * head_dim;
    let rows = batch * tokens;
    if qkv.len() != rows * 3 * d || out.len() != rows * d {
        return Err(shape_error(format!(
            "attention: {batch} × {tokens} tokens of {heads} heads × {head_dim} need qkv of {} and out of {} \
             values, got {} and {}",
            rows * 3 * d,
            rows * d,
            qkv.len(),
            out.len()
        )));
    }
    if rows == 0 || d == 0 {
        return Ok(());
    }
    let out = SendPtr(out.as_mut_ptr());
    (0..batch * heads).into_par_iter().for_each_init(
        || HeadScratch::new(tokens, head_dim),
        |scratch, task| {
            let (b, h) = (task / heads, task % heads);
            let src = &qkv[b * tokens * 3 * d..(b + 1) * tokens * 3 * d];
            let columns = [h * head_dim, d + h * head_dim, 2 * d + h * head_dim];
            // SAFETY: AMX checked above; each task writes the (tokens × head_dim) block of its own batch item
            // and head, at row stride d, inside `out` (length checked).
            unsafe {
                let dst = out.get().add(b * tokens * d + h * head_dim);
                attention_head(
                    scratch,
                    tokens,
                    head_dim,
                    scale,
                    src,
                    3 * d,
                    columns,
                    dst,
                    d,
                );
            }
        },
    );
    Ok(())
}

/// One head's operands in tile layout, reused across the heads a thread runs.
pub(super) struct HeadScratch {
    /// q as the A operand of q·kᵀ: `[tokens/16][head_dim/32]` tiles.
    pub(super) q: Vec<u16>,
    /// k as its B operand (keys are the output columns): `[tokens/16][head_dim/32]` tiles.
    pub(super) k: Vec<u16>,
    /// v as the B operand of p·v (keys along K): `[head_dim/16][tokens/32]` tiles.
    pub(super) v: Vec<u16>,
    /// Scores of 32 queries × all keys (rows `score_ld` apart).
    pub(super) scores: Vec<f32>,
    pub(super) score_ld: usize,
    /// Probabilities of 32 queries as the A operand of p·v: `[2][tokens/32]` tiles.
    pub(super) p: Vec<u16>,
}

impl HeadScratch {
    pub(super) fn new(tokens: usize, head_dim: usize) -> Self {
        let dim_panel = head_dim.div_ceil(TILE_K) * TILE_LEN;
        let key_panel = tokens.div_ceil(TILE_K) * TILE_LEN;
        let score_ld = tokens.div_ceil(BLOCK) * BLOCK;
        HeadScratch {
            q: vec![0; tokens.div_ceil(TILE_ROWS) * dim_panel],
            k: vec![0; tokens.div_ceil(TILE_COLS) * dim_panel],
            v: vec![0; head_dim.div_ceil(TILE_COLS) * key_panel],
            scores: vec![0.0; BLOCK * score_ld],
            score_ld,
            p: vec![0; 2 * key_panel],
        }
    }
}

/// One head: `out[i][..head_dim] = softmax(scale·q_i·kᵀ)·v` for the `n` tokens of `src` (rows `ld` apart; q, k
/// and v start at the three `columns`), 32 queries at a time so that their scores stay in L1.
///
/// # Safety
/// AMX available; `out` covers `n` rows of `head_dim` values at row stride `ldo`, written by this call only.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn attention_head(
    s: &mut HeadScratch,
    n: usize,
    head_dim: usize,
    scale: f32,
    src: &[f32],
    ld: usize,
    [qc, kc, vc]: [usize; 3],
    out: *mut f32,
    ldo: usize,
) {
    let dim_steps = head_dim.div_ceil(TILE_K);
    let dim_panel = dim_steps * TILE_LEN;
    let key_steps = n.div_ceil(TILE_K);
    let key_panel = key_steps * TILE_LEN;
    let (token_tiles, dim_tiles) = (n.div_ceil(TILE_ROWS), head_dim.div_ceil(TILE_COLS));
    let row = |i: usize, c: usize| &src[i * ld + c..i * ld + c + head_dim];
    for (block, panel) in s.q.chunks_exact_mut(dim_panel).enumerate() {
        for r in 0..TILE_ROWS {
            let i = block * TILE_ROWS + r;
            if i < n {
                write_panel_row(panel, r, row(i, qc));
            } else {
                zero_panel_row(panel, r);
            }
        }
    }
    for (nt, panel) in s.k.chunks_exact_mut(dim_panel).enumerate() {
        pack_vnni_rows(panel, nt, n, head_dim, |key| row(key, kc));
    }
    for (nt, panel) in s.v.chunks_exact_mut(key_panel).enumerate() {
        pack_vnni_columns(panel, nt, head_dim, n, |key| row(key, vc));
    }
    let unit = BlockUnit::start();
    let mut acc = Block([0.0; BLOCK * BLOCK]);
    let ldsc = s.score_ld;
    for mb in 0..token_tiles.div_ceil(2) {
        let mt = (token_tiles - 2 * mb).min(2);
        let (m0, rows) = (mb * BLOCK, (n - mb * BLOCK).min(BLOCK));
        let q = s.q[2 * mb * dim_panel..].as_ptr();
        for nb in 0..token_tiles.div_ceil(2) {
            let nt = (token_tiles - 2 * nb).min(2);
            let k = s.k[2 * nb * dim_panel..].as_ptr();
            let dst = s.scores[nb * BLOCK..].as_mut_ptr();
            unit.block_product(mt, nt, q, k, dim_panel, dim_steps, dst, ldsc);
        }
        // p holds the softmax numerators (in (0, 1], which suits bf16); each output row is divided by its sum
        // below: 64 divisions a query instead of a normalising pass over all its keys.
        let mut inv_sums = [0f32; BLOCK];
        for (r, inv_sum) in inv_sums.iter_mut().enumerate().take(mt * TILE_ROWS) {
            let panel = &mut s.p[(r / TILE_ROWS) * key_panel..(r / TILE_ROWS + 1) * key_panel];
            if r < rows {
                let scores = &mut s.scores[r * ldsc..r * ldsc + n];
                *inv_sum = 1.0 / simd::softmax_numerators(scores, scale);
                write_panel_row(panel, r % TILE_ROWS, scores);
            } else {
                zero_panel_row(panel, r % TILE_ROWS);
            }
        }
        for db in 0..dim_tiles.div_ceil(2) {
            let nt = (dim_tiles - 2 * db).min(2);
            let v = s.v[2 * db * key_panel..].as_ptr();
            unit.block_product(
                mt,
                nt,
                s.p.as_ptr(),
                v,
                key_panel,
                key_steps,
                acc.0.as_mut_ptr(),
                BLOCK,
            );
            let (c0, cols) = (db * BLOCK, (head_dim - db * BLOCK).min(BLOCK));
            for (r, &inv_sum) in inv_sums.iter().enumerate().take(rows) {
                let dst = std::slice::from_raw_parts_mut(out.add((m0 + r) * ldo + c0), cols);
                let src = &acc.0[r * BLOCK..r * BLOCK + cols];
                dst.iter_mut().zip(src).for_each(|(d, &v)| *d = v * inv_sum);
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn attention_head(
    _: &mut HeadScratch,
    _: usize,
    _: usize,
    _: f32,
    _: &[f32],
    _: usize,
    _: [usize; 3],
    _: *mut f32,
    _: usize,
) {
    unreachable!("AMX attention only runs on x86-64, where `available()` can hold")
}
