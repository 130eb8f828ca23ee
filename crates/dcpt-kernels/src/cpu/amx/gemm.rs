//! The GEMM driver `C = epilogue(A·Wᵀ)` on either backend: the AMX block loop, the fp32 path (the panel GEMM
//! of [`super::panels`] on the AVX2 and AVX-512 tiers, `cpu::gemm` on the portable one), and the epilogues
//! applied to each output block while it is in cache.

use std::ops::Range;

use rayon::prelude::*;

use super::layout::*;
use super::pack::{PackedA, PackedB, Rows, Weights};
use super::tiles::*;
use crate::cpu::bf16::to_bf16;
use crate::cpu::gemm::{gemm as sgemm, Mat, MatMut, Store, Threads};
use crate::cpu::scratch::{with_packed_scratch, ScratchSlot, SendPtr};
use crate::cpu::simd;

/// Below this many multiply-adds (about 30 µs on one core at 600 GFLOP/s) waking the thread pool costs more
/// than it saves. An estimate, not tuned by measurement: no shape of the paper's model falls near it.
const PARALLEL_MIN_MACS: usize = 1 << 23;
/// Parts of a parallel product per thread.
const TASKS_PER_THREAD: usize = 4;

/// What is done to each output block (in f32) before it is stored. Bias and residual are indexed by output
/// column; row `i` of the residual starts at `residual[i·ld]`.
#[derive(Debug, Clone, Copy)]
pub enum Epilogue<'a> {
    None,
    Bias(&'a [f32]),
    /// `gelu(x + bias)`, the exact (erf) GELU of PyTorch's `nn.GELU()`.
    BiasGelu(&'a [f32]),
    /// `x + bias + residual`.
    BiasResidual {
        bias: &'a [f32],
        residual: &'a [f32],
        ld: usize,
    },
}

impl Epilogue<'_> {
    pub(super) fn check(&self, m: usize, n: usize) -> Result<()> {
        let bias = match self {
            Epilogue::None => return Ok(()),
            Epilogue::Bias(b) | Epilogue::BiasGelu(b) => b,
            Epilogue::BiasResidual { bias, residual, ld } => {
                check_matrix("gemm: residual", residual.len(), m, n, *ld)?;
                bias
            }
        };
        if bias.len() != n {
            return Err(shape_error(format!(
                "gemm: bias has {} values, expected {n}",
                bias.len()
            )));
        }
        Ok(())
    }

    /// Bias, residual and GELU on the `rows` × `cols` corner of a block whose origin is (`m0`, `n0`).
    pub(super) fn apply(&self, acc: &mut [f32], m0: usize, n0: usize, rows: usize, cols: usize) {
        let add_bias = |acc: &mut [f32], bias: &[f32]| {
            for r in 0..rows {
                let out = &mut acc[r * BLOCK..r * BLOCK + cols];
                out.iter_mut()
                    .zip(&bias[n0..n0 + cols])
                    .for_each(|(o, b)| *o += b);
            }
        };
        match *self {
            Epilogue::None => {}
            Epilogue::Bias(bias) => add_bias(acc, bias),
            Epilogue::BiasGelu(bias) => {
                add_bias(acc, bias);
                // Columns past `cols` are never stored; GELU over whole rows keeps the loop simple.
                simd::gelu(&mut acc[..rows * BLOCK]);
            }
            Epilogue::BiasResidual { bias, residual, ld } => {
                for r in 0..rows {
                    let res = &residual[(m0 + r) * ld + n0..][..cols];
                    let out = &mut acc[r * BLOCK..r * BLOCK + cols];
                    for ((o, b), x) in out.iter_mut().zip(&bias[n0..n0 + cols]).zip(res) {
                        *o += b + x;
                    }
                }
            }
        }
    }
}

pub(super) fn check_operands(m: usize, k: usize, b: &PackedB) -> Result<()> {
    if k != b.k {
        return Err(shape_error(format!(
            "gemm: A is {m} × {k} but the weight is {} × {} (out × in)",
            b.n, b.k
        )));
    }
    Ok(())
}

