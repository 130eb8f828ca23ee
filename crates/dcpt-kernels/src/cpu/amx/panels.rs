//! The fp32 backend's GEMM on the AVX2 tier: `C = epilogue(A·Wᵀ)` with W (N × K) packed once into panels of
//! [`NR`] output channels, A read as the caller stores it (row-major at a stride), and a [`MR`] × [`NR`] FMA
//! micro-kernel whose 12 accumulators stay in registers over a block of K.
//!
//! Why not the `gemm` crate here: it packs its right-hand side (the weight) on every call, about 6% of the
//! fp32 forward on an AMD Zen 3, and its epilogues were passes over the whole output (the bias copied into C
//! first, GELU after the product). Here the weight is packed when the model is frozen, the bias and residual
//! are each 6 × 16 tile's starting values, and GELU runs over each parallel part's block of C after its last
//! K block, while the block is in L2. On the ViT-B block shapes one thread runs at 46.7–49.0 GMAC/s against
//! the crate's 44.0–47.0 (AMD EPYC Zen 3, `cargo bench -p dcpt-kernels --bench f32_gemm -- --runs 30`).
//!
//! Layout: panel `p` holds outputs `16p..16p + 16`; within it, for each input `k`, the 16 outputs' weights
//! side by side (`panel[k·16 + j] = W[16p + j][k]`), zero beyond N. A row of A meets a panel as a broadcast
//! per `k` against two 8-lane loads.
//!
//! Which tier runs it: [`runs_at`]. On the AVX-512 tiers the `gemm` crate's AVX-512 kernels stay (no AVX-512
//! form of this kernel has been written or measured), and on the portable tier the crate's own dispatch.

use std::ops::Range;

use rayon::prelude::*;

use super::gemm::{split, Epilogue};
use crate::cpu::detect::Isa;
use crate::cpu::scratch::SendPtr;
use crate::cpu::simd;

/// Output channels per panel (two 8-lane vectors).
pub const NR: usize = 16;
/// Rows per micro-kernel tile: 6 rows × 2 vectors = 12 accumulators, with 2 weight vectors and a broadcast
/// the 15 of AVX2's 16 registers in use.
pub const MR: usize = 6;
/// Inputs per K block: a panel's block (48 KiB) stays in L2 while the rows stream past it, and a tile's
/// partial sums go through memory once per block (the ViT's K = 768 is one block, fc2's 3072 four).
const KC: usize = 768;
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
    cfg!(target_arch = "x86_64") && tier == Isa::Avx2
}

/// Values a packed (N × K) weight occupies.
fn packed_len(n: usize, k: usize) -> usize {
    n.div_ceil(NR) * k * NR
}

/// W (N × K) given by rows: row `j` (the K inputs of output `j`) at `w[j·ld..]`.
pub(crate) fn pack_rows(n: usize, k: usize, w: &[f32], ld: usize) -> Vec<f32> {
    pack_with(n, k, |p, panel| {
        for j in 0..NR.min(n - p * NR) {
            let row = &w[(p * NR + j) * ld..][..k];
            for (kk, &v) in row.iter().enumerate() {
                panel[kk * NR + j] = v;
            }
        }
    })
}

/// W (N × K) given by its transpose: input `k`'s N weights are the row `wt[k·ld..k·ld + N]`.
pub(crate) fn pack_transposed(n: usize, k: usize, wt: &[f32], ld: usize) -> Vec<f32> {
    pack_with(n, k, |p, panel| {
        let (j0, cols) = (p * NR, NR.min(n - p * NR));
        for (kk, dst) in panel.chunks_exact_mut(NR).enumerate() {
            dst[..cols].copy_from_slice(&wt[kk * ld + j0..][..cols]);
        }
    })
}

/// The zeroed panels of an (N × K) weight, each filled by `fill(p, panel)` (in parallel for a large weight).
fn pack_with(n: usize, k: usize, fill: impl Fn(usize, &mut [f32]) + Sync) -> Vec<f32> {
    let mut data = vec![0f32; packed_len(n, k)];
    let panel = (k * NR).max(1);
    if n * k >= PARALLEL_PACK_MIN {
        data.par_chunks_mut(panel)
            .enumerate()
            .for_each(|(p, c)| fill(p, c));
    } else {
        data.chunks_mut(panel)
            .enumerate()
            .for_each(|(p, c)| fill(p, c));
    }
    data
}

