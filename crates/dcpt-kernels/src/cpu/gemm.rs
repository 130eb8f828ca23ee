//! The one GEMM entry point, `C = α·A·B (+ C)`, on typed matrix views: the operands' shapes and strides are
//! named and checked against their slices once, where the view is made, instead of travelling as positional
//! arguments. The engine is the `gemm` crate (the one candle links, with its AVX-512 kernels enabled) or, with
//! the `openblas` feature, the system OpenBLAS through `cblas_sgemm`.

use std::marker::PhantomData;

use super::detect::Isa;
use super::threads;

/// A read-only matrix in a slice: element (i, j) is `data[i·row_stride + j·col_stride]`.
#[derive(Debug, Clone, Copy)]
pub struct Mat<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

/// The slice length a strided view needs.
fn span(rows: usize, cols: usize, row_stride: usize, col_stride: usize) -> usize {
    if rows == 0 || cols == 0 {
        0
    } else {
        (rows - 1) * row_stride + (cols - 1) * col_stride + 1
    }
}

impl<'a> Mat<'a> {
    /// A contiguous row-major (rows, cols) matrix.
    pub fn row_major(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self::strided(data, rows, cols, cols, 1)
    }

    /// A matrix read with arbitrary strides (a transposed or interleaved view); panics when it does not fit.
    pub fn strided(
        data: &'a [f32],
        rows: usize,
        cols: usize,
        row_stride: usize,
        col_stride: usize,
    ) -> Self {
        assert!(
            span(rows, cols, row_stride, col_stride) <= data.len(),
            "gemm operand {rows}×{cols} with strides ({row_stride}, {col_stride}) exceeds its {} values",
            data.len()
        );
        Self {
            data,
            rows,
            cols,
            row_stride,
            col_stride,
        }
    }

    /// The transposed view (no copy).
    pub fn t(self) -> Self {
        Self {
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
            ..self
        }
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    pub fn cols(&self) -> usize {
        self.cols
    }
}

/// The output matrix, row-major with a row stride (columns contiguous).
#[derive(Debug)]
pub struct MatMut<'a> {
    ptr: *mut f32,
    rows: usize,
    cols: usize,
    row_stride: usize,
    _data: PhantomData<&'a mut [f32]>,
}

impl<'a> MatMut<'a> {
    pub fn row_major(data: &'a mut [f32], rows: usize, cols: usize) -> Self {
        Self::strided(data, rows, cols, cols)
    }

    /// A (rows, cols) block whose rows are `row_stride` apart in `data`.
    pub fn strided(data: &'a mut [f32], rows: usize, cols: usize, row_stride: usize) -> Self {
        assert!(
            span(rows, cols, row_stride, 1) <= data.len(),
            "gemm output {rows}×{cols} with row stride {row_stride} exceeds its {} values",
            data.len()
        );
        Self {
            ptr: data.as_mut_ptr(),
            rows,
            cols,
            row_stride,
            _data: PhantomData,
        }
    }

    /// A block of a buffer that other tasks write other (disjoint) blocks of at the same time.
    ///
    /// # Safety
    /// `ptr` must address `rows` rows of `cols` writable values `row_stride` apart, valid for `'a`, and no
    /// one else may read or write those elements while the view lives.
    pub unsafe fn from_raw(ptr: *mut f32, rows: usize, cols: usize, row_stride: usize) -> Self {
        Self {
            ptr,
            rows,
            cols,
            row_stride,
            _data: PhantomData,
        }
    }
}

/// Whether the product overwrites the output or adds to what is there (a bias or residual put in first).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Store {
    Overwrite,
    Accumulate,
}

/// Whether one GEMM may use every thread, or runs on the calling one (its caller parallelises around it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Threads {
    All,
    One,
}

