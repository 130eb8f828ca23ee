//! bf16 GEMM on Intel AMX tiles for the linear layers: `C = epilogue(A·Wᵀ)`, with W (N × K, `out × in`, as a
//! linear layer stores it) converted to bf16 and packed once into the tile layout, and A (M × K) converted to
//! bf16 as it is packed. Products accumulate in f32 tiles; the epilogue (bias, GELU, residual add) runs in f32
//! on each 32 × 32 output block while it is still in L1.
//!
//! Callers resolve a [`Backend`] once ([`Backend::resolve`]) and pack their weights with it. Where AMX is
//! absent, or not wanted, the same types run today's fp32 path (the `gemm` crate through `cpu::gemm`), so
//! a model never branches on the CPU and the fallback can be forced in tests by passing [`Backend::Fp32`].
//!
//! Layouts (bf16 as raw `u16` bits):
//! * A, [`PackedA`]: `[M/16][K/32][16 rows][32 k]`, one contiguous 1 KiB tile per (row block, k step);
//! * W, [`PackedB`]: `[N/16][K/32][16 k-pairs][16 n][2]`, the "VNNI" form `tdpbf16ps` reads as its B operand;
//! * both zero-padded to whole tiles, so any M, N and K work; padded rows and columns are never written out.

use std::cell::RefCell;
use std::ops::Range;
use std::sync::OnceLock;

use rayon::prelude::*;

use crate::cpu::gemm::{gemm as sgemm, Mat, MatMut, Store, Threads};
use crate::cpu::simd;

// The packers and kernels of bf16 training (transposed operands, attention's backward), in their own file.
mod train;
pub use train::{attention_backward, attention_train};

/// Rows of an A or C tile.
const TILE_ROWS: usize = 16;
/// bf16 values in a tile row (64 bytes): the K of one `tdpbf16ps` step.
const TILE_K: usize = 32;
/// Columns of a C tile (16 f32 = 64 bytes).
const TILE_COLS: usize = 16;
/// bf16 values in one A or B tile.
const TILE_LEN: usize = TILE_ROWS * TILE_K;
/// Side of the output block one pass computes: 2 × 2 accumulator tiles (the other four tile registers hold
/// two A and two B tiles), which gives each loaded tile two uses.
const BLOCK: usize = 32;
/// Below this many multiply-adds (about 30 µs on one core at 600 GFLOP/s) waking the thread pool costs more
/// than it saves. An estimate, not tuned by measurement: no shape of the paper's model falls near it.
const PARALLEL_MIN_MACS: usize = 1 << 23;
/// Parts of a parallel product per thread.
const TASKS_PER_THREAD: usize = 4;

#[derive(Debug, thiserror::Error)]
pub enum AmxError {
    #[error("the AMX bf16 backend was asked for, but it cannot run here: {0}")]
    Unavailable(&'static str),
    #[error("{0}")]
    Shape(String),
}

type Result<T> = std::result::Result<T, AmxError>;

fn shape_error(msg: String) -> AmxError {
    AmxError::Shape(msg)
}

// ---------------------------------------------------------------------------------------------------------
// Detection

static DETECTED: OnceLock<std::result::Result<(), String>> = OnceLock::new();

fn detect() -> &'static std::result::Result<(), String> {
    DETECTED.get_or_init(probe)
}

/// Set (to anything but `0`), AMX counts as unavailable in this process: `auto` takes fp32 and `bf16` is
/// refused, as on a CPU without AMX (to run the fallback on one with it, or to rule bf16 out).
pub const DISABLE_ENV: &str = "DCPT_NO_AMX";

/// Whether this process can run AMX bf16 tiles: the CPU has AMX-TILE and AMX-BF16, Linux granted the tile
/// state and [`DISABLE_ENV`] is not set. Probed once per process; the first call asks the kernel for the
/// permission.
pub fn available() -> bool {
    detect().is_ok()
}

/// Why [`available`] is false (`None` where AMX runs).
pub fn unavailable_reason() -> Option<&'static str> {
    detect().as_ref().err().map(String::as_str)
}

