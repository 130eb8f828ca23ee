//! What every part of the packed GEMM shares: the tile geometry, the error type, and the checks that an
//! operand covers what it claims (each entry point checks before it touches a tile).

use crate::cpu::detect::{unavailable_reason, Backend};

/// Rows of an A or C tile.
pub(super) const TILE_ROWS: usize = 16;
/// bf16 values in a tile row (64 bytes): the K of one `tdpbf16ps` step.
pub(super) const TILE_K: usize = 32;
/// Columns of a C tile (16 f32 = 64 bytes).
pub(super) const TILE_COLS: usize = 16;
/// bf16 values in one A or B tile.
pub(super) const TILE_LEN: usize = TILE_ROWS * TILE_K;
/// Side of the output block one pass computes: 2 × 2 accumulator tiles (the other four tile registers hold
/// two A and two B tiles), which gives each loaded tile two uses.
pub(super) const BLOCK: usize = 32;

#[derive(Debug, thiserror::Error)]
pub enum AmxError {
    #[error("the bf16 backend (AMX or AVX-512 BF16) was asked for, but it cannot run here: {0}")]
    Unavailable(&'static str),
    #[error("{0}")]
    Shape(String),
}

pub(super) type Result<T> = std::result::Result<T, AmxError>;

pub(super) fn shape_error(msg: String) -> AmxError {
    AmxError::Shape(msg)
}

impl Backend {
    /// Refuses the bf16 backend where it cannot run (every bf16 entry point checks before it multiplies).
    pub(crate) fn check(self) -> Result<()> {
        match (self, unavailable_reason()) {
            (Backend::Bf16, Some(reason)) => Err(AmxError::Unavailable(reason)),
            _ => Ok(()),
        }
    }
}

/// `m` × `k` values at stride `ld` fit in `len`.
pub(super) fn check_matrix(what: &str, len: usize, m: usize, k: usize, ld: usize) -> Result<()> {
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