/// `C = epilogue(A·Wᵀ)` for A (M × K, row `i` at `a[i·lda..]`), W packed by [`pack_rows`] /
/// [`pack_transposed`] (N × K) and C (M × N, row `i` at `c[i·ldc..]`). Shapes are the caller's to check
/// (`amx::gemm` does, with an error); a mismatch that reaches this function panics. Only the AVX2 tier calls
/// it ([`runs_at`]).
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm(
    m: usize,
    a: &[f32],
    lda: usize,
    (n, k): (usize, usize),
    panels: &[f32],
    c: &mut [f32],
    ldc: usize,
    epilogue: Epilogue,
) {
    assert!(
        panels.len() == packed_len(n, k)
            && (m == 0 || (a.len() >= (m - 1) * lda + k && c.len() >= (m - 1) * ldc + n)),
        "panel gemm: {m} × {k} · ({n} × {k})ᵀ on {} / {} / {} values",
        a.len(),
        panels.len(),
        c.len()
    );
    if m == 0 || n == 0 {
        return;
    }
    let product = Product {
        m,
        n,
        k,
        a,
        lda,
        panels,
        c: SendPtr(c.as_mut_ptr()),
        ldc,
        epilogue,
    };
    let (n_panels, slivers) = (n.div_ceil(NR), m.div_ceil(MR));
    let threads = rayon::current_num_threads();
    if threads == 1 || m * n * k < PARALLEL_MIN_MACS {
        product.run(0..n_panels, 0..slivers);
    } else if n_panels >= 2 * threads {
        let parts = n_panels.min(TASKS_PER_THREAD * threads);
        (0..parts)
            .into_par_iter()
            .for_each(|p| product.run(split(0..n_panels, parts, p), 0..slivers));
    } else {
        let parts = slivers.min(TASKS_PER_THREAD * threads);
        (0..parts)
            .into_par_iter()
            .for_each(|p| product.run(0..n_panels, split(0..slivers, parts, p)));
    }
}

/// One product's operands, shared by its parallel parts (each writes its own tiles of C).
struct Product<'a> {
    m: usize,
    n: usize,
    k: usize,
    a: &'a [f32],
    lda: usize,
    panels: &'a [f32],
    c: SendPtr<f32>,
    ldc: usize,
    epilogue: Epilogue<'a>,
}

