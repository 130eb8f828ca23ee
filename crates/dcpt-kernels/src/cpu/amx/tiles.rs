//! The micro-kernels that multiply one 32 × 32 output block of the bf16 GEMMs, on the [`Bf16Unit`] this
//! process has: AMX tiles (their configuration, the per-thread guard that loads and releases it, the tile
//! kernel) or the AVX-512 BF16 dot products on the same operand layouts. [`BlockUnit`] is the one branch.

use super::layout::{TILE_COLS, TILE_K, TILE_LEN, TILE_ROWS};
#[cfg(target_arch = "x86_64")]
use crate::cpu::detect::{bf16_unit, Bf16Unit};

/// Palette 1 with all eight tiles at 16 rows × 64 bytes.
#[repr(C, align(64))]
pub(super) struct TileConfig([u8; 64]);

pub(super) const fn tile_config() -> TileConfig {
    let mut bytes = [0u8; 64];
    bytes[0] = 1;
    let mut i = 0;
    while i < 8 {
        bytes[16 + 2 * i] = 64; // bytes per row (u16, little-endian)
        bytes[48 + i] = TILE_ROWS as u8;
        i += 1;
    }
    TileConfig(bytes)
}

pub(super) static TILE_CONFIG: TileConfig = tile_config();

/// The tile configuration loaded on this thread for as long as the guard lives. Tile state is per thread:
/// every thread that runs tile instructions (rayon workers included) takes one, and dropping it releases the
/// tiles so that the thread stops carrying 8 KiB of extra XSAVE state.
pub(crate) struct Tiles(std::marker::PhantomData<*const ()>);

impl Tiles {
    /// # Safety
    /// [`available`] must have returned true (the process holds the tile permission).
    #[cfg(target_arch = "x86_64")]
    pub(crate) unsafe fn configure() -> Self {
        std::arch::asm!(
            "ldtilecfg [{cfg}]",
            cfg = in(reg) &TILE_CONFIG as *const TileConfig,
            options(nostack, readonly)
        );
        Tiles(std::marker::PhantomData)
    }
}

#[cfg(target_arch = "x86_64")]
impl Drop for Tiles {
    fn drop(&mut self) {
        // SAFETY: the tiles were configured by `configure`.
        unsafe { std::arch::asm!("tilerelease", options(nostack, nomem)) }
    }
}

/// Zeroes the accumulator tiles of an `MT` × `NT` block: tmm0..3 hold (row tile, column tile) = (0,0) (0,1)
/// (1,0) (1,1); tmm4, 5 take the A tiles and tmm6, 7 the B tiles of a step ([`block_step!`]).
///
/// # Safety
/// Tiles configured on this thread.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn zero_block<const MT: usize, const NT: usize>() {
    use std::arch::asm;
    asm!("tilezero tmm0", options(nostack, nomem));
    if NT == 2 {
        asm!("tilezero tmm1", options(nostack, nomem));
    }
    if MT == 2 {
        asm!("tilezero tmm2", options(nostack, nomem));
    }
    if MT == 2 && NT == 2 {
        asm!("tilezero tmm3", options(nostack, nomem));
    }
}

/// One k step of an `$mt` × `$nt` block: the A tiles at `$a0` (and `$a1`), rows `$sa` bytes apart, the B tiles at
/// `$b0` (and `$b1`), rows `$sb` apart, multiplied into the accumulators by the tile product `$dp` (a mnemonic).
#[cfg(target_arch = "x86_64")]
macro_rules! block_step {
    ($dp:literal, $mt:expr, $nt:expr, ($a0:expr, $a1:expr, $sa:expr), ($b0:expr, $b1:expr, $sb:expr)) => {{
        use std::arch::asm;
        asm!("tileloadd tmm4, [{p} + {s}]", p = in(reg) $a0, s = in(reg) $sa, options(nostack, readonly));
        asm!("tileloadd tmm6, [{p} + {s}]", p = in(reg) $b0, s = in(reg) $sb, options(nostack, readonly));
        asm!(concat!($dp, " tmm0, tmm4, tmm6"), options(nostack, nomem));
        if $nt == 2 {
            asm!("tileloadd tmm7, [{p} + {s}]", p = in(reg) $b1, s = in(reg) $sb, options(nostack, readonly));
            asm!(concat!($dp, " tmm1, tmm4, tmm7"), options(nostack, nomem));
        }
        if $mt == 2 {
            asm!("tileloadd tmm5, [{p} + {s}]", p = in(reg) $a1, s = in(reg) $sa, options(nostack, readonly));
            asm!(concat!($dp, " tmm2, tmm5, tmm6"), options(nostack, nomem));
            if $nt == 2 {
                asm!(concat!($dp, " tmm3, tmm5, tmm7"), options(nostack, nomem));
            }
        }
    }};
}