/// `C = α·A·B`, or `C += α·A·B` with [`Store::Accumulate`].
pub fn gemm(c: MatMut, a: Mat, b: Mat, alpha: f32, store: Store, threads_: Threads) {
    assert!(
        a.rows == c.rows && b.cols == c.cols && a.cols == b.rows,
        "gemm: ({}×{})·({}×{}) into {}×{}",
        a.rows,
        a.cols,
        b.rows,
        b.cols,
        c.rows,
        c.cols
    );
    let (m, n, k) = (c.rows, c.cols, a.cols);
    if m == 0 || n == 0 {
        return;
    }
    let accumulate = store == Store::Accumulate;
    // Splitting a small product over threads costs more than it saves: on 2 cores the DCP block's convolutions
    // (m·n·k up to 19M) run 1.3-2× faster on one thread, the head's 75M product about 10% faster on two.
    let parallel = threads_ == Threads::All && m * n * k >= 1 << 25;
    #[cfg(feature = "openblas")]
    if parallel && blas::sgemm(&c, &a, &b, alpha, accumulate) {
        return;
    }
    let par = if parallel && threads() > 1 {
        gemm::Parallelism::Rayon(threads())
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the views were checked against their slices when made; C does not alias A or B (it is a
    // mutable borrow, or a raw block its maker vouched for).
    unsafe {
        // gemm's convention: dst = alpha·dst + beta·lhs·rhs.
        gemm::gemm(
            m,
            n,
            k,
            c.ptr,
            1,
            c.row_stride as isize,
            accumulate,
            a.data.as_ptr(),
            a.col_stride as isize,
            a.row_stride as isize,
            b.data.as_ptr(),
            b.col_stride as isize,
            b.row_stride as isize,
            if accumulate { 1.0 } else { 0.0 },
            alpha,
            false,
            false,
            false,
            par,
        );
    }
}

/// Which GEMM engine [`gemm()`] calls, and on x86 which of the `gemm` crate's kernels this CPU gets (the
/// crate is built with its AVX-512 kernels and picks them from the CPU itself: the `DCPT_CPU` cap does not
/// reach it).
pub fn backend() -> &'static str {
    if cfg!(feature = "openblas") {
        return "openblas (cblas_sgemm)";
    }
    // What the CPU has, not the capped tier: the crate does not see the cap.
    match super::detect::cpu_isa() {
        Isa::Avx512 | Isa::Amx => "gemm crate, AVX-512 kernels",
        Isa::Avx2 => "gemm crate, AVX2+FMA kernels",
        Isa::Portable => "gemm crate",
    }
}

#[cfg(feature = "openblas")]
mod blas {
    use std::os::raw::c_int;

    use super::{Mat, MatMut};

    const ROW_MAJOR: c_int = 101;
    const NO_TRANS: c_int = 111;
    const TRANS: c_int = 112;

    #[link(name = "openblas")]
    extern "C" {
        fn cblas_sgemm(
            order: c_int,
            trans_a: c_int,
            trans_b: c_int,
            m: c_int,
            n: c_int,
            k: c_int,
            alpha: f32,
            a: *const f32,
            lda: c_int,
            b: *const f32,
            ldb: c_int,
            beta: f32,
            c: *mut f32,
            ldc: c_int,
        );
    }

    /// A matrix with unit stride along one axis, as BLAS takes it.
    fn operand(m: &Mat) -> Option<(c_int, c_int)> {
        if m.col_stride == 1 && m.row_stride >= m.cols.max(1) {
            Some((NO_TRANS, m.row_stride as c_int))
        } else if m.row_stride == 1 && m.col_stride >= m.rows.max(1) {
            Some((TRANS, m.col_stride as c_int))
        } else {
            None
        }
    }

    /// Returns false (and does nothing) when a stride pattern is not expressible in BLAS.
    pub(super) fn sgemm(c: &MatMut, a: &Mat, b: &Mat, alpha: f32, accumulate: bool) -> bool {
        let (Some((ta, lda)), Some((tb, ldb))) = (operand(a), operand(b)) else {
            return false;
        };
        let beta = if accumulate { 1.0 } else { 0.0 };
        // SAFETY: the views were checked against their buffers when made.
        unsafe {
            cblas_sgemm(
                ROW_MAJOR,
                ta,
                tb,
                c.rows as c_int,
                c.cols as c_int,
                a.cols as c_int,
                alpha,
                a.data.as_ptr(),
                lda,
                b.data.as_ptr(),
                ldb,
                beta,
                c.ptr,
                c.row_stride.max(1) as c_int,
            );
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: &Mat, b: &Mat) -> Vec<f64> {
        let mut out = vec![0f64; a.rows * b.cols];
        for i in 0..a.rows {
            for j in 0..b.cols {
                for p in 0..a.cols {
                    out[i * b.cols + j] += a.data[i * a.row_stride + p * a.col_stride] as f64
                        * b.data[p * b.row_stride + j * b.col_stride] as f64;
                }
            }
        }
        out
    }

    #[test]
    fn strided_views_and_accumulation_match_the_definition() {
        let a_data: Vec<f32> = (0..7 * 5).map(|i| (i % 11) as f32 - 5.0).collect();
        let b_data: Vec<f32> = (0..5 * 9).map(|i| (i % 7) as f32 * 0.5).collect();
        let a = Mat::row_major(&a_data, 7, 5);
        // B given transposed in memory: (9, 5) row-major read as (5, 9).
        let b_t = Mat::row_major(&b_data, 9, 5).t();
        let expect = naive(&a, &b_t);
        let mut c = vec![1f32; 7 * 9];
        gemm(
            MatMut::row_major(&mut c, 7, 9),
            a,
            b_t,
            2.0,
            Store::Accumulate,
            Threads::All,
        );
        for (got, want) in c.iter().zip(&expect) {
            assert!((*got as f64 - (1.0 + 2.0 * want)).abs() < 1e-4);
        }
        let mut c = vec![f32::NAN; 7 * 9];
        gemm(
            MatMut::row_major(&mut c, 7, 9),
            a,
            b_t,
            1.0,
            Store::Overwrite,
            Threads::One,
        );
        for (got, want) in c.iter().zip(&expect) {
            assert!((*got as f64 - want).abs() < 1e-4);
        }
    }

    #[test]
    #[should_panic(expected = "exceeds")]
    fn a_view_larger_than_its_slice_is_refused() {
        let data = [0f32; 10];
        Mat::strided(&data, 3, 4, 4, 1);
    }
}
