//! The GEMM operands in the layouts their backend multiplies: weights packed once ([`PackedB`], VNNI tiles or
//! a transposed f32 copy) and activations packed by their producers ([`PackedA`], [`RowBlock`]).

use std::ops::Range;

use rayon::prelude::*;

use super::layout::*;
#[cfg(target_arch = "x86_64")]
use crate::cpu::bf16::lane_mask;
use crate::cpu::bf16::{bf16_to_f32, interleave_bf16, to_bf16, to_bf16_scalar};
#[cfg(target_arch = "x86_64")]
use crate::cpu::detect::has_avx512_bf16;
use crate::cpu::detect::Backend;

/// Column tile `nt` (outputs 16·nt..) of a B operand in VNNI form, `panel[kt][p][j][t] = W[16·nt + j][32·kt +
/// 2p + t]`, for W (n × k) given by rows (`row(j)`: the k inputs of output j, as a linear layer stores its
/// weight); zero beyond n and k.
pub(super) fn pack_vnni_rows<'a>(
    panel: &mut [u16],
    nt: usize,
    n: usize,
    k: usize,
    row: impl Fn(usize) -> &'a [f32],
) {
    // One conversion per row (into a zero-padded buffer), then its k-pairs go 16 pairs apart.
    let mut buf = vec![0u16; k.div_ceil(TILE_K) * TILE_K];
    for j in 0..TILE_COLS {
        let r = nt * TILE_COLS + j;
        if r < n {
            to_bf16(&row(r)[..k], &mut buf[..k]);
        } else {
            buf.fill(0);
        }
        for (tile, chunk) in panel
            .chunks_exact_mut(TILE_LEN)
            .zip(buf.chunks_exact(TILE_K))
        {
            for p in 0..TILE_K / 2 {
                tile[p * TILE_K + 2 * j] = chunk[2 * p];
                tile[p * TILE_K + 2 * j + 1] = chunk[2 * p + 1];
            }
        }
    }
}

/// [`pack_vnni_rows`] for W given by columns (`column(p)`: the n outputs' weights of input p), as attention's
/// v is stored: one row per key, and the keys are the K of p·v.
pub(super) fn pack_vnni_columns<'a>(
    panel: &mut [u16],
    nt: usize,
    n: usize,
    k: usize,
    column: impl Fn(usize) -> &'a [f32],
) {
    let (j0, cols) = (nt * TILE_COLS, TILE_COLS.min(n - nt * TILE_COLS));
    for (kt, tile) in panel.chunks_exact_mut(TILE_LEN).enumerate() {
        for (p, dst) in tile.chunks_exact_mut(TILE_K).enumerate() {
            let values = |c: usize| {
                if c < k {
                    &column(c)[j0..j0 + cols]
                } else {
                    &[][..]
                }
            };
            let c = kt * TILE_K + 2 * p;
            interleave_bf16(values(c), values(c + 1), dst);
        }
    }
}

/// A linear layer's weight (N × K, row-major) in the layout its backend multiplies fastest, packed once.
pub struct PackedB {
    pub(super) n: usize,
    pub(super) k: usize,
    pub(super) weights: Weights,
}

pub(super) enum Weights {
    /// `[N/16][K/32][16 k-pairs][16 n][2]` bf16 bits, zero beyond N and K.
    Tiles(Vec<u16>),
    /// Wᵀ (K × N) row-major, for the `gemm` crate, which reads its right-hand side fastest by rows (see
    /// `ops::LinearWeight::Transposed`): the fp32 backend on the tiers without a panel kernel.
    Fp32(Vec<f32>),
    /// Panels of output channels for the fp32 backend's own GEMM ([`super::panels`]), where it runs
    /// ([`super::panels::runs_at`]).
    Panels(super::panels::Panels),
}

impl Weights {
    /// The fp32 backend's weights for this process's tier, from W (N × K) given by rows at stride `ld`.
    pub(super) fn fp32_rows(n: usize, k: usize, w: &[f32], ld: usize) -> Self {
        let tier = crate::cpu::detect::isa();
        if super::panels::runs_at(tier) {
            return Weights::Panels(super::panels::Panels::from_rows(tier, n, k, w, ld));
        }
        Weights::Fp32(super::train::transpose_strided(w, n, k, ld))
    }

    /// The same from Wᵀ (K × N) given by rows at stride `ld`.
    pub(super) fn fp32_transposed(n: usize, k: usize, wt: &[f32], ld: usize) -> Self {
        let tier = crate::cpu::detect::isa();
        if super::panels::runs_at(tier) {
            return Weights::Panels(super::panels::Panels::from_transposed(tier, n, k, wt, ld));
        }
        let mut out = vec![0f32; n * k];
        for (p, row) in out.chunks_exact_mut(n.max(1)).enumerate().take(k) {
            row.copy_from_slice(&wt[p * ld..p * ld + n]);
        }
        Weights::Fp32(out)
    }
}