/// Stores the accumulator tiles of an `MT` × `NT` block: tile (i, j) at `at[2·i + j]`, rows `ld` bytes apart.
///
/// # Safety
/// Tiles configured on this thread; each pointer of the block covers 16 rows of 64 bytes `ld` apart.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn store_block<const MT: usize, const NT: usize, T>(at: [*mut T; 4], ld: usize) {
    use std::arch::asm;
    asm!("tilestored [{p} + {s}], tmm0", p = in(reg) at[0], s = in(reg) ld, options(nostack));
    if NT == 2 {
        asm!("tilestored [{p} + {s}], tmm1", p = in(reg) at[1], s = in(reg) ld, options(nostack));
    }
    if MT == 2 {
        asm!("tilestored [{p} + {s}], tmm2", p = in(reg) at[2], s = in(reg) ld, options(nostack));
    }
    if MT == 2 && NT == 2 {
        asm!("tilestored [{p} + {s}], tmm3", p = in(reg) at[3], s = in(reg) ld, options(nostack));
    }
}

/// One output block of `MT` × `NT` accumulator tiles (up to 32 × 32): `acc = A·B` over `k_tiles` steps of 32.
/// `a` and `b` point at the first tile of the block's first row and column panels; the second row (column)
/// panel starts `panel` elements later; within a panel the k steps are consecutive tiles. `acc` is a 32 × 32
/// f32 block with rows `acc_ld` floats apart.
///
/// # Safety
/// Tiles configured on this thread; the pointers cover what they address.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(super) unsafe fn tile_block<const MT: usize, const NT: usize>(
    a: *const u16,
    b: *const u16,
    panel: usize,
    k_tiles: usize,
    acc: *mut f32,
    acc_ld: usize,
) {
    zero_block::<MT, NT>();
    let stride = 2 * TILE_K; // bytes per tile row, A and B alike
    for step in 0..k_tiles {
        let a0 = a.add(step * TILE_LEN);
        let b0 = b.add(step * TILE_LEN);
        if step + PREFETCH_STEPS < k_tiles {
            prefetch_tile(a0.add(PREFETCH_STEPS * TILE_LEN));
            if MT == 2 {
                prefetch_tile(a0.add(panel + PREFETCH_STEPS * TILE_LEN));
            }
        }
        block_step!(
            "tdpbf16ps",
            MT,
            NT,
            (a0, a0.add(panel), stride),
            (b0, b0.add(panel), stride)
        );
    }
    let below = TILE_ROWS * acc_ld;
    // Only the block's own tiles are written (wrapping: the others' addresses may lie past the block).
    let at = [
        acc,
        acc.wrapping_add(TILE_COLS),
        acc.wrapping_add(below),
        acc.wrapping_add(below + TILE_COLS),
    ];
    store_block::<MT, NT, f32>(at, acc_ld * 4);
}

/// Bytes of k in one step of [`int8_tile_block`]: a tile row of u8 activation codes (16 groups of 4 k).
#[cfg(target_arch = "x86_64")]
const INT8_STEP_K: usize = 64;

