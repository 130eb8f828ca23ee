//! The fp32 backend's GEMM on the AVX2 and AVX-512 tiers: `C = epilogue(A·Wᵀ)` with W (N × K) packed once into
//! panels of output channels, A read as the caller stores it (row-major at a stride), and an FMA micro-kernel
//! whose accumulators stay in registers over a block of K.
//!
//! Why not the `gemm` crate here: it packs its right-hand side (the weight) on every call, about 6% of the
//! fp32 forward on an AMD Zen 3 and 8% on an Intel Ice Lake, and its epilogues were passes over the whole
//! output (the bias copied into C first, GELU after the product). Here the weight is packed when the model is
//! frozen, the bias and residual are each tile's starting values, and GELU runs over each parallel part's
//! block of C after its last K block, while the block is in L2. On the ViT-B block shapes one thread runs at
//! 46.7–49.0 GMAC/s against the crate's 44.0–47.0 (AMD EPYC Zen 3, AVX2) and at about the crate's speed on
//! AVX-512 (Intel Xeon, Ice Lake; `cargo bench -p dcpt-kernels --bench f32_gemm`).
//!
//! Layout: panel `p` of a tier whose panels are `w` wide ([`Kernel::width`]: 16 on AVX2, 48 on AVX-512) holds
//! outputs `w·p..w·p + w`; within it, for each input `k`, the `w` outputs' weights side by side
//! (`panel[k·w + j] = W[w·p + j][k]`), zero beyond N, the whole starting on a 64-byte line. A row of A meets a
//! panel as one broadcast per `k` against the row's vectors: two 8-lane ones on AVX2 (tiles of 6 rows × 16),
//! three 16-lane ones on AVX-512 (8 rows × 48).
//!
//! A's rows are a matrix's ([`gemm`]) or, for a stride-1 convolution, a padded map's positions read tap by
//! tap (`conv`): the same products as on the im2row patches, without gathering them.
//!
//! Which tier runs it: [`runs_at`] (every x86-64 tier with AVX2; the portable tier keeps the crate's own
//! dispatch). The tier is the one the weight was packed at ([`Panels`]), so it is chosen once, with the
//! model.

use std::ops::Range;

use rayon::prelude::*;

use super::gemm::{split, Epilogue};
use crate::cpu::detect::Isa;
use crate::cpu::scratch::SendPtr;
use crate::cpu::simd;

/// Lanes of the vectors a panel is made of (one 16-lane vector, two 8-lane ones).
pub const NR: usize = 16;
/// Rows per AVX2 tile (one 16-wide panel): 6 rows × 2 vectors = 12 accumulators, with 2 weight vectors and a
/// broadcast the 15 of AVX2's 16 registers in use.
const MR_AVX2: usize = 6;
/// Rows per AVX-512 tile (one panel of [`VECTORS_512`] vectors): 8 × 3 = 24 of the 32 registers accumulate,
/// 3 hold the weights and one the broadcast. 6 × 4 ran as fast; 12 × 2 (12 broadcasts to 24 FMAs) slower
/// (Intel Xeon, Ice Lake, `cargo bench -p dcpt-kernels --bench f32_gemm`).
const MR_512: usize = 8;
/// 16-lane vectors across an AVX-512 panel: panels of 48 output channels.
const VECTORS_512: usize = 3;
/// The most rows any tier's tile has (the size of the edge buffer).
const MR_MAX: usize = MR_512;
/// The widest panel of any tier, in values.
const WIDTH_MAX: usize = VECTORS_512 * NR;
/// Inputs per K block: a panel's block (48 KiB on AVX2, 144 KiB on AVX-512) stays in L2 while the rows stream
/// past it, and a tile's partial sums go through memory once per block (the ViT's K = 768 is one block,
/// fc2's 3072 four). On AVX-512, blocks of 128–384 were no faster.
const KC: usize = 768;
/// Where each packed weight starts: a 64-byte line, so that no 16-lane load of a panel row straddles two lines.
/// Unaligned (as `Vec<f32>` is, at 16 bytes), the AVX-512 kernel ran at 0.75–0.85× the `gemm` crate; aligned,
/// at 0.95–1.1× (Intel Xeon, Ice Lake).
const ALIGN_VALUES: usize = 16;
/// Below this many multiply-adds the product runs on the calling thread. Measured on the DCP blocks (AMD EPYC
/// Zen 3, `forward --breakdown-only`, three alternations): from 2^22 their 1×1 convolutions in and out
/// (6.3M) use both cores, and the blocks take 0.8× the time they take from 2^25 (`cpu::gemm`'s threshold for
/// the crate); from 2^20 the 3×3 ones (2.4M), which mostly run beside another branch, split too and lose it.
const PARALLEL_MIN_MACS: usize = 1 << 22;
/// Parts of a parallel product per thread, so that a thread the OS takes away (the machine is shared)
/// leaves its parts to the others.
const TASKS_PER_THREAD: usize = 4;
/// Weights at or above this many values are packed by all threads.
const PARALLEL_PACK_MIN: usize = 1 << 16;