impl PackedB {
    /// Packs `weight` (N × K, row-major: `weight[j·k + p]` is output `j`, input `p`) for `backend`.
    pub fn new(backend: Backend, n: usize, k: usize, weight: &[f32]) -> Result<Self> {
        backend.check()?;
        if weight.len() != n * k {
            return Err(shape_error(format!(
                "PackedB: weight has {} values, expected {n} × {k} = {}",
                weight.len(),
                n * k
            )));
        }
        let weights = match backend {
            Backend::Bf16 => {
                let k_tiles = k.div_ceil(TILE_K);
                let panel = k_tiles * TILE_LEN;
                let mut data = vec![0u16; n.div_ceil(TILE_COLS) * panel];
                data.par_chunks_mut(panel.max(1))
                    .enumerate()
                    .for_each(|(nt, panel)| {
                        pack_vnni_rows(panel, nt, n, k, |j| &weight[j * k..(j + 1) * k])
                    });
                Weights::Tiles(data)
            }
            Backend::Fp32 => Weights::fp32_rows(n, k, weight, k),
        };
        Ok(Self { n, k, weights })
    }

    /// The panels of the fp32 backend's own GEMM, where the weight was packed into them.
    pub(crate) fn panels(&self) -> Option<&super::panels::Panels> {
        match &self.weights {
            Weights::Panels(p) => Some(p),
            _ => None,
        }
    }

    pub fn backend(&self) -> Backend {
        match self.weights {
            Weights::Tiles(_) => Backend::Bf16,
            Weights::Fp32(_) | Weights::Panels(_) => Backend::Fp32,
        }
    }

    /// Outputs (rows of the weight).
    pub fn n(&self) -> usize {
        self.n
    }

    /// Inputs (columns of the weight).
    pub fn k(&self) -> usize {
        self.k
    }
}

/// The left-hand side (M × K activations) in the layout its backend multiplies: bf16 tiles for AMX, f32 rows
/// for fp32. Producers (LayerNorm, GELU, another GEMM) write rows into it directly, so the bf16 conversion
/// happens where the values are made, while they are in cache.
pub struct PackedA {
    pub(super) m: usize,
    pub(super) k: usize,
    pub(super) rows: Rows,
}

pub(super) enum Rows {
    /// `[M/16][K/32][16][32]` bf16 bits: each 16-row block is one contiguous panel of K/32 tiles.
    Tiles(Vec<u16>),
    /// M × K row-major.
    Fp32(Vec<f32>),
}

/// Row `r` (0..16) of a 16-row panel (`⌈K/32⌉` tiles) ← bf16(`row`), zero beyond `row.len()`.
pub(super) fn write_panel_row(panel: &mut [u16], r: usize, row: &[f32]) {
    assert!(r < TILE_ROWS && row.len().div_ceil(TILE_K) * TILE_LEN <= panel.len());
    #[cfg(target_arch = "x86_64")]
    if has_avx512_bf16() {
        // SAFETY: the CPU has the features the function was compiled for; the panel holds the row's tiles.
        return unsafe { write_panel_row_avx512(panel, r, row) };
    }
    for (kt, chunk) in row.chunks(TILE_K).enumerate() {
        let dst = &mut panel[kt * TILE_LEN + r * TILE_K..][..TILE_K];
        to_bf16_scalar(chunk, &mut dst[..chunk.len()]);
        dst[chunk.len()..].fill(0);
    }
}

/// [`write_panel_row`] in one call per row: the producers' rows are short (32 values per tile), so a call
/// per tile would cost as much as the conversion.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16,avx512bw,avx512vl")]
pub(super) unsafe fn write_panel_row_avx512(panel: &mut [u16], r: usize, row: &[f32]) {
    use std::arch::x86_64::*;
    for (kt, start) in (0..row.len()).step_by(TILE_K).enumerate() {
        let len = (row.len() - start).min(TILE_K);
        let src = row.as_ptr().add(start);
        let lo = _mm512_maskz_loadu_ps(lane_mask(len.min(16)), src);
        let hi = _mm512_maskz_loadu_ps(lane_mask(len.saturating_sub(16)), src.add(16));
        let packed: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
        let dst = panel.as_mut_ptr().add(kt * TILE_LEN + r * TILE_K);
        _mm512_storeu_si512(dst.cast(), packed);
    }
}

pub(super) fn zero_panel_row(panel: &mut [u16], r: usize) {
    for tile in panel.chunks_exact_mut(TILE_LEN) {
        tile[r * TILE_K..][..TILE_K].fill(0);
    }
}