/// One block of `MT` × `NT` int32 accumulator tiles (up to 32 rows × 32 channels) of the int8 GEMM
/// (`cpu::int8`), on AMX-INT8: `out = A·B` over `k_steps` steps of [`INT8_STEP_K`] k, each step a `tdpbusd`
/// (u8 activations × s8 weights, four products summed into each i32 lane, no saturation; the exact sums of
/// every other form). `a`: the block's first row of codes, rows `lda` bytes apart (the row-major codes are
/// already the A tile layout). `b`: the first panel's weights from the block's first k (a panel stores 64
/// bytes a group of 4 k, 16 channels × 4 bytes, which is a B tile row; a step is 16 groups, 1 KiB); the second
/// panel `panel` bytes later. Accumulator tile (i, j) is stored at `out[j]` + 16·i rows, rows 16 i32 apart.
///
/// # Safety
/// Tiles configured on this thread ([`Tiles::configure`]) on a CPU with AMX-INT8; the pointers cover
/// `16·MT` rows of `k_steps · 64` bytes, `NT` panels of `k_steps` KiB and `16·MT` rows of 16 i32 at `out[..NT]`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn int8_tile_block<const MT: usize, const NT: usize>(
    a: *const u8,
    lda: usize,
    b: *const i8,
    panel: usize,
    k_steps: usize,
    out: [*mut i32; 2],
) {
    zero_block::<MT, NT>();
    let b_stride = 64usize; // one group of 4 k for 16 channels
    for step in 0..k_steps {
        let a0 = a.add(step * INT8_STEP_K);
        let b0 = b.add(step * TILE_ROWS * b_stride);
        block_step!(
            "tdpbusd",
            MT,
            NT,
            (a0, a0.add(TILE_ROWS * lda), lda),
            (b0, b0.add(panel), b_stride)
        );
    }
    let below = TILE_ROWS * TILE_COLS; // the second row tile, 16 rows of 16 i32 on
    let at = [
        out[0],
        out[1],
        out[0].wrapping_add(below),
        out[1].wrapping_add(below),
    ];
    store_block::<MT, NT, i32>(at, TILE_COLS * 4);
}

/// How many k steps ahead [`tile_block`] asks for its A tiles. A streams from L2 while the weight panel stays
/// closer; the hardware's next-line prefetch does not run far enough ahead for 1 KiB tile loads.
pub(super) const PREFETCH_STEPS: usize = 4;

/// Asks for the 16 cache lines of a tile to be brought into L1.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(super) unsafe fn prefetch_tile(tile: *const u16) {
    use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
    for line in 0..TILE_ROWS {
        _mm_prefetch::<_MM_HINT_T0>(tile.add(line * TILE_K).cast());
    }
}

/// The unit a thread multiplies bf16 blocks on, for as long as it lives: AMX tiles configured on this thread
/// (released on drop), or the AVX-512 BF16 dot products.
#[cfg(target_arch = "x86_64")]
pub(super) enum BlockUnit {
    /// Held for its `Drop`, which releases the tiles.
    Tiles(#[allow(dead_code)] Tiles),
    DotProducts,
}

#[cfg(target_arch = "x86_64")]
impl BlockUnit {
    /// The process's [`bf16_unit`], made ready on this thread.
    ///
    /// # Safety
    /// The bf16 backend was checked to run here ([`crate::cpu::detect::available`]).
    pub(super) unsafe fn start() -> Self {
        match bf16_unit() {
            Ok(Bf16Unit::AmxTiles) => BlockUnit::Tiles(Tiles::configure()),
            Ok(Bf16Unit::Avx512Bf16) => BlockUnit::DotProducts,
            Err(reason) => {
                unreachable!("bf16 operands exist only where the bf16 GEMMs run: {reason}")
            }
        }
    }