/// Whether the fp32 backend packs its weights into panels and multiplies with this kernel at `tier`.
pub fn runs_at(tier: Isa) -> bool {
    cfg!(target_arch = "x86_64") && tier >= Isa::Avx2
}

/// A tier's micro-kernel: how many rows and vectors one tile of C spans (a tile is one panel wide).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Kernel {
    tier: Isa,
    rows: usize,
    vectors: usize,
}

impl Kernel {
    fn at(tier: Isa) -> Self {
        match tier {
            Isa::Avx512 | Isa::Amx => Self {
                tier,
                rows: MR_512,
                vectors: VECTORS_512,
            },
            _ => Self {
                tier,
                rows: MR_AVX2,
                vectors: 1,
            },
        }
    }

    /// Output channels per panel.
    fn width(self) -> usize {
        self.vectors * NR
    }
}

/// An (N × K) weight in panels, with the tier it was packed at (whose micro-kernel multiplies it): the
/// values start at `store[offset]`, on a 64-byte line ([`ALIGN_VALUES`]).
pub struct Panels {
    store: Vec<f32>,
    offset: usize,
    n: usize,
    k: usize,
    tier: Isa,
}

/// Values a packed (N × K) weight occupies.
fn packed_len(n: usize, k: usize, width: usize) -> usize {
    n.div_ceil(width) * k * width
}

impl Panels {
    /// W (N × K) given by rows: row `j` (the K inputs of output `j`) at `w[j·ld..]`, for `tier` (one that
    /// [`runs_at`]).
    pub(crate) fn from_rows(tier: Isa, n: usize, k: usize, w: &[f32], ld: usize) -> Self {
        let width = Kernel::at(tier).width();
        Self::pack_with(tier, n, k, |p, panel| {
            for j in 0..width.min(n - p * width) {
                let row = &w[(p * width + j) * ld..][..k];
                for (kk, &v) in row.iter().enumerate() {
                    panel[kk * width + j] = v;
                }
            }
        })
    }

    /// W (N × K) given by its transpose: input `k`'s N weights are the row `wt[k·ld..k·ld + N]`.
    pub(crate) fn from_transposed(tier: Isa, n: usize, k: usize, wt: &[f32], ld: usize) -> Self {
        let width = Kernel::at(tier).width();
        Self::pack_with(tier, n, k, |p, panel| {
            let (j0, cols) = (p * width, width.min(n - p * width));
            for (kk, dst) in panel.chunks_exact_mut(width).enumerate() {
                dst[..cols].copy_from_slice(&wt[kk * ld + j0..][..cols]);
            }
        })
    }

    /// The zeroed panels of an (N × K) weight, each filled by `fill(p, panel)` (in parallel for a large
    /// weight).
    fn pack_with(tier: Isa, n: usize, k: usize, fill: impl Fn(usize, &mut [f32]) + Sync) -> Self {
        assert!(runs_at(tier), "panel gemm packed for the {tier} tier");
        let width = Kernel::at(tier).width();
        let len = packed_len(n, k, width);
        let mut store = vec![0f32; len + ALIGN_VALUES];
        let misalignment = store.as_ptr() as usize % (ALIGN_VALUES * 4);
        // `Vec<f32>` is at least 4-byte aligned, so the distance to the next line is whole values.
        let offset = (ALIGN_VALUES * 4 - misalignment) % (ALIGN_VALUES * 4) / 4;
        let values = &mut store[offset..offset + len];
        let panel = (k * width).max(1);
        if n * k >= PARALLEL_PACK_MIN {
            values
                .par_chunks_mut(panel)
                .enumerate()
                .for_each(|(p, c)| fill(p, c));
        } else {
            values
                .chunks_mut(panel)
                .enumerate()
                .for_each(|(p, c)| fill(p, c));
        }
        Self {
            store,
            offset,
            n,
            k,
            tier,
        }
    }