impl PackedA {
    /// M × K zeros for `backend`.
    pub fn new(backend: Backend, m: usize, k: usize) -> Result<Self> {
        backend.check()?;
        let rows = match backend {
            Backend::Bf16 => Rows::Tiles(vec![
                0;
                m.div_ceil(TILE_ROWS) * k.div_ceil(TILE_K) * TILE_LEN
            ]),
            Backend::Fp32 => Rows::Fp32(vec![0.0; m * k]),
        };
        Ok(Self { m, k, rows })
    }

    /// `a` (M × K, row `i` at `a[i·lda..]`) packed for `backend`.
    pub fn from_f32(backend: Backend, m: usize, k: usize, a: &[f32], lda: usize) -> Result<Self> {
        let mut packed = Self::new(backend, 0, 0)?;
        packed.repack(m, k, a, lda)?;
        Ok(packed)
    }

    /// An empty AMX operand (the start of a tile pack).
    pub(super) fn empty_tiles() -> Self {
        Self {
            m: 0,
            k: 0,
            rows: Rows::Tiles(Vec::new()),
        }
    }

    /// An empty operand for `backend`, for scratch buffers (only made where weights for `backend` exist, so
    /// the backend has been checked).
    pub(crate) fn empty(backend: Backend) -> Self {
        match backend {
            Backend::Bf16 => Self::empty_tiles(),
            Backend::Fp32 => Self {
                m: 0,
                k: 0,
                rows: Rows::Fp32(Vec::new()),
            },
        }
    }

    pub fn backend(&self) -> Backend {
        match self.rows {
            Rows::Tiles(_) => Backend::Bf16,
            Rows::Fp32(_) => Backend::Fp32,
        }
    }

    pub fn m(&self) -> usize {
        self.m
    }

    pub fn k(&self) -> usize {
        self.k
    }

    pub(super) fn panel_len(&self) -> usize {
        self.k.div_ceil(TILE_K) * TILE_LEN
    }

    /// Replaces the contents with `a` (M × K, row `i` at `a[i·lda..]`), reusing the allocation.
    pub fn repack(&mut self, m: usize, k: usize, a: &[f32], lda: usize) -> Result<()> {
        check_matrix("PackedA: A", a.len(), m, k, lda)?;
        self.m = m;
        self.k = k;
        let panel = self.panel_len();
        let parallel = m * k >= 1 << 16;
        match &mut self.rows {
            Rows::Tiles(data) => {
                data.resize(m.div_ceil(TILE_ROWS) * panel, 0);
                let fill = |(block, panel): (usize, &mut [u16])| {
                    for r in 0..TILE_ROWS {
                        let i = block * TILE_ROWS + r;
                        if i < m {
                            write_panel_row(panel, r, &a[i * lda..i * lda + k]);
                        } else {
                            zero_panel_row(panel, r);
                        }
                    }
                };
                if parallel {
                    data.par_chunks_mut(panel.max(1)).enumerate().for_each(fill);
                } else {
                    data.chunks_mut(panel.max(1)).enumerate().for_each(fill);
                }
            }
            Rows::Fp32(data) => {
                data.resize(m * k, 0.0);
                for (i, row) in data.chunks_exact_mut(k.max(1)).enumerate().take(m) {
                    row.copy_from_slice(&a[i * lda..i * lda + k]);
                }
            }
        }
        Ok(())
    }

    /// Row `i` ← `row` (K values), converted to the backend's input type.
    pub fn write_row(&mut self, i: usize, row: &[f32]) -> Result<()> {
        self.check_row(i, row.len())?;
        let (k, panel) = (self.k, self.panel_len());
        match &mut self.rows {
            Rows::Tiles(data) => {
                let block = i / TILE_ROWS;
                write_panel_row(
                    &mut data[block * panel..(block + 1) * panel],
                    i % TILE_ROWS,
                    row,
                )
            }
            Rows::Fp32(data) => data[i * k..(i + 1) * k].copy_from_slice(row),
        }
        Ok(())
    }

    /// Row `i` as f32 (exactly what the GEMM multiplies: bf16 values for AMX).
    pub fn row(&self, i: usize) -> Result<Vec<f32>> {
        self.check_row(i, self.k)?;
        Ok(match &self.rows {
            Rows::Tiles(data) => {
                let panel = &data[(i / TILE_ROWS) * self.panel_len()..];
                (0..self.k)
                    .map(|p| {
                        bf16_to_f32(
                            panel[(p / TILE_K) * TILE_LEN + (i % TILE_ROWS) * TILE_K + p % TILE_K],
                        )
                    })
                    .collect()
            }
            Rows::Fp32(data) => data[i * self.k..(i + 1) * self.k].to_vec(),
        })
    }

