//! bf16 GEMM for the linear layers: `C = epilogue(A·Wᵀ)`, with W (N × K, `out × in`, as a linear layer stores
//! it) converted to bf16 and packed once into the AMX tile layout, and A (M × K) converted to bf16 as it is
//! packed. Products accumulate in f32; the epilogue (bias, GELU, residual add) runs in f32 on each 32 × 32
//! output block while it is still in L1. Each block is multiplied on the process's bf16 unit (`tiles`): AMX
//! tiles where they run, else the AVX-512 BF16 dot products, which read the same layouts (a B tile row is the
//! (k, k+1) pairs of 16 columns that `vdpbf16ps` takes).
//!
//! Callers get a [`Backend`] from the resolved choice ([`crate::Precision::backend`]) and pack their weights with it. In f32
//! the same types run the fp32 path (on the AVX2 and AVX-512 tiers dcpt's own GEMM
//! on weights packed once into panels, [`panels`]; on the portable tier the `gemm` crate through `cpu::gemm`), so a model
//! never branches on the CPU and the fallback can be forced in tests by passing [`Backend::Fp32`].
//!
//! Layouts (bf16 as raw `u16` bits):
//! * A, [`PackedA`]: `[M/16][K/32][16 rows][32 k]`, one contiguous 1 KiB tile per (row block, k step);
//! * W, [`PackedB`]: `[N/16][K/32][16 k-pairs][16 n][2]`, the "VNNI" form `tdpbf16ps` reads as its B operand;
//! * both zero-padded to whole tiles, so any M, N and K work; padded rows and columns are never written out.

// One file per concern: the tile geometry and checks, the tile registers and their micro-kernel, the operand
// layouts and packers, the GEMM driver with its epilogues, the fp32 backend's panel GEMM, attention, and the
// transposed packers and kernels of bf16 training. This module only names them.
mod attention;
mod gemm;
mod layout;
pub(crate) mod pack;
pub mod panels;
mod tiles;
mod train;

pub use crate::cpu::detect::Backend;
pub use attention::attention;
pub use gemm::{gemm, gemm_packed, gemm_packed_into, Epilogue};
pub use layout::AmxError;
pub use pack::{PackedA, PackedB, RowBlock};
#[cfg(target_arch = "x86_64")]
pub(crate) use tiles::{int8_tile_block, Tiles};
pub use train::{attention_backward, attention_train};