    fn values(&self) -> &[f32] {
        let len = packed_len(self.n, self.k, Kernel::at(self.tier).width());
        &self.store[self.offset..self.offset + len]
    }
}

/// `C = epilogue(A·Wᵀ)` for A (M × K, row `i` at `a[i·lda..]`), W in `panels` (N × K) and C (M × N, row `i`
/// at `c[i·ldc..]`), on the micro-kernel of the tier the panels were packed at. Shapes are the caller's to
/// check (`amx::gemm` does, with an error); a mismatch that reaches this function panics.
pub(crate) fn gemm(
    m: usize,
    a: &[f32],
    lda: usize,
    panels: &Panels,
    c: &mut [f32],
    ldc: usize,
    epilogue: Epilogue,
) {
    let (n, k) = (panels.n, panels.k);
    assert!(
        m == 0 || (a.len() >= (m - 1) * lda + k && c.len() >= (m - 1) * ldc + n),
        "panel gemm: {m} × {k} · ({n} × {k})ᵀ on {} / {} values",
        a.len(),
        c.len()
    );
    if m == 0 || n == 0 {
        return;
    }
    Product::new(m, Lhs::Rows { a, lda }, panels, c, ldc, epilogue).run_all();
}

/// A stride-1 convolution's input, zero-padded: `batch` images of `h` × `w` positions (the padding
/// included) of `c` channels each, position-major and dense, for [`conv`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct PaddedMap<'a> {
    pub(crate) data: &'a [f32],
    pub(crate) batch: usize,
    pub(crate) h: usize,
    pub(crate) w: usize,
    pub(crate) c: usize,
}

/// `C = epilogue(conv(map, W))` for a stride-1 `kh` × `kw` convolution with no padding beyond the map's own,
/// W (N × kh·kw·C, K ordered (ki, kj, c)) in `panels` and C (output positions × N, row `i` at `c[i·ldc..]`):
/// the product of the im2row patches with W, with each tile's rows read straight from the map tap by tap
/// instead of from a gathered patch matrix. The multiply-adds and their order are those of [`gemm`] on the
/// patches (a block of K may end at another tap than the patches' blocks do, where its sums go through C
/// and come back unchanged), so the result is the same to the bit, without writing and reading the patches
/// (7 MiB for the corner head's first layer).
pub(crate) fn conv(
    map: PaddedMap,
    (kh, kw): (usize, usize),
    panels: &Panels,
    c: &mut [f32],
    ldc: usize,
    epilogue: Epilogue,
) {
    let (n, k) = (panels.n, panels.k);
    let (oh, ow) = (
        (map.h + 1).saturating_sub(kh),
        (map.w + 1).saturating_sub(kw),
    );
    let m = map.batch * oh * ow;
    assert!(
        k == kh * kw * map.c
            && map.data.len() >= map.batch * map.h * map.w * map.c
            && (m == 0 || c.len() >= (m - 1) * ldc + n),
        "panel conv: a {kh} × {kw} kernel of {k} inputs on {} × {} × {} × {} ({} values), output of {}",
        map.batch,
        map.h,
        map.w,
        map.c,
        map.data.len(),
        c.len()
    );
    if m == 0 || n == 0 {
        return;
    }
    let lhs = Lhs::Taps {
        map,
        kw,
        out: (oh, ow),
    };
    Product::new(m, lhs, panels, c, ldc, epilogue).run_all();
}

/// Where a product's A rows come from.
#[derive(Clone, Copy)]
enum Lhs<'a> {
    /// A matrix: row `i` at `a[i·lda..]`.
    Rows { a: &'a [f32], lda: usize },
    /// The patches of a convolution over a padded map ([`conv`]): row `i` is output position `i` of the
    /// (batch, oh, ow) output, its K = (ki, kj, c) read from the map position (y + ki, x + kj). A tile's rows
    /// stay within one output row, so that they are consecutive map positions.
    Taps {
        map: PaddedMap<'a>,
        kw: usize,
        out: (usize, usize),
    },
}