fn probe() -> std::result::Result<(), String> {
    if std::env::var_os(DISABLE_ENV).is_some_and(|v| v != "0") {
        return Err(format!("{DISABLE_ENV} is set"));
    }
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    {
        use std::arch::x86_64::{__cpuid, __cpuid_count};
        // `cpuid` is a safe function in current Rust and an unsafe one in older releases.
        #[allow(unused_unsafe)]
        let max_leaf = unsafe { __cpuid(0) }.eax;
        if max_leaf < 7 {
            return Err(format!(
                "the CPU has no CPUID leaf 7 (highest leaf {max_leaf}), so no AMX"
            ));
        }
        #[allow(unused_unsafe)]
        let edx = unsafe { __cpuid_count(7, 0) }.edx;
        if edx & (1 << 24) == 0 {
            return Err("the CPU has no AMX-TILE (CPUID.(EAX=7,ECX=0):EDX bit 24)".into());
        }
        if edx & (1 << 22) == 0 {
            return Err("the CPU has no AMX-BF16 (CPUID.(EAX=7,ECX=0):EDX bit 22)".into());
        }
        // Linux hands out the 8 KiB tile-data state only on request, once per process; without it the first
        // tile instruction dies with SIGILL.
        const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
        const XFEATURE_XTILEDATA: libc::c_long = 18;
        // SAFETY: arch_prctl with these arguments only changes this process's permitted XSAVE features.
        let rc = unsafe {
            libc::syscall(
                libc::SYS_arch_prctl,
                ARCH_REQ_XCOMP_PERM,
                XFEATURE_XTILEDATA,
            )
        };
        if rc != 0 {
            return Err(format!(
                "Linux refused the AMX tile state (arch_prctl(ARCH_REQ_XCOMP_PERM, XTILEDATA): {})",
                std::io::Error::last_os_error()
            ));
        }
        Ok(())
    }
    #[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
    Err("AMX tiles are only used on x86-64 Linux".into())
}

/// Which engine runs the GEMMs. Resolve it once and pack weights and activations with it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// bf16 inputs, f32 accumulation, on AMX tiles.
    AmxBf16,
    /// f32 throughout, on AVX-512/AVX2 through the `gemm` crate (today's path).
    Fp32,
}

impl Backend {
    /// AMX bf16 where it is wanted and this process can run it, fp32 otherwise.
    pub fn resolve(prefer_amx: bool) -> Self {
        if prefer_amx && available() {
            Backend::AmxBf16
        } else {
            Backend::Fp32
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Backend::AmxBf16 => "amx-bf16",
            Backend::Fp32 => "fp32",
        }
    }

    fn check(self) -> Result<()> {
        match (self, unavailable_reason()) {
            (Backend::AmxBf16, Some(reason)) => Err(AmxError::Unavailable(reason)),
            _ => Ok(()),
        }
    }
}

// ---------------------------------------------------------------------------------------------------------
// f32 → bf16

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

/// Whether the AVX-512 BF16 converter (with the byte/word and 256-bit forms its masked tails use) is there.
#[cfg(target_arch = "x86_64")]
fn has_avx512_bf16() -> bool {
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| {
        std::arch::is_x86_feature_detected!("avx512bf16")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vl")
    })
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

fn to_bf16_scalar(src: &[f32], dst: &mut [u16]) {
    dst.iter_mut()
        .zip(src)
        .for_each(|(d, &s)| *d = bf16_bits(s));
}