impl Product<'_> {
    /// The tiles of panels `panels` × row slivers `slivers`: K blocks outermost, then a panel's block of K
    /// against every sliver.
    fn run(&self, panels: Range<usize>, slivers: Range<usize>) {
        // At least one block, so that K = 0 still writes the epilogue's values.
        let mut k0 = 0;
        loop {
            let kc = KC.min(self.k - k0);
            let first = k0 == 0;
            for p in panels.clone() {
                let (j0, cols) = (p * NR, NR.min(self.n - p * NR));
                let b = &self.panels[p * self.k * NR + k0 * NR..][..kc * NR];
                for s in slivers.clone() {
                    let (i0, rows) = (s * MR, MR.min(self.m - s * MR));
                    let a = &self.a[i0 * self.lda + k0..];
                    if cols == NR {
                        // SAFETY: tile (i0, j0) lies inside C (checked in `gemm`) and belongs to this part
                        // only.
                        let tile = unsafe { self.c.get().add(i0 * self.ldc + j0) };
                        let ldc = self.ldc;
                        if first {
                            // SAFETY: as above.
                            unsafe { self.init(tile, ldc, (i0, j0), (rows, cols)) };
                        }
                        // SAFETY: `a` holds `rows` rows of `kc` values at stride `lda`, `b` a kc × 16 block,
                        // the tile `rows` rows of 16 at stride `ldc`; the tier is AVX2 ([`runs_at`]).
                        unsafe { tile_avx2(rows, kc, a, self.lda, b, tile, ldc) };
                    } else {
                        // The last panel's columns beyond N have no room in C: the tile goes through a
                        // buffer.
                        let mut buf = [0f32; MR * NR];
                        let tile = buf.as_mut_ptr();
                        // SAFETY: the buffer holds MR rows of NR; C's rows are read and written only up to
                        // `cols`, inside C.
                        unsafe {
                            if first {
                                self.init(tile, NR, (i0, j0), (rows, cols));
                            } else {
                                copy_block(
                                    tile,
                                    NR,
                                    self.c.get().add(i0 * self.ldc + j0),
                                    self.ldc,
                                    (rows, cols),
                                );
                            }
                            tile_avx2(rows, kc, a, self.lda, b, tile, NR);
                            copy_block(
                                self.c.get().add(i0 * self.ldc + j0),
                                self.ldc,
                                tile,
                                NR,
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
            let j0 = panels.start * NR;
            let j1 = (panels.end * NR).min(self.n);
            for i in slivers.start * MR..(slivers.end * MR).min(self.m) {
                // SAFETY: row i's columns j0..j1 lie inside C and belong to this part only.
                let row = unsafe {
                    std::slice::from_raw_parts_mut(self.c.get().add(i * self.ldc + j0), j1 - j0)
                };
                simd::gelu_at(Isa::Avx2, row);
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

/// `tile += A·B` for `rows` (≤ [`MR`]) rows of A and a kc × 16 block of a panel.
///
/// # Safety
/// `a` holds `rows` rows of `kc` values at stride `lda`; `b` holds kc × 16 values; `tile` addresses `rows` rows
/// of 16 writable values at stride `ldc`; the CPU has AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
unsafe fn tile_avx2(
    rows: usize,
    kc: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    tile: *mut f32,
    ldc: usize,
) {
    debug_assert!(rows <= MR && b.len() >= kc * NR && a.len() >= (rows - 1) * lda + kc);
    let (a, b) = (a.as_ptr(), b.as_ptr());
    match rows {
        6 => tile_rows_avx2::<6>(kc, a, lda, b, tile, ldc),
        5 => tile_rows_avx2::<5>(kc, a, lda, b, tile, ldc),
        4 => tile_rows_avx2::<4>(kc, a, lda, b, tile, ldc),
        3 => tile_rows_avx2::<3>(kc, a, lda, b, tile, ldc),
        2 => tile_rows_avx2::<2>(kc, a, lda, b, tile, ldc),
        _ => tile_rows_avx2::<1>(kc, a, lda, b, tile, ldc),
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn tile_avx2(_: usize, _: usize, _: &[f32], _: usize, _: &[f32], _: *mut f32, _: usize) {
    unreachable!("the panel GEMM runs only on x86-64 (`runs_at`)")
}

/// The micro-kernel for `R` rows: the tile's 2·R vectors in registers for the whole block of K, one broadcast of
/// A and two loads of B per k.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_rows_avx2<const R: usize>(
    kc: usize,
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
    for kk in 0..kc {
        let b0 = _mm256_loadu_ps(b.add(kk * NR));
        let b1 = _mm256_loadu_ps(b.add(kk * NR + 8));
        for (r, acc) in acc.iter_mut().enumerate() {
            let x = _mm256_broadcast_ss(&*a.add(r * lda + kk));
            acc[0] = _mm256_fmadd_ps(x, b0, acc[0]);
            acc[1] = _mm256_fmadd_ps(x, b1, acc[1]);
        }
    }
    for (r, acc) in acc.iter().enumerate() {
        _mm256_storeu_ps(tile.add(r * ldc), acc[0]);
        _mm256_storeu_ps(tile.add(r * ldc + 8), acc[1]);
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
        let (n, k) = (37, 5);
        let w = random(n * k, 1);
        let wt = crate::cpu::transpose(&w, n, k);
        let rows = pack_rows(n, k, &w, k);
        assert_eq!(rows, pack_transposed(n, k, &wt, n));
        for p in 0..n.div_ceil(NR) {
            for kk in 0..k {
                for j in 0..NR {
                    let v = rows[p * k * NR + kk * NR + j];
                    let want = if p * NR + j < n {
                        w[(p * NR + j) * k + kk]
                    } else {
                        0.0
                    };
                    assert_eq!(v, want, "panel {p}, k {kk}, column {j}");
                }
            }
        }
    }

    #[test]
    fn matches_the_reference_on_every_edge_and_epilogue() {
        // The kernel needs AVX2 and FMA from the CPU, whatever tier the process runs at (on an AVX-512 machine
        // the models use the `gemm` crate, and this test still checks the kernel that `DCPT_CPU=avx2` runs).
        if !cfg!(target_arch = "x86_64") || detect::cpu_isa() < Isa::Avx2 {
            eprintln!(
                "skipped: the panel GEMM needs AVX2 and FMA, this CPU is at the {} tier",
                detect::cpu_isa().name()
            );
            return;
        }
        // Rows not a multiple of 6, columns not of 16, K over one block, strided A and C, on one thread and
        // split by panels and by rows.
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
            let panels = pack_rows(n, k, &w, k);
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
                gemm(m, &a, lda, (n, k), &panels, &mut c, ldc, epilogue);
                let tol = 1e-6 * (k as f32).sqrt() * 4.0 + 1e-6;
                for i in 0..m {
                    for j in 0..n {
                        let (got, want) = (c[i * ldc + j], want[i * n + j]);
                        assert!(
                            (got - want).abs() <= tol,
                            "{m}×{n}×{k} {name}: ({i}, {j}) {got} vs {want}"
                        );
                    }
                    // Past N in each row of C: untouched.
                    assert!(
                        c[i * ldc + n..(i + 1) * ldc].iter().all(|v| v.is_nan()),
                        "{m}×{n}×{k} {name}: row {i} written past N"
                    );
                }
            }
        }
    }
}