impl<'a> Product<'a> {
    /// The product of `m` rows of `lhs` with the weight in `panels` into C (row `i` at `c[i·ldc..]`), on the
    /// micro-kernel of the tier the panels were packed at.
    fn new(
        m: usize,
        lhs: Lhs<'a>,
        panels: &'a Panels,
        c: &mut [f32],
        ldc: usize,
        epilogue: Epilogue<'a>,
    ) -> Self {
        Product {
            m,
            n: panels.n,
            k: panels.k,
            lhs,
            panels: panels.values(),
            c: SendPtr(c.as_mut_ptr()),
            ldc,
            epilogue,
            kernel: Kernel::at(panels.tier),
        }
    }

    /// Slivers (tiles' rows) of the output: runs of up to the kernel's rows (for a convolution, within one
    /// output row).
    fn slivers(&self) -> usize {
        let mr = self.kernel.rows;
        match self.lhs {
            Lhs::Rows { .. } => self.m.div_ceil(mr),
            Lhs::Taps { out: (_, ow), .. } => self.m / ow * ow.div_ceil(mr),
        }
    }

    /// Sliver `s`'s first output row and its number of rows.
    fn sliver(&self, s: usize) -> (usize, usize) {
        let mr = self.kernel.rows;
        match self.lhs {
            Lhs::Rows { .. } => (s * mr, mr.min(self.m - s * mr)),
            Lhs::Taps { out: (_, ow), .. } => {
                let per_row = ow.div_ceil(mr);
                let (row, x0) = (s / per_row, s % per_row * mr);
                (row * ow + x0, mr.min(ow - x0))
            }
        }
    }

    /// The length of the block of K from `k0`: [`KC`] at most; for a convolution, whole taps while a tap's
    /// channels fit in [`KC`] (the small-channel DCP convolutions are then one block, their accumulators in
    /// registers across every tap), else within one tap.
    fn block(&self, k0: usize) -> usize {
        let kc = KC.min(self.k - k0);
        match self.lhs {
            Lhs::Rows { .. } => kc,
            // No channels: K = 0, one empty block.
            Lhs::Taps { map, .. } if map.c == 0 => 0,
            Lhs::Taps { map, .. } if map.c <= KC => kc / map.c * map.c,
            Lhs::Taps { map, .. } => kc.min(map.c - k0 % map.c),
        }
    }

    /// The A rows of the sliver from output row `i0` for the block of K from `k0` (`kc` long): where its
    /// first segment starts, the row stride, each segment's offset from that start, and the segments'
    /// length. A matrix's block is one segment; a convolution's is one a tap, the taps' offsets taken from
    /// `tap_offsets` (tap `t` of a position at `tap_offsets[t]` values from it).
    fn rows_a<'t>(
        &self,
        i0: usize,
        (k0, kc): (usize, usize),
        tap_offsets: &'t [usize],
    ) -> (&'a [f32], usize, &'t [usize], usize) {
        const ONE: &[usize] = &[0];
        if kc == 0 {
            return (&[], 1, &[], 0);
        }
        match self.lhs {
            Lhs::Rows { a, lda } => (&a[i0 * lda + k0..], lda, ONE, kc),
            Lhs::Taps {
                map, out: (oh, ow), ..
            } => {
                let (tap, c0) = (k0 / map.c, k0 % map.c);
                let (row, x) = (i0 / ow, i0 % ow);
                let (b, y) = (row / oh, row % oh);
                let p = (b * map.h + y) * map.w + x;
                let taps = kc.div_ceil(map.c);
                let offsets = &tap_offsets[tap..tap + taps];
                (&map.data[p * map.c + c0..], map.c, offsets, kc.min(map.c))
            }
        }
    }

    /// For a convolution, tap `t`'s offset in a padded map from the position it is read for (`(ki, kj)` =
    /// `(t / kw, t % kw)`); nothing for a matrix.
    fn tap_offsets(&self) -> Vec<usize> {
        match self.lhs {
            Lhs::Rows { .. } => Vec::new(),
            Lhs::Taps { map, kw, .. } => (0..self.k.checked_div(map.c).unwrap_or(0))
                .map(|t| ((t / kw) * map.w + t % kw) * map.c)
                .collect(),
        }
    }

    /// The whole product, split over the pool's threads by panels or by slivers.
    fn run_all(&self) {
        let (n, k, m) = (self.n, self.k, self.m);
        let (n_panels, slivers) = (n.div_ceil(self.kernel.width()), self.slivers());
        let threads = rayon::current_num_threads();
        if threads == 1 || m * n * k < PARALLEL_MIN_MACS {
            self.run(0..n_panels, 0..slivers);
        } else if n_panels >= 2 * threads {
            let parts = n_panels.min(TASKS_PER_THREAD * threads);
            (0..parts)
                .into_par_iter()
                .for_each(|p| self.run(split(0..n_panels, parts, p), 0..slivers));
        } else {
            let parts = slivers.min(TASKS_PER_THREAD * threads);
            (0..parts)
                .into_par_iter()
                .for_each(|p| self.run(0..n_panels, split(0..slivers, parts, p)));
        }
    }
}