/// Lanes `0..len` set (`len` ≤ 16).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn lane_mask(len: usize) -> u16 {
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
fn interleave_bf16(r0: &[f32], r1: &[f32], dst: &mut [u16]) {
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

// ---------------------------------------------------------------------------------------------------------
// Tiles

/// Palette 1 with all eight tiles at 16 rows × 64 bytes.
#[repr(C, align(64))]
struct TileConfig([u8; 64]);

const fn tile_config() -> TileConfig {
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

static TILE_CONFIG: TileConfig = tile_config();

/// The tile configuration loaded on this thread for as long as the guard lives. Tile state is per thread:
/// every thread that runs tile instructions (rayon workers included) takes one, and dropping it releases the
/// tiles so that the thread stops carrying 8 KiB of extra XSAVE state.
struct Tiles(std::marker::PhantomData<*const ()>);

impl Tiles {
    /// # Safety
    /// [`available`] must have returned true (the process holds the tile permission).
    #[cfg(target_arch = "x86_64")]
    unsafe fn configure() -> Self {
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

/// One output block of `MT` × `NT` accumulator tiles (up to 32 × 32): `acc = A·B` over `k_tiles` steps of 32.
/// `a` and `b` point at the first tile of the block's first row and column panels; the second row (column)
/// panel starts `panel` elements later; within a panel the k steps are consecutive tiles. `acc` is a 32 × 32
/// f32 block with rows `acc_ld` floats apart.
///
/// # Safety
/// Tiles configured on this thread; the pointers cover what they address.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn tile_block<const MT: usize, const NT: usize>(
    a: *const u16,
    b: *const u16,
    panel: usize,
    k_tiles: usize,
    acc: *mut f32,
    acc_ld: usize,
) {
    use std::arch::asm;
    // tmm0..3: accumulators (row block, column block) = (0,0) (0,1) (1,0) (1,1); tmm4, 5: A; tmm6, 7: B.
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
        asm!("tileloadd tmm4, [{p} + {s}]", p = in(reg) a0, s = in(reg) stride, options(nostack, readonly));
        asm!("tileloadd tmm6, [{p} + {s}]", p = in(reg) b0, s = in(reg) stride, options(nostack, readonly));
        asm!("tdpbf16ps tmm0, tmm4, tmm6", options(nostack, nomem));
        if NT == 2 {
            let b1 = b0.add(panel);
            asm!("tileloadd tmm7, [{p} + {s}]", p = in(reg) b1, s = in(reg) stride, options(nostack, readonly));
            asm!("tdpbf16ps tmm1, tmm4, tmm7", options(nostack, nomem));
        }
        if MT == 2 {
            let a1 = a0.add(panel);
            asm!("tileloadd tmm5, [{p} + {s}]", p = in(reg) a1, s = in(reg) stride, options(nostack, readonly));
            asm!("tdpbf16ps tmm2, tmm5, tmm6", options(nostack, nomem));
            if NT == 2 {
                asm!("tdpbf16ps tmm3, tmm5, tmm7", options(nostack, nomem));
            }
        }
    }
    let ld = acc_ld * 4;
    asm!("tilestored [{p} + {s}], tmm0", p = in(reg) acc, s = in(reg) ld, options(nostack));
    if NT == 2 {
        let p = acc.add(TILE_COLS);
        asm!("tilestored [{p} + {s}], tmm1", p = in(reg) p, s = in(reg) ld, options(nostack));
    }
    if MT == 2 {
        let p = acc.add(TILE_ROWS * acc_ld);
        asm!("tilestored [{p} + {s}], tmm2", p = in(reg) p, s = in(reg) ld, options(nostack));
    }
    if MT == 2 && NT == 2 {
        let p = acc.add(TILE_ROWS * acc_ld + TILE_COLS);
        asm!("tilestored [{p} + {s}], tmm3", p = in(reg) p, s = in(reg) ld, options(nostack));
    }
}

/// How many k steps ahead [`tile_block`] asks for its A tiles. A streams from L2 while the weight panel stays
/// closer; the hardware's next-line prefetch does not run far enough ahead for 1 KiB tile loads.
const PREFETCH_STEPS: usize = 4;

/// Asks for the 16 cache lines of a tile to be brought into L1.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn prefetch_tile(tile: *const u16) {
    use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
    for line in 0..TILE_ROWS {
        _mm_prefetch::<_MM_HINT_T0>(tile.add(line * TILE_K).cast());
    }
}

/// [`tile_block`] for an `mt` × `nt` block (1 or 2 tiles each way).
///
/// # Safety
/// As for [`tile_block`].
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn block_product(
    mt: usize,
    nt: usize,
    a: *const u16,
    b: *const u16,
    panel: usize,
    k_tiles: usize,
    acc: *mut f32,
    acc_ld: usize,
) {
    match (mt, nt) {
        (2, 2) => tile_block::<2, 2>(a, b, panel, k_tiles, acc, acc_ld),
        (2, _) => tile_block::<2, 1>(a, b, panel, k_tiles, acc, acc_ld),
        (_, 2) => tile_block::<1, 2>(a, b, panel, k_tiles, acc, acc_ld),
        _ => tile_block::<1, 1>(a, b, panel, k_tiles, acc, acc_ld),
    }
}

// ---------------------------------------------------------------------------------------------------------
// Packed operands

/// Column tile `nt` (outputs 16·nt..) of a B operand in VNNI form, `panel[kt][p][j][t] = W[16·nt + j][32·kt +
/// 2p + t]`, for W (n × k) given by rows (`row(j)`: the k inputs of output j, as a linear layer stores its
/// weight); zero beyond n and k.
fn pack_vnni_rows<'a>(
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
fn pack_vnni_columns<'a>(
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
    n: usize,
    k: usize,
    weights: Weights,
}