    /// Makes this an M × K operand whose producer will write every row (through [`PackedA::row_blocks_mut`]),
    /// reusing the allocation: a scratch operand kept across calls. Only the padding rows past M are zeroed;
    /// the rows' own contents are left as they were until the producer overwrites them.
    pub fn reshape(&mut self, m: usize, k: usize) {
        self.m = m;
        self.k = k;
        let panel = self.panel_len();
        match &mut self.rows {
            Rows::Tiles(data) => {
                data.resize(m.div_ceil(TILE_ROWS) * panel, 0);
                if !m.is_multiple_of(TILE_ROWS) {
                    let last = &mut data[(m / TILE_ROWS) * panel..];
                    for r in m % TILE_ROWS..TILE_ROWS {
                        zero_panel_row(last, r);
                    }
                }
            }
            Rows::Fp32(data) => data.resize(m * k, 0.0),
        }
    }

    /// Disjoint blocks of 16 rows, for producers that fill rows in parallel.
    pub fn row_blocks_mut(&mut self) -> Vec<RowBlock<'_>> {
        let (m, k, panel) = (self.m, self.k, self.panel_len());
        let first_rows = (0..m).step_by(TILE_ROWS);
        match &mut self.rows {
            Rows::Tiles(data) => data
                .chunks_mut(panel.max(1))
                .zip(first_rows)
                .map(|(d, first)| RowBlock {
                    first,
                    rows: TILE_ROWS.min(m - first),
                    k,
                    data: BlockData::Tiles(d),
                })
                .collect(),
            Rows::Fp32(data) => data
                .chunks_mut((TILE_ROWS * k).max(1))
                .zip(first_rows)
                .map(|(d, first)| RowBlock {
                    first,
                    rows: TILE_ROWS.min(m - first),
                    k,
                    data: BlockData::Fp32(d),
                })
                .collect(),
        }
    }

    pub(super) fn check_row(&self, i: usize, len: usize) -> Result<()> {
        if i >= self.m || len != self.k {
            return Err(shape_error(format!(
                "PackedA: row {i} of {len} values, but the matrix is {} × {}",
                self.m, self.k
            )));
        }
        Ok(())
    }
}

/// Up to 16 consecutive rows of a [`PackedA`], writable independently of the other blocks.
pub struct RowBlock<'a> {
    pub(super) first: usize,
    pub(super) rows: usize,
    pub(super) k: usize,
    pub(super) data: BlockData<'a>,
}

pub(super) enum BlockData<'a> {
    Tiles(&'a mut [u16]),
    Fp32(&'a mut [f32]),
}

impl RowBlock<'_> {
    /// The rows this block holds.
    pub fn rows(&self) -> Range<usize> {
        self.first..self.first + self.rows
    }

    /// Row `i` (an index of the whole matrix, within [`RowBlock::rows`]) ← `row` (K values).
    pub fn write_row(&mut self, i: usize, row: &[f32]) -> Result<()> {
        if !self.rows().contains(&i) || row.len() != self.k {
            return Err(shape_error(format!(
                "RowBlock: row {i} of {} values, but the block holds rows {:?} of {}",
                row.len(),
                self.rows(),
                self.k
            )));
        }
        let r = i - self.first;
        match &mut self.data {
            BlockData::Tiles(panel) => write_panel_row(panel, r, row),
            BlockData::Fp32(data) => data[r * self.k..(r + 1) * self.k].copy_from_slice(row),
        }
        Ok(())
    }

    /// Values `k0..k0 + values.len()` of row `i` ← `values`, for producers that assemble a row in pieces
    /// (im2row, one kernel tap at a time, straight from the input map). `k0` must start a tile (a multiple of
    /// 32) and the piece must end on one or at K: on AMX the rest of its last tile is zeroed.
    pub fn write_row_segment(&mut self, i: usize, k0: usize, values: &[f32]) -> Result<()> {
        let end = k0 + values.len();
        let aligned = k0.is_multiple_of(TILE_K) && (end.is_multiple_of(TILE_K) || end == self.k);
        if !self.rows().contains(&i) || end > self.k || !aligned {
            return Err(shape_error(format!(
                "RowBlock: values {k0}..{end} of row {i}, but the block holds rows {:?} of {} (pieces start \
                 and end on multiples of {TILE_K} or at the end)",
                self.rows(),
                self.k
            )));
        }
        let r = i - self.first;
        match &mut self.data {
            BlockData::Tiles(panel) => {
                write_panel_row(&mut panel[(k0 / TILE_K) * TILE_LEN..], r, values)
            }
            BlockData::Fp32(data) => {
                data[r * self.k + k0..r * self.k + end].copy_from_slice(values)
            }
        }
        Ok(())
    }
}