/// One product's operands, shared by its parallel parts (each writes its own tiles of C).
struct Product<'a> {
    /// Rows of C.
    m: usize,
    n: usize,
    k: usize,
    lhs: Lhs<'a>,
    panels: &'a [f32],
    c: SendPtr<f32>,
    ldc: usize,
    epilogue: Epilogue<'a>,
    kernel: Kernel,
}

impl Product<'_> {
    /// The tiles of panels `panels` × row slivers `slivers`: K blocks outermost, then a tile's panels' block
    /// of K against every sliver.
    fn run(&self, panels: Range<usize>, slivers: Range<usize>) {
        let pw = self.kernel.width();
        let tap_offsets = self.tap_offsets();
        // At least one block, so that K = 0 still writes the epilogue's values.
        let mut k0 = 0;
        loop {
            let kc = self.block(k0);
            let first = k0 == 0;
            for p in panels.clone() {
                let (j0, cols) = (p * pw, pw.min(self.n - p * pw));
                // The last panel may be narrower: its tiles span only the vectors that hold columns.
                let span = cols.div_ceil(NR);
                let b = &self.panels[p * self.k * pw + k0 * pw..];
                for s in slivers.clone() {
                    let (i0, rows) = self.sliver(s);
                    let (a, lda, offsets, segment) = self.rows_a(i0, (k0, kc), &tap_offsets);
                    let operands = Operands {
                        rows,
                        span,
                        segment,
                        offsets,
                        a,
                        lda,
                        b,
                    };
                    if cols == span * NR {
                        // SAFETY: tile (i0, j0) lies inside C (checked in `gemm`) and belongs to this part
                        // only.
                        let tile = unsafe { self.c.get().add(i0 * self.ldc + j0) };
                        let ldc = self.ldc;
                        if first {
                            // SAFETY: as above.
                            unsafe { self.init(tile, ldc, (i0, j0), (rows, cols)) };
                        }
                        // SAFETY: the operands lie inside A and the panels (`Operands`), the tile inside C;
                        // the CPU has the tier the panels were packed at.
                        unsafe { self.kernel.multiply(&operands, tile, ldc) };
                    } else {
                        // The last panel's columns beyond N have no room in C: the tile goes through a
                        // buffer.
                        let mut buf = [0f32; MR_MAX * WIDTH_MAX];
                        let (tile, ld) = (buf.as_mut_ptr(), span * NR);
                        // SAFETY: the buffer holds `rows` rows of `ld`; C's rows are read and written only
                        // up to `cols`, inside C.
                        unsafe {
                            if first {
                                self.init(tile, ld, (i0, j0), (rows, cols));
                            } else {
                                copy_block(
                                    tile,
                                    ld,
                                    self.c.get().add(i0 * self.ldc + j0),
                                    self.ldc,
                                    (rows, cols),
                                );
                            }
                            self.kernel.multiply(&operands, tile, ld);
                            copy_block(
                                self.c.get().add(i0 * self.ldc + j0),
                                self.ldc,
                                tile,
                                ld,
                                (rows, cols),
                            );
                        }
                    }
                }
            }
            k0 += kc;
            if k0 >= self.k {
                break;
            }
        }
        self.finish(panels, slivers);
    }

    /// The tile's starting values: the bias (and residual) of the epilogue, or zero.
    ///
    /// # Safety
    /// `tile` addresses `rows` rows of `cols` writable values `ld` apart.
    unsafe fn init(
        &self,
        tile: *mut f32,
        ld: usize,
        (i0, j0): (usize, usize),
        (rows, cols): (usize, usize),
    ) {
        for r in 0..rows {
            let dst = std::slice::from_raw_parts_mut(tile.add(r * ld), cols);
            match self.epilogue {
                Epilogue::None => dst.fill(0.0),
                Epilogue::Bias(bias) | Epilogue::BiasGelu(bias) => {
                    dst.copy_from_slice(&bias[j0..j0 + cols])
                }
                Epilogue::BiasResidual {
                    bias,
                    residual,
                    ld: rld,
                } => {
                    let res = &residual[(i0 + r) * rld + j0..][..cols];
                    for ((o, b), x) in dst.iter_mut().zip(&bias[j0..j0 + cols]).zip(res) {
                        *o = b + x;
                    }
                }
            }
        }
    }

    /// What follows the whole sum (GELU), over this part's block of C while it is in L2 (per tile, the
    /// 16-value rows cost twice as much).
    fn finish(&self, panels: Range<usize>, slivers: Range<usize>) {
        if let Epilogue::BiasGelu(_) = self.epilogue {
            let pw = self.kernel.width();
            let j0 = panels.start * pw;
            let j1 = (panels.end * pw).min(self.n);
            let rows = slivers.flat_map(|s| {
                let (i0, rows) = self.sliver(s);
                i0..i0 + rows
            });
            for i in rows {
                // SAFETY: row i's columns j0..j1 lie inside C and belong to this part only.
                let row = unsafe {
                    std::slice::from_raw_parts_mut(self.c.get().add(i * self.ldc + j0), j1 - j0)
                };
                simd::gelu_at(self.kernel.tier, row);
            }
        }
    }
}