enum Weights {
    /// `[N/16][K/32][16 k-pairs][16 n][2]` bf16 bits, zero beyond N and K.
    Tiles(Vec<u16>),
    /// Wᵀ (K × N) row-major: the fp32 GEMM reads its right-hand side fastest by rows (see
    /// `fused::LinearWeight::Transposed`).
    Fp32(Vec<f32>),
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
            Backend::AmxBf16 => {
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
            Backend::Fp32 => {
                let mut wt = vec![0f32; n * k];
                for (j, row) in weight.chunks_exact(k.max(1)).enumerate().take(n) {
                    for (p, &v) in row.iter().enumerate() {
                        wt[p * n + j] = v;
                    }
                }
                Weights::Fp32(wt)
            }
        };
        Ok(Self { n, k, weights })
    }

    pub fn backend(&self) -> Backend {
        match self.weights {
            Weights::Tiles(_) => Backend::AmxBf16,
            Weights::Fp32(_) => Backend::Fp32,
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
    m: usize,
    k: usize,
    rows: Rows,
}

enum Rows {
    /// `[M/16][K/32][16][32]` bf16 bits: each 16-row block is one contiguous panel of K/32 tiles.
    Tiles(Vec<u16>),
    /// M × K row-major.
    Fp32(Vec<f32>),
}

/// Row `r` (0..16) of a 16-row panel (`⌈K/32⌉` tiles) ← bf16(`row`), zero beyond `row.len()`.
fn write_panel_row(panel: &mut [u16], r: usize, row: &[f32]) {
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
unsafe fn write_panel_row_avx512(panel: &mut [u16], r: usize, row: &[f32]) {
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

fn zero_panel_row(panel: &mut [u16], r: usize) {
    for tile in panel.chunks_exact_mut(TILE_LEN) {
        tile[r * TILE_K..][..TILE_K].fill(0);
    }
}

impl PackedA {
    /// M × K zeros for `backend`.
    pub fn new(backend: Backend, m: usize, k: usize) -> Result<Self> {
        backend.check()?;
        let rows = match backend {
            Backend::AmxBf16 => {
                Rows::Tiles(vec![
                    0;
                    m.div_ceil(TILE_ROWS) * k.div_ceil(TILE_K) * TILE_LEN
                ])
            }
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

    /// An empty AMX operand, for scratch buffers (only made where AMX weights exist).
    fn empty_tiles() -> Self {
        Self {
            m: 0,
            k: 0,
            rows: Rows::Tiles(Vec::new()),
        }
    }

    pub fn backend(&self) -> Backend {
        match self.rows {
            Rows::Tiles(_) => Backend::AmxBf16,
            Rows::Fp32(_) => Backend::Fp32,
        }
    }

    pub fn m(&self) -> usize {
        self.m
    }

    pub fn k(&self) -> usize {
        self.k
    }

    fn panel_len(&self) -> usize {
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

    fn check_row(&self, i: usize, len: usize) -> Result<()> {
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
    first: usize,
    rows: usize,
    k: usize,
    data: BlockData<'a>,
}

enum BlockData<'a> {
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

// ---------------------------------------------------------------------------------------------------------
// GEMM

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
    fn check(&self, m: usize, n: usize) -> Result<()> {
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
    fn apply(&self, acc: &mut [f32], m0: usize, n0: usize, rows: usize, cols: usize) {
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

/// `m` × `k` values at stride `ld` fit in `len`.
fn check_matrix(what: &str, len: usize, m: usize, k: usize, ld: usize) -> Result<()> {
    if m == 0 {
        return Ok(());
    }
    if ld < k || len < (m - 1) * ld + k {
        return Err(shape_error(format!(
            "{what}: {len} values with row stride {ld} cannot hold {m} × {k} (need stride ≥ {k} and ≥ {} \
             values)",
            (m - 1) * ld.max(k) + k
        )));
    }
    Ok(())
}

fn check_operands(m: usize, k: usize, b: &PackedB) -> Result<()> {
    if k != b.k {
        return Err(shape_error(format!(
            "gemm: A is {m} × {k} but the weight is {} × {} (out × in)",
            b.n, b.k
        )));
    }
    Ok(())
}

fn check_backends(a: &PackedA, b: &PackedB) -> Result<()> {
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
        Weights::Tiles(_) => with_scratch(|packed| {
            packed.repack(m, b.k, a, lda)?;
            gemm_packed(packed, b, c, ldc, epilogue)
        }),
    }
}

/// [`gemm`] on an A that a producer has already packed (bf16 on AMX).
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
        (Rows::Tiles(rows), Weights::Tiles(tiles)) => {
            let sink = Sink::F32 {
                c: Shared(c.as_mut_ptr()),
                ldc,
            };
            amx_gemm(a.m, rows, b, tiles, sink, epilogue);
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
        (Rows::Tiles(rows), Weights::Tiles(tiles), Rows::Tiles(c)) => {
            let sink = Sink::Tiles {
                out: Shared(c.as_mut_ptr()),
                panel: out_panel,
            };
            amx_gemm(a.m, rows, b, tiles, sink, epilogue);
        }
        _ => unreachable!("backends checked above"),
    }
    Ok(())
}

fn with_scratch<T>(f: impl FnOnce(&mut PackedA) -> Result<T>) -> Result<T> {
    thread_local! {
        static SCRATCH: RefCell<Option<PackedA>> = const { RefCell::new(None) };
    }
    SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut slot) => f(slot.get_or_insert_with(PackedA::empty_tiles)),
        // Re-entered on this thread (a rayon task stolen while an outer GEMM waits): a fresh buffer.
        Err(_) => f(&mut PackedA::empty_tiles()),
    })
}

/// A raw pointer that rayon tasks may share; each task writes a disjoint region.
#[derive(Clone, Copy)]
struct Shared<T>(*mut T);
unsafe impl<T> Send for Shared<T> {}
unsafe impl<T> Sync for Shared<T> {}

impl<T> Shared<T> {
    /// Through a method so that closures capture the wrapper, not the bare pointer field.
    fn get(self) -> *mut T {
        self.0
    }
}

/// Where finished output blocks go.
#[derive(Clone, Copy)]
enum Sink {
    /// f32 rows at stride `ldc`.
    F32 { c: Shared<f32>, ldc: usize },
    /// The tiles of a [`PackedA`] whose K is this GEMM's N (`panel`: bf16 values per 16-row panel).
    Tiles { out: Shared<u16>, panel: usize },
}

impl Sink {
    /// Stores the `rows` × `cols` corner of the finished block at (`m0`, `n0`). For a packed output, the block's
    /// 32 columns are one k-tile of the output; its padding (columns ≥ N, rows ≥ M) is written as zeros.
    ///
    /// # Safety
    /// The destination covers the block, and no other thread writes it.
    unsafe fn store(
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
struct Block([f32; BLOCK * BLOCK]);

fn split(range: Range<usize>, parts: usize, part: usize) -> Range<usize> {
    let len = range.end - range.start;
    range.start + part * len / parts..range.start + (part + 1) * len / parts
}

#[cfg(not(target_arch = "x86_64"))]
fn amx_gemm(_: usize, _: &[u16], _: &PackedB, _: &[u16], _: Sink, _: Epilogue) {
    unreachable!("AMX operands are only packed on x86-64, where `available()` can hold")
}

/// The AMX GEMM over 32 × 32 output blocks: column blocks outermost so a 32-column weight panel stays in
/// cache while A streams past it.
#[cfg(target_arch = "x86_64")]
fn amx_gemm(m: usize, a: &[u16], b: &PackedB, b_tiles: &[u16], sink: Sink, epilogue: Epilogue) {
    let (n, k) = (b.n, b.k);
    let k_tiles = k.div_ceil(TILE_K);
    let panel = k_tiles * TILE_LEN;
    let (m_tiles, n_tiles) = (m.div_ceil(TILE_ROWS), n.div_ceil(TILE_COLS));
    let (m_blocks, n_blocks) = (m_tiles.div_ceil(2), n_tiles.div_ceil(2));
    let padded_rows = m_tiles * TILE_ROWS;
    let run = |n_range: Range<usize>, m_range: Range<usize>| {
        // SAFETY: a PackedB for AMX exists only where `available()` held.
        let _tiles = unsafe { Tiles::configure() };
        let mut acc = Block([0.0; BLOCK * BLOCK]);
        for nb in n_range {
            let nt = (n_tiles - 2 * nb).min(2);
            let b_ptr = b_tiles[2 * nb * panel..].as_ptr();
            let (n0, cols) = (nb * BLOCK, (n - nb * BLOCK).min(BLOCK));
            for mb in m_range.clone() {
                let mt = (m_tiles - 2 * mb).min(2);
                let a_ptr = a[2 * mb * panel..].as_ptr();
                let acc_ptr = acc.0.as_mut_ptr();
                // SAFETY: tiles configured above; the panels hold `k_tiles` tiles for each of the `mt` (`nt`)
                // row (column) tiles the block reads.
                unsafe { block_product(mt, nt, a_ptr, b_ptr, panel, k_tiles, acc_ptr, BLOCK) };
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

/// Today's fp32 path for the same operation: C pre-filled with bias (and residual), the `gemm` crate
/// accumulating into it, GELU as a pass over the rows.
#[allow(clippy::too_many_arguments)]
fn fp32_gemm(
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
fn c_rows(m: usize, n: usize, ldc: usize) -> impl Iterator<Item = Range<usize>> {
    (0..m).map(move |i| i * ldc..i * ldc + n)
}

// ---------------------------------------------------------------------------------------------------------
// Attention

/// Multi-head self-attention core on AMX tiles: for each batch item and head, `softmax(scale·q·kᵀ)·v`, with
/// q, k and v read strided out of the output of the `qkv` projection (`[batch·tokens, 3·heads·head_dim]`, each
/// token laid out as (3, heads, head_dim)) and the heads written side by side into `out`
/// (`[batch·tokens, heads·head_dim]`). q, k, the probabilities and v are bf16; scores, softmax and
/// accumulation are f32. Heads run in parallel, each on one thread. AMX only: the fp32 path is
/// `fused::attention`.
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
    Backend::AmxBf16.check()?;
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
    let out = Shared(out.as_mut_ptr());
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
struct HeadScratch {
    /// q as the A operand of q·kᵀ: `[tokens/16][head_dim/32]` tiles.
    q: Vec<u16>,
    /// k as its B operand (keys are the output columns): `[tokens/16][head_dim/32]` tiles.
    k: Vec<u16>,
    /// v as the B operand of p·v (keys along K): `[head_dim/16][tokens/32]` tiles.
    v: Vec<u16>,
    /// Scores of 32 queries × all keys (rows `score_ld` apart).
    scores: Vec<f32>,
    score_ld: usize,
    /// Probabilities of 32 queries as the A operand of p·v: `[2][tokens/32]` tiles.
    p: Vec<u16>,
}

impl HeadScratch {
    fn new(tokens: usize, head_dim: usize) -> Self {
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
unsafe fn attention_head(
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
    let _tiles = Tiles::configure();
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
            block_product(mt, nt, q, k, dim_panel, dim_steps, dst, ldsc);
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
            block_product(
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
unsafe fn attention_head(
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