pub(super) fn check_backends(a: &PackedA, b: &PackedB) -> Result<()> {
    if a.backend() != b.backend() {
        return Err(shape_error(format!(
            "gemm: A was packed for {} but the weight for {}",
            a.backend().name(),
            b.backend().name()
        )));
    }
    Ok(())
}

/// `C = epilogue(A·Wᵀ)`: A (M × K, row `i` at `a[i·lda..]`, f32), W packed in `b` (N × K), C (M × N, row `i`
/// at `c[i·ldc..]`). On AMX, A is converted to bf16 as it is packed (into a per-thread buffer that is reused).
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    m: usize,
    a: &[f32],
    lda: usize,
    b: &PackedB,
    c: &mut [f32],
    ldc: usize,
    epilogue: Epilogue,
) -> Result<()> {
    check_matrix("gemm: A", a.len(), m, b.k, lda)?;
    check_matrix("gemm: C", c.len(), m, b.n, ldc)?;
    epilogue.check(m, b.n)?;
    if m == 0 {
        return Ok(());
    }
    match &b.weights {
        Weights::Fp32(wt) => {
            fp32_gemm(m, a, lda, b.n, b.k, wt, c, ldc, epilogue);
            Ok(())
        }
        Weights::Panels(panels) => {
            super::panels::gemm(m, a, lda, panels, c, ldc, epilogue);
            Ok(())
        }
        Weights::Tiles(_) => {
            with_packed_scratch(b.backend(), [ScratchSlot::GemmInput], |[packed]| {
                packed.repack(m, b.k, a, lda)?;
                gemm_packed(packed, b, c, ldc, epilogue)
            })
        }
    }
}

/// [`gemm()`] on an A that a producer has already packed (bf16 on AMX).
pub fn gemm_packed(
    a: &PackedA,
    b: &PackedB,
    c: &mut [f32],
    ldc: usize,
    epilogue: Epilogue,
) -> Result<()> {
    check_backends(a, b)?;
    check_operands(a.m, a.k, b)?;
    check_matrix("gemm: C", c.len(), a.m, b.n, ldc)?;
    epilogue.check(a.m, b.n)?;
    if a.m == 0 {
        return Ok(());
    }
    match (&a.rows, &b.weights) {
        (Rows::Fp32(rows), Weights::Fp32(wt)) => {
            fp32_gemm(a.m, rows, a.k, b.n, b.k, wt, c, ldc, epilogue);
        }
        (Rows::Fp32(rows), Weights::Panels(panels)) => {
            super::panels::gemm(a.m, rows, a.k, panels, c, ldc, epilogue);
        }
        (Rows::Tiles(rows), Weights::Tiles(tiles)) => {
            let sink = Sink::F32 {
                c: SendPtr(c.as_mut_ptr()),
                ldc,
            };
            bf16_gemm(a.m, rows, b, tiles, sink, epilogue);
        }
        _ => unreachable!("backends checked above"),
    }
    Ok(())
}

/// [`gemm_packed`] that writes its output as the next GEMM's input: `out` (M × N) receives
/// `epilogue(A·Wᵀ)` converted to bf16 on AMX straight from the accumulator block (the MLP's `fc1` + GELU
/// feeding `fc2`).
pub fn gemm_packed_into(
    a: &PackedA,
    b: &PackedB,
    out: &mut PackedA,
    epilogue: Epilogue,
) -> Result<()> {
    check_backends(a, b)?;
    check_operands(a.m, a.k, b)?;
    if out.backend() != b.backend() || out.m != a.m || out.k != b.n {
        return Err(shape_error(format!(
            "gemm: output is {} × {} for {}, expected {} × {} for {}",
            out.m,
            out.k,
            out.backend().name(),
            a.m,
            b.n,
            b.backend().name()
        )));
    }
    epilogue.check(a.m, b.n)?;
    if a.m == 0 {
        return Ok(());
    }
    let out_panel = out.panel_len();
    match (&a.rows, &b.weights, &mut out.rows) {
        (Rows::Fp32(rows), Weights::Fp32(wt), Rows::Fp32(c)) => {
            fp32_gemm(a.m, rows, a.k, b.n, b.k, wt, c, b.n, epilogue);
        }
        (Rows::Fp32(rows), Weights::Panels(panels), Rows::Fp32(c)) => {
            super::panels::gemm(a.m, rows, a.k, panels, c, b.n, epilogue);
        }
        (Rows::Tiles(rows), Weights::Tiles(tiles), Rows::Tiles(c)) => {
            let sink = Sink::Tiles {
                out: SendPtr(c.as_mut_ptr()),
                panel: out_panel,
            };
            bf16_gemm(a.m, rows, b, tiles, sink, epilogue);
        }
        _ => unreachable!("backends checked above"),
    }
    Ok(())
}

