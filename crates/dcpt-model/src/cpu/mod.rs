//! The slice-level CPU routines every fused operation is built from, each written once: the GEMM with its
//! operand layouts ([`gemm`]), the AMX bf16 GEMM and attention backend ([`amx`]), im2col and its adjoint
//! ([`conv`]), position-major convolutions on the AMX backend ([`nhwc`]), and vectorised element-wise maths ([`simd`]). Nothing here knows about candle tensors; [`crate::fused`] wraps these routines into candle ops.

pub mod amx;
pub mod conv;
pub mod gemm;
pub mod nhwc;
pub mod simd;

/// Threads the multi-threaded routines split their work over (rayon's pool, as candle sizes it).
pub fn threads() -> usize {
    candle_core::utils::get_num_threads().max(1)
}

/// A raw pointer that rayon tasks may share, for outputs that tasks write in disjoint, interleaved parts (the
/// heads of an attention write alternating column blocks of one row-major buffer).
#[derive(Clone, Copy)]
pub(crate) struct SendPtr(pub(crate) *mut f32);
// SAFETY: users guarantee that concurrent tasks write disjoint elements.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    /// Through a method so that closures capture the wrapper, not the bare pointer field.
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}

/// The transpose of a row-major (rows, cols) matrix, row-major (cols, rows), copied in 32 × 32 tiles so that
/// both sides stay in cache.
pub fn transpose(src: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    assert_eq!(
        src.len(),
        rows * cols,
        "transpose: {rows}×{cols} from {} values",
        src.len()
    );
    let mut out = vec![0f32; rows * cols];
    const TILE: usize = 32;
    for i0 in (0..rows).step_by(TILE) {
        for j0 in (0..cols).step_by(TILE) {
            for i in i0..(i0 + TILE).min(rows) {
                let row = &src[i * cols..(i + 1) * cols];
                for j in j0..(j0 + TILE).min(cols) {
                    out[j * rows + i] = row[j];
                }
            }
        }
    }
    out
}

/// Sums of the columns of a row-major (rows, n) matrix.
pub fn column_sums(g: &[f32], n: usize) -> Vec<f32> {
    let mut acc = vec![0f32; n];
    for row in g.chunks_exact(n) {
        acc.iter_mut().zip(row).for_each(|(a, v)| *a += v);
    }
    acc
}

/// Adds per-thread partial sums into one vector.
pub fn sum_partials(partials: impl IntoIterator<Item = Vec<f32>>, len: usize) -> Vec<f32> {
    let mut acc = vec![0f32; len];
    for p in partials {
        acc.iter_mut().zip(&p).for_each(|(a, v)| *a += v);
    }
    acc
}

#[cfg(test)]
mod tests {
    #[test]
    fn transpose_matches_definition() {
        let (r, c) = (37, 45);
        let src: Vec<f32> = (0..r * c).map(|i| i as f32).collect();
        let t = super::transpose(&src, r, c);
        for i in 0..r {
            for j in 0..c {
                assert_eq!(t[j * r + i], src[i * c + j]);
            }
        }
    }
}