/// Copies a `rows` × `cols` block between two row-strided buffers.
///
/// # Safety
/// `dst` and `src` address `rows` rows of `cols` values at their strides, and do not overlap.
unsafe fn copy_block(
    dst: *mut f32,
    ld_dst: usize,
    src: *const f32,
    ld_src: usize,
    (rows, cols): (usize, usize),
) {
    for r in 0..rows {
        std::ptr::copy_nonoverlapping(src.add(r * ld_src), dst.add(r * ld_dst), cols);
    }
}

/// Calls `$f::<R>($args)` (or `$f::<R, P>`) for the `R` of `$rows`: one of the listed counts, 1 otherwise.
#[cfg(target_arch = "x86_64")]
macro_rules! by_rows {
    ($rows:expr, $f:ident, $args:tt; $($r:literal)*) => {
        match $rows {
            $($r => $f::<$r> $args,)*
            _ => $f::<1> $args,
        }
    };
    ($rows:expr, $f:ident :: $p:literal, $args:tt; $($r:literal)*) => {
        match $rows {
            $($r => $f::<$r, $p> $args,)*
            _ => $f::<1, $p> $args,
        }
    };
}

/// One tile's operands: `rows` rows of A (`lda` apart) against `span` vectors of a panel's block of K (row
/// `k` of the block at `b[k·w..]`, `w` the kernel's panel width). The block's K is read from each row in
/// segments of `segment` values (one for a matrix, one a tap for a convolution), in order.
struct Operands<'a> {
    rows: usize,
    span: usize,
    /// Each segment's length in K: the block of K is `offsets.len()` segments, consecutive in the panel.
    segment: usize,
    /// Where each segment's values start in a row of A, from `a`.
    offsets: &'a [usize],
    a: &'a [f32],
    lda: usize,
    b: &'a [f32],
}