    /// `acc = A·B` for an `mt` × `nt` block (1 or 2 tiles each way), as [`tile_block`] lays it out.
    ///
    /// # Safety
    /// As for [`tile_block`].
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn block_product(
        &self,
        mt: usize,
        nt: usize,
        a: *const u16,
        b: *const u16,
        panel: usize,
        k_tiles: usize,
        acc: *mut f32,
        acc_ld: usize,
    ) {
        match (self, mt, nt) {
            (BlockUnit::Tiles(_), 2, 2) => tile_block::<2, 2>(a, b, panel, k_tiles, acc, acc_ld),
            (BlockUnit::Tiles(_), 2, _) => tile_block::<2, 1>(a, b, panel, k_tiles, acc, acc_ld),
            (BlockUnit::Tiles(_), _, 2) => tile_block::<1, 2>(a, b, panel, k_tiles, acc, acc_ld),
            (BlockUnit::Tiles(_), _, _) => tile_block::<1, 1>(a, b, panel, k_tiles, acc, acc_ld),
            (BlockUnit::DotProducts, _, 2) => dot_block::<2>(mt, a, b, panel, k_tiles, acc, acc_ld),
            (BlockUnit::DotProducts, _, _) => dot_block::<1>(mt, a, b, panel, k_tiles, acc, acc_ld),
        }
    }
}

/// Rows of the output one pass of [`dot_block`] keeps in registers: 8 rows × 2 column vectors are 16
/// accumulators, which leaves registers for the two B rows and the broadcast A pair, and enough independent
/// sums to cover the dot product's latency at two a cycle.
#[cfg(target_arch = "x86_64")]
const DOT_ROWS: usize = 8;

/// [`tile_block`] on the AVX-512 BF16 dot products, for `mt` row tiles and `NT` column tiles: the same
/// operands and the same output. A B tile row is one k-pair for 16 columns, which is what `vdpbf16ps` takes:
/// each (row, k-pair) of A is broadcast and multiplied into one accumulator per 16 columns.
///
/// # Safety
/// The CPU has AVX512_BF16; the pointers cover what they address.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn dot_block<const NT: usize>(
    mt: usize,
    a: *const u16,
    b: *const u16,
    panel: usize,
    k_tiles: usize,
    acc: *mut f32,
    acc_ld: usize,
) {
    use std::arch::x86_64::*;
    let pairs = TILE_K / 2;
    for tile in 0..mt {
        for group in 0..TILE_ROWS / DOT_ROWS {
            let a_rows = a.add(tile * panel + group * DOT_ROWS * TILE_K);
            let mut sums = [[_mm512_setzero_ps(); NT]; DOT_ROWS];
            for step in 0..k_tiles {
                let a_step = a_rows.add(step * TILE_LEN);
                let b_step = b.add(step * TILE_LEN);
                for pair in 0..pairs {
                    let b_rows: [__m512bh; NT] = std::array::from_fn(|c| {
                        let row = b_step.add(c * panel + pair * 2 * TILE_COLS);
                        std::mem::transmute::<__m512i, __m512bh>(_mm512_loadu_si512(row.cast()))
                    });
                    for (r, sums) in sums.iter_mut().enumerate() {
                        let a_pair = a_step
                            .add(r * TILE_K + 2 * pair)
                            .cast::<i32>()
                            .read_unaligned();
                        let a_pair =
                            std::mem::transmute::<__m512i, __m512bh>(_mm512_set1_epi32(a_pair));
                        for (sum, &b_row) in sums.iter_mut().zip(&b_rows) {
                            *sum = _mm512_dpbf16_ps(*sum, a_pair, b_row);
                        }
                    }
                }
            }
            for (r, sums) in sums.iter().enumerate() {
                let row = acc.add((tile * TILE_ROWS + group * DOT_ROWS + r) * acc_ld);
                for (c, &sum) in sums.iter().enumerate() {
                    _mm512_storeu_ps(row.add(c * TILE_COLS), sum);
                }
            }
        }
    }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;
    use crate::cpu::bf16::{bf16_bits, bf16_to_f32};
    use crate::cpu::detect;

    /// An `mt` × `nt` block over `k_tiles` steps of operands laid out as the packers write them, with the
    /// exact sum of each output in f64.
    struct Operands {
        a: Vec<u16>,
        b: Vec<u16>,
        panel: usize,
        k_tiles: usize,
        exact: Vec<f64>,
        magnitude: Vec<f64>,
    }

    fn operands(k_tiles: usize, seed: u64) -> Operands {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let panel = k_tiles * TILE_LEN;
        let k = k_tiles * TILE_K;
        let mut value = || bf16_bits(rng.random_range(-2f32..2.0));
        // Two row panels of A and two column panels of B, each `k_tiles` tiles.
        let a: Vec<u16> = (0..2 * panel).map(|_| value()).collect();
        let b: Vec<u16> = (0..2 * panel).map(|_| value()).collect();
        let a_at = |i: usize, p: usize| {
            bf16_to_f32(
                a[(i / TILE_ROWS) * panel
                    + (p / TILE_K) * TILE_LEN
                    + (i % TILE_ROWS) * TILE_K
                    + p % TILE_K],
            ) as f64
        };
        let b_at = |p: usize, j: usize| {
            let pair = (p % TILE_K) / 2;
            bf16_to_f32(
                b[(j / TILE_COLS) * panel
                    + (p / TILE_K) * TILE_LEN
                    + pair * 2 * TILE_COLS
                    + (j % TILE_COLS) * 2
                    + p % 2],
            ) as f64
        };
        let (mut exact, mut magnitude) = (vec![0.0; 32 * 32], vec![0.0; 32 * 32]);
        for i in 0..32 {
            for j in 0..32 {
                for p in 0..k {
                    exact[i * 32 + j] += a_at(i, p) * b_at(p, j);
                    magnitude[i * 32 + j] += (a_at(i, p) * b_at(p, j)).abs();
                }
            }
        }
        Operands {
            a,
            b,
            panel,
            k_tiles,
            exact,
            magnitude,
        }
    }

    /// The block of `unit` for every block shape, against the exact sums: within f32 accumulation over the
    /// products (each exact in f32: bf16 × bf16 fits), and nothing written outside the block's tiles.
    fn check_unit(unit: &BlockUnit, what: &str) {
        for (k_tiles, seed) in [(1, 1), (3, 2), (24, 3)] {
            let ops = operands(k_tiles, seed);
            let k = (k_tiles * TILE_K) as f64;
            for (mt, nt) in [(1, 1), (1, 2), (2, 1), (2, 2)] {
                let acc_ld = 40;
                let mut acc = vec![f32::NAN; 32 * acc_ld];
                // SAFETY: the unit is started on this thread; the operands hold two panels of `k_tiles` tiles
                // each and `acc` holds 32 rows of `acc_ld` values.
                unsafe {
                    unit.block_product(
                        mt,
                        nt,
                        ops.a.as_ptr(),
                        ops.b.as_ptr(),
                        ops.panel,
                        ops.k_tiles,
                        acc.as_mut_ptr(),
                        acc_ld,
                    )
                };
                for i in 0..32 {
                    for j in 0..acc_ld {
                        let got = acc[i * acc_ld + j];
                        if i >= mt * TILE_ROWS || j >= nt * TILE_COLS {
                            assert!(
                                got.is_nan(),
                                "{what} {mt}×{nt}: wrote ({i}, {j}) outside the block"
                            );
                            continue;
                        }
                        let (exact, magnitude) = (ops.exact[i * 32 + j], ops.magnitude[i * 32 + j]);
                        let bound = 2.0 * k * f32::EPSILON as f64 * magnitude + 1e-30;
                        assert!(
                            (got as f64 - exact).abs() <= bound,
                            "{what} {mt}×{nt}, k = {k}: ({i}, {j}) = {got}, exact {exact}, bound {bound:e}"
                        );
                    }
                }
            }
        }
    }

    /// The AVX-512 BF16 dot products on any CPU that has them (AMX machines included, whatever this
    /// process's unit), and the AMX tiles where they run.
    #[test]
    fn both_block_units_give_the_exact_sums_of_the_bf16_products() {
        if detect::cpu_has_avx512_bf16() {
            check_unit(&BlockUnit::DotProducts, "avx512-bf16");
        } else {
            println!("avx512-bf16 block: skipped, the CPU has no AVX512_BF16");
        }
        if detect::amx_available() {
            // SAFETY: the tile permission is held.
            let tiles = BlockUnit::Tiles(unsafe { Tiles::configure() });
            check_unit(&tiles, "amx");
        } else {
            println!(
                "amx block: skipped, {}",
                detect::amx_unavailable_reason().unwrap_or("unknown")
            );
        }
    }
}