/// Where finished output blocks go.
#[derive(Clone, Copy)]
pub(super) enum Sink {
    /// f32 rows at stride `ldc`.
    F32 { c: SendPtr<f32>, ldc: usize },
    /// The tiles of a [`PackedA`] whose K is this GEMM's N (`panel`: bf16 values per 16-row panel).
    Tiles { out: SendPtr<u16>, panel: usize },
}

impl Sink {
    /// Stores the `rows` × `cols` corner of the finished block at (`m0`, `n0`). For a packed output, the block's
    /// 32 columns are one k-tile of the output; its padding (columns ≥ N, rows ≥ M) is written as zeros.
    ///
    /// # Safety
    /// The destination covers the block, and no other thread writes it.
    pub(super) unsafe fn store(
        self,
        acc: &mut [f32],
        m0: usize,
        n0: usize,
        rows: usize,
        cols: usize,
        padded_rows: usize,
    ) {
        match self {
            Sink::F32 { c, ldc } => {
                for r in 0..rows {
                    let dst =
                        std::slice::from_raw_parts_mut(c.get().add((m0 + r) * ldc + n0), cols);
                    dst.copy_from_slice(&acc[r * BLOCK..r * BLOCK + cols]);
                }
            }
            Sink::Tiles { out, panel } => {
                for r in 0..padded_rows.min(BLOCK) {
                    let i = m0 + r;
                    let offset = (i / TILE_ROWS) * panel
                        + (n0 / TILE_K) * TILE_LEN
                        + (i % TILE_ROWS) * TILE_K;
                    let dst = std::slice::from_raw_parts_mut(out.get().add(offset), TILE_K);
                    if r < rows {
                        let row = &mut acc[r * BLOCK..(r + 1) * BLOCK];
                        row[cols..].fill(0.0);
                        to_bf16(row, dst);
                    } else {
                        dst.fill(0);
                    }
                }
            }
        }
    }
}

#[repr(C, align(64))]
pub(super) struct Block(pub(super) [f32; BLOCK * BLOCK]);

pub(super) fn split(range: Range<usize>, parts: usize, part: usize) -> Range<usize> {
    let len = range.end - range.start;
    range.start + part * len / parts..range.start + (part + 1) * len / parts
}

#[cfg(not(target_arch = "x86_64"))]
pub(super) fn bf16_gemm(_: usize, _: &[u16], _: &PackedB, _: &[u16], _: Sink, _: Epilogue) {
    unreachable!("AMX operands are only packed on x86-64, where `available()` can hold")
}