impl Kernel {
    /// `tile += A·B` on the tier's micro-kernel.
    ///
    /// # Safety
    /// `tile` addresses `o.rows` rows of `16·o.span` writable values at stride `ldc`; the CPU has the
    /// kernel's tier; `o.rows` ≤ the kernel's rows, `o.span` ≤ its vectors.
    unsafe fn multiply(&self, o: &Operands, tile: *mut f32, ldc: usize) {
        let width = self.width();
        let kc = o.segment * o.offsets.len();
        debug_assert!(
            o.rows >= 1
                && o.rows <= self.rows
                && o.span >= 1
                && o.span <= self.vectors
                && o.offsets
                    .iter()
                    .all(|&off| o.a.len() >= (o.rows - 1) * o.lda + off + o.segment)
                && (kc == 0 || o.b.len() >= (kc - 1) * width + o.span * NR)
        );
        #[cfg(target_arch = "x86_64")]
        {
            let (seg, offs, a, lda, b) = (o.segment, o.offsets, o.a.as_ptr(), o.lda, o.b.as_ptr());
            let wide = matches!(self.tier, Isa::Avx512 | Isa::Amx);
            match (wide, o.span) {
                (true, 3) => by_rows!(o.rows, tile_rows_avx512::3,
                    (seg, offs, a, lda, b, width, tile, ldc); 8 7 6 5 4 3 2),
                (true, 2) => by_rows!(o.rows, tile_rows_avx512::2,
                    (seg, offs, a, lda, b, width, tile, ldc); 8 7 6 5 4 3 2),
                (true, _) => by_rows!(o.rows, tile_rows_avx512::1,
                    (seg, offs, a, lda, b, width, tile, ldc); 8 7 6 5 4 3 2),
                (false, _) => {
                    by_rows!(o.rows, tile_rows_avx2, (seg, offs, a, lda, b, tile, ldc); 6 5 4 3 2)
                }
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (o, tile, ldc, width);
            unreachable!("the panel GEMM runs only on x86-64 (`runs_at`)")
        }
    }
}

/// The AVX2 micro-kernel for `R` rows: the tile's 2·R vectors in registers for the whole block of K (every
/// segment of it), one broadcast of A and two loads of B per k.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_rows_avx2<const R: usize>(
    segment: usize,
    offsets: &[usize],
    a: *const f32,
    lda: usize,
    b: *const f32,
    tile: *mut f32,
    ldc: usize,
) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm256_setzero_ps(); 2]; R];
    for (r, acc) in acc.iter_mut().enumerate() {
        acc[0] = _mm256_loadu_ps(tile.add(r * ldc));
        acc[1] = _mm256_loadu_ps(tile.add(r * ldc + 8));
    }
    for (s, &off) in offsets.iter().enumerate() {
        let (a, b) = (a.add(off), b.add(s * segment * NR));
        for kk in 0..segment {
            let b0 = _mm256_loadu_ps(b.add(kk * NR));
            let b1 = _mm256_loadu_ps(b.add(kk * NR + 8));
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = _mm256_broadcast_ss(&*a.add(r * lda + kk));
                acc[0] = _mm256_fmadd_ps(x, b0, acc[0]);
                acc[1] = _mm256_fmadd_ps(x, b1, acc[1]);
            }
        }
    }
    for (r, acc) in acc.iter().enumerate() {
        _mm256_storeu_ps(tile.add(r * ldc), acc[0]);
        _mm256_storeu_ps(tile.add(r * ldc + 8), acc[1]);
    }
}

