//! bf16 GEMM on Intel AMX tiles for the linear layers: `C = epilogue(A·Wᵀ)`, with W (N × K, `out × in`, as a
//! linear layer stores it) converted to bf16 and packed once into the tile layout, and A (M × K) converted to
//! bf16 as it is packed. Products accumulate in f32 tiles; the epilogue (bias, GELU, residual add) runs in f32
//! on each 32 × 32 output block while it is still in L1.
//!
//! Callers get a [`Backend`] from the resolved choice ([`crate::Precision::backend`]) and pack their weights with it. Where AMX is
//! absent, or not wanted, the same types run today's fp32 path (the `gemm` crate through `cpu::gemm`), so
//! a model never branches on the CPU and the fallback can be forced in tests by passing [`Backend::Fp32`].
//!
//! Layouts (bf16 as raw `u16` bits):
//! * A, [`PackedA`]: `[M/16][K/32][16 rows][32 k]`, one contiguous 1 KiB tile per (row block, k step);
//! * W, [`PackedB`]: `[N/16][K/32][16 k-pairs][16 n][2]`, the "VNNI" form `tdpbf16ps` reads as its B operand;
//! * both zero-padded to whole tiles, so any M, N and K work; padded rows and columns are never written out.

use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
use crate::cpu::bf16::lane_mask;
use crate::cpu::bf16::{bf16_to_f32, interleave_bf16, to_bf16, to_bf16_scalar};
#[cfg(target_arch = "x86_64")]
use crate::cpu::detect::has_avx512_bf16;
use crate::cpu::detect::unavailable_reason;
pub use crate::cpu::detect::Backend;
use crate::cpu::simd;

// One file per concern: the tile registers and their micro-kernel, the operand layouts and packers, the
// GEMM driver with its epilogues, attention, and the transposed packers and kernels of bf16 training.
mod attention;
mod gemm;
mod pack;
mod tiles;
mod train;

pub use attention::attention;
pub use gemm::{gemm, gemm_packed, gemm_packed_into, Epilogue};
pub use pack::{PackedA, PackedB, RowBlock};
pub use train::{attention_backward, attention_train};
// The siblings share their crate-private items through this module.
use gemm::*;
use pack::*;
use tiles::*;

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

impl Backend {
    /// Refuses the AMX backend where it cannot run (every AMX entry point checks before touching a tile).
    pub(crate) fn check(self) -> Result<()> {
        match (self, unavailable_reason()) {
            (Backend::AmxBf16, Some(reason)) => Err(AmxError::Unavailable(reason)),
            _ => Ok(()),
        }
    }
}