/// The AMX GEMM over 32 × 32 output blocks: column blocks outermost so a 32-column weight panel stays in
/// cache while A streams past it.
#[cfg(target_arch = "x86_64")]
pub(super) fn bf16_gemm(
    m: usize,
    a: &[u16],
    b: &PackedB,
    b_tiles: &[u16],
    sink: Sink,
    epilogue: Epilogue,
) {
    let (n, k) = (b.n, b.k);
    let k_tiles = k.div_ceil(TILE_K);
    let panel = k_tiles * TILE_LEN;
    let (m_tiles, n_tiles) = (m.div_ceil(TILE_ROWS), n.div_ceil(TILE_COLS));
    let (m_blocks, n_blocks) = (m_tiles.div_ceil(2), n_tiles.div_ceil(2));
    let padded_rows = m_tiles * TILE_ROWS;
    let run = |n_range: Range<usize>, m_range: Range<usize>| {
        // SAFETY: a bf16 PackedB exists only where `available()` held.
        let unit = unsafe { BlockUnit::start() };
        let mut acc = Block([0.0; BLOCK * BLOCK]);
        for nb in n_range {
            let nt = (n_tiles - 2 * nb).min(2);
            let b_ptr = b_tiles[2 * nb * panel..].as_ptr();
            let (n0, cols) = (nb * BLOCK, (n - nb * BLOCK).min(BLOCK));
            for mb in m_range.clone() {
                let mt = (m_tiles - 2 * mb).min(2);
                let a_ptr = a[2 * mb * panel..].as_ptr();
                let acc_ptr = acc.0.as_mut_ptr();
                // SAFETY: the unit is started on this thread; the panels hold `k_tiles` tiles for each of the
                // `mt` (`nt`) row (column) tiles the block reads.
                unsafe { unit.block_product(mt, nt, a_ptr, b_ptr, panel, k_tiles, acc_ptr, BLOCK) };
                let (m0, rows) = (mb * BLOCK, (m - mb * BLOCK).min(BLOCK));
                epilogue.apply(&mut acc.0, m0, n0, rows, cols);
                // SAFETY: block (m0, n0) is written by this task only; the sink was checked to cover M × N.
                unsafe { sink.store(&mut acc.0, m0, n0, rows, cols, padded_rows - m0) };
            }
        }
    };
    let threads = rayon::current_num_threads();
    if threads == 1 || m * n * k < PARALLEL_MIN_MACS {
        run(0..n_blocks, 0..m_blocks);
    } else if n_blocks >= threads {
        // A few parts per thread, so that a thread the OS takes away (the machine is shared) does not hold up
        // the whole product: the others steal its parts.
        let parts = n_blocks.min(TASKS_PER_THREAD * threads);
        (0..parts)
            .into_par_iter()
            .for_each(|p| run(split(0..n_blocks, parts, p), 0..m_blocks));
    } else {
        let parts = m_blocks.min(TASKS_PER_THREAD * threads);
        (0..parts)
            .into_par_iter()
            .for_each(|p| run(0..n_blocks, split(0..m_blocks, parts, p)));
    }
}

/// The fp32 path on the tiers without the panel GEMM: C pre-filled with bias (and residual), the `gemm`
/// crate accumulating into it, GELU as a pass over the rows.
#[allow(clippy::too_many_arguments)]
pub(super) fn fp32_gemm(
    m: usize,
    a: &[f32],
    lda: usize,
    n: usize,
    k: usize,
    wt: &[f32],
    c: &mut [f32],
    ldc: usize,
    epilogue: Epilogue,
) {
    let rows = || c_rows(m, n, ldc);
    let accumulate = match epilogue {
        Epilogue::None => false,
        Epilogue::Bias(bias) | Epilogue::BiasGelu(bias) => {
            for r in rows() {
                c[r].copy_from_slice(bias);
            }
            true
        }
        Epilogue::BiasResidual { bias, residual, ld } => {
            for (i, r) in rows().enumerate() {
                let res = &residual[i * ld..i * ld + n];
                for ((o, b), x) in c[r].iter_mut().zip(bias).zip(res) {
                    *o = b + x;
                }
            }
            true
        }
    };
    let store = if accumulate {
        Store::Accumulate
    } else {
        Store::Overwrite
    };
    sgemm(
        MatMut::strided(c, m, n, ldc),
        Mat::strided(a, m, k, lda, 1),
        Mat::row_major(wt, k, n),
        1.0,
        store,
        Threads::All,
    );
    if let Epilogue::BiasGelu(_) = epilogue {
        let c = &mut c[..(m - 1) * ldc + n];
        // Below ~32k values waking the pool costs more than the pass itself.
        let rows_per_task = m
            .div_ceil(rayon::current_num_threads())
            .max((1 << 15) / n.max(1));
        c.par_chunks_mut(rows_per_task * ldc).for_each(|chunk| {
            chunk
                .chunks_mut(ldc)
                .for_each(|row| simd::gelu(&mut row[..n]));
        });
    }
}

/// The index ranges of the `m` rows of an `n`-column matrix stored at stride `ldc`.
pub(super) fn c_rows(m: usize, n: usize, ldc: usize) -> impl Iterator<Item = Range<usize>> {
    (0..m).map(move |i| i * ldc..i * ldc + n)
}