/// The AVX-512 micro-kernel for `R` rows and `P` vectors: the tile's R·P vectors in registers for the whole
/// block of K (every segment of it), one broadcast of A and P loads of B per k.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn tile_rows_avx512<const R: usize, const P: usize>(
    segment: usize,
    offsets: &[usize],
    a: *const f32,
    lda: usize,
    b: *const f32,
    width: usize,
    tile: *mut f32,
    ldc: usize,
) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm512_setzero_ps(); P]; R];
    for (r, acc) in acc.iter_mut().enumerate() {
        for (q, acc) in acc.iter_mut().enumerate() {
            *acc = _mm512_loadu_ps(tile.add(r * ldc + q * NR));
        }
    }
    for (s, &off) in offsets.iter().enumerate() {
        let (a, b) = (a.add(off), b.add(s * segment * width));
        for kk in 0..segment {
            let mut w = [_mm512_setzero_ps(); P];
            for (q, w) in w.iter_mut().enumerate() {
                *w = _mm512_loadu_ps(b.add(kk * width + q * NR));
            }
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = _mm512_set1_ps(*a.add(r * lda + kk));
                for (acc, w) in acc.iter_mut().zip(&w) {
                    *acc = _mm512_fmadd_ps(x, *w, *acc);
                }
            }
        }
    }
    for (r, acc) in acc.iter().enumerate() {
        for (q, acc) in acc.iter().enumerate() {
            _mm512_storeu_ps(tile.add(r * ldc + q * NR), *acc);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::detect;

    fn random(len: usize, seed: u64) -> Vec<f32> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..len).map(|_| rng.random_range(-0.5f32..0.5)).collect()
    }

    /// `epilogue(A·Wᵀ)` in f64 sums, rounded once.
    fn reference(
        m: usize,
        n: usize,
        k: usize,
        a: &[f32],
        lda: usize,
        w: &[f32],
        epilogue: Epilogue,
    ) -> Vec<f32> {
        let mut out = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let s: f64 = (0..k)
                    .map(|p| a[i * lda + p] as f64 * w[j * k + p] as f64)
                    .sum();
                let mut v = s as f32;
                match epilogue {
                    Epilogue::None => {}
                    Epilogue::Bias(b) => v += b[j],
                    Epilogue::BiasGelu(b) => {
                        let mut x = [v + b[j]];
                        simd::gelu_at(Isa::Portable, &mut x);
                        v = x[0];
                    }
                    Epilogue::BiasResidual { bias, residual, ld } => {
                        v += bias[j] + residual[i * ld + j]
                    }
                }
                out[i * n + j] = v;
            }
        }
        out
    }

    #[test]
    fn packing_places_every_weight_and_zero_pads() {
        let (n, k) = (101, 5);
        let w = random(n * k, 1);
        let wt = crate::cpu::transpose(&w, n, k);
        // Packing needs no instruction of the tier: both layouts are checked on any CPU.
        for tier in [Isa::Avx2, Isa::Avx512] {
            let width = Kernel::at(tier).width();
            let packed = Panels::from_rows(tier, n, k, &w, k);
            let rows = packed.values();
            assert_eq!(rows.as_ptr() as usize % (ALIGN_VALUES * 4), 0, "{tier}");
            assert_eq!(rows, Panels::from_transposed(tier, n, k, &wt, n).values());
            for p in 0..n.div_ceil(width) {
                for kk in 0..k {
                    for j in 0..width {
                        let v = rows[p * k * width + kk * width + j];
                        let want = if p * width + j < n {
                            w[(p * width + j) * k + kk]
                        } else {
                            0.0
                        };
                        assert_eq!(v, want, "{tier}: panel {p}, k {kk}, column {j}");
                    }
                }
            }
        }
    }

    #[test]
    fn matches_the_reference_on_every_edge_and_epilogue() {
        // Each micro-kernel the CPU can run, whatever tier the process runs at (so an AVX-512 machine checks
        // the AVX2 kernel that `DCPT_CPU=avx2` runs, too).
        let tiers: Vec<Isa> = [Isa::Avx2, Isa::Avx512]
            .into_iter()
            .filter(|&t| cfg!(target_arch = "x86_64") && detect::cpu_isa() >= t)
            .collect();
        if tiers.is_empty() {
            eprintln!(
                "skipped: the panel GEMM needs AVX2 and FMA, this CPU is at the {} tier",
                detect::cpu_isa().name()
            );
            return;
        }
        for tier in tiers {
            check_every_edge_and_epilogue(tier);
        }
    }

    fn check_every_edge_and_epilogue(tier: Isa) {
        // Rows not a multiple of the tile's, columns not of 16 (and an odd number of panels), K over one
        // block, strided A and C, on one thread and split by panels and by rows.
        for &(m, n, k) in &[
            (1, 1, 1),
            (5, 3, 0),
            (7, 17, 3),
            (13, 40, 770),
            (320, 96, 1600),
            (400, 2304, 40),
            (600, 32, 288),
        ] {
            let lda = k + 3;
            let ldc = n + 5;
            let a = random(m * lda, 2);
            let w = random(n * k, 3);
            let bias = random(n, 4);
            let residual = random(m * ldc, 5);
            let panels = Panels::from_rows(tier, n, k, &w, k);
            for (name, epilogue) in [
                ("none", Epilogue::None),
                ("bias", Epilogue::Bias(&bias)),
                ("bias+gelu", Epilogue::BiasGelu(&bias)),
                (
                    "bias+residual",
                    Epilogue::BiasResidual {
                        bias: &bias,
                        residual: &residual,
                        ld: ldc,
                    },
                ),
            ] {
                let want = reference(m, n, k, &a, lda, &w, epilogue);
                let mut c = vec![f32::NAN; m * ldc];
                gemm(m, &a, lda, &panels, &mut c, ldc, epilogue);
                let tol = 1e-6 * (k as f32).sqrt() * 4.0 + 1e-6;
                for i in 0..m {
                    for j in 0..n {
                        let (got, want) = (c[i * ldc + j], want[i * n + j]);
                        assert!(
                            (got - want).abs() <= tol,
                            "{tier} {m}×{n}×{k} {name}: ({i}, {j}) {got} vs {want}"
                        );
                    }
                    // Past N in each row of C: untouched.
                    assert!(
                        c[i * ldc + n..(i + 1) * ldc].iter().all(|v| v.is_nan()),
                        "{tier} {m}×{n}×{k} {name}: row {i} written past N"
                    );
                }
            }
        }
    }
}
