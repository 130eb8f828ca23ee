//! Inference kernels on contiguous f32 CPU buffers: GEMMs with fused epilogues (bias, GELU, PReLU), attention
//! read straight out of the `qkv` projection (no permute/contiguous copies), and im2col convolutions.
//!
//! They run only on the inference path — CPU, f32, and no tensor tracking a gradient ([`usable`]); training
//! keeps candle's differentiable ops. The GEMM is the `gemm` crate's (the one candle links, with its AVX-512
//! kernels enabled) or, with the `openblas` feature, the system OpenBLAS through `cblas_sgemm`.

use std::sync::atomic::{AtomicU8, Ordering};

use candle_core::{DType, Device, Layout, Result, Storage, Tensor};
use rayon::prelude::*;

const UNSET: u8 = 0;
const ON: u8 = 1;
const OFF: u8 = 2;
static ENABLED: AtomicU8 = AtomicU8::new(UNSET);

/// Turns the fast inference kernels on or off for the whole process (the default is on, or what the
/// environment variable `DCPT_FAST_KERNELS=0|1` says). Off means candle's own ops everywhere — the benchmark
/// uses this to time both side by side.
pub fn set_enabled(on: bool) {
    ENABLED.store(if on { ON } else { OFF }, Ordering::Relaxed);
}

pub fn enabled() -> bool {
    match ENABLED.load(Ordering::Relaxed) {
        ON => true,
        OFF => false,
        _ => {
            let on = std::env::var("DCPT_FAST_KERNELS").map_or(true, |v| v != "0");
            set_enabled(on);
            on
        }
    }
}

/// Runs candle's own element-wise ops on the calling thread (sets `CANDLE_NUM_THREADS=1` unless the user
/// set it). Candle splits every element-wise op over 64k elements across a pool whose threads spin-wait for
/// each other; with two cores shared with data-loader threads that wait dominated a training step (tiny config,
/// batch 32: 386 → 161 ms). GEMMs keep all `RAYON_NUM_THREADS` threads. Call it first thing in `main`, before
/// any other thread exists and before the first tensor op (the pool is sized once).
pub fn inline_candle_elementwise() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

/// Which GEMM the multi-threaded kernels call.
pub fn gemm_backend() -> &'static str {
    if cfg!(feature = "openblas") {
        "openblas (cblas_sgemm)"
    } else {
        "gemm crate (x86-v4)"
    }
}

/// Whether the fast kernels may replace candle's ops for these tensors.
pub fn usable(ts: &[&Tensor]) -> bool {
    enabled()
        && ts
            .iter()
            .all(|t| t.device().is_cpu() && t.dtype() == DType::F32 && !t.track_op())
}

/// The f32 elements of a CPU tensor in its layout's contiguous range.
pub(crate) fn contiguous_f32<'a>(storage: &'a Storage, layout: &Layout) -> Result<&'a [f32]> {
    let Storage::Cpu(cpu) = storage else {
        candle_core::bail!("fast kernel called on a non-CPU tensor")
    };
    let Some((start, end)) = layout.contiguous_offsets() else {
        candle_core::bail!("fast kernel called on a non-contiguous tensor")
    };
    Ok(&cpu.as_slice::<f32>()?[start..end])
}

/// A raw pointer that rayon tasks may share; each task writes a disjoint region.
#[derive(Clone, Copy)]
pub(crate) struct SendPtr(pub(crate) *mut f32);
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    /// Through a method so that closures capture the wrapper, not the bare pointer field.
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}

pub(crate) fn threads() -> usize {
    candle_core::utils::get_num_threads().max(1)
}

/// `C = alpha·A·B + (accumulate ? C : 0)`, C row-major with row stride `ldc`.
/// Element (i, p) of A is `a[i·a_rs + p·a_cs]`, element (p, j) of B is `b[p·b_rs + j·b_cs]`.
/// `parallel`: use all threads (otherwise the caller parallelises around it).
///
/// # Safety
/// The pointers must cover every element the strides address; C must not alias A or B.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    a: *const f32,
    a_rs: usize,
    a_cs: usize,
    b: *const f32,
    b_rs: usize,
    b_cs: usize,
    c: *mut f32,
    ldc: usize,
    alpha: f32,
    accumulate: bool,
    parallel: bool,
) {
    // Splitting a small product over threads costs more than it saves: on 2 cores the DCP block's convolutions
    // (m·n·k up to 19M) run 1.3-2× faster on one thread, the head's 75M product about 10% faster on two.
    let parallel = parallel && m * n * k >= 1 << 25;
    #[cfg(feature = "openblas")]
    if parallel
        && blas::sgemm(
            m, n, k, a, a_rs, a_cs, b, b_rs, b_cs, c, ldc, alpha, accumulate,
        )
    {
        return;
    }
    let par = if parallel && threads() > 1 {
        gemm::Parallelism::Rayon(threads())
    } else {
        gemm::Parallelism::None
    };
    // gemm's convention: dst = alpha·dst + beta·lhs·rhs.
    gemm::gemm(
        m,
        n,
        k,
        c,
        1,
        ldc as isize,
        accumulate,
        a,
        a_cs as isize,
        a_rs as isize,
        b,
        b_cs as isize,
        b_rs as isize,
        if accumulate { 1.0 } else { 0.0 },
        alpha,
        false,
        false,
        false,
        par,
    );
}

#[cfg(feature = "openblas")]
mod blas {
    use std::os::raw::c_int;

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
    fn operand(rs: usize, cs: usize, rows: usize, cols: usize) -> Option<(c_int, c_int)> {
        if cs == 1 && rs >= cols.max(1) {
            Some((NO_TRANS, rs as c_int))
        } else if rs == 1 && cs >= rows.max(1) {
            Some((TRANS, cs as c_int))
        } else {
            None
        }
    }

    /// Returns false (and does nothing) when a stride pattern is not expressible in BLAS.
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn sgemm(
        m: usize,
        n: usize,
        k: usize,
        a: *const f32,
        a_rs: usize,
        a_cs: usize,
        b: *const f32,
        b_rs: usize,
        b_cs: usize,
        c: *mut f32,
        ldc: usize,
        alpha: f32,
        accumulate: bool,
    ) -> bool {
        let (Some((ta, lda)), Some((tb, ldb))) =
            (operand(a_rs, a_cs, m, k), operand(b_rs, b_cs, k, n))
        else {
            return false;
        };
        let beta = if accumulate { 1.0 } else { 0.0 };
        cblas_sgemm(
            ROW_MAJOR,
            ta,
            tb,
            m as c_int,
            n as c_int,
            k as c_int,
            alpha,
            a,
            lda,
            b,
            ldb,
            beta,
            c,
            ldc.max(1) as c_int,
        );
        true
    }
}

/// What happens to each output element after the GEMM (and bias).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Epilogue {
    None,
    /// Exact (erf) GELU.
    Gelu,
    /// PReLU with one shared slope.
    PRelu(f32),
    Relu,
}

impl Epilogue {
    fn apply(self, xs: &mut [f32]) {
        match self {
            Epilogue::None => {}
            Epilogue::Gelu => simd::gelu(xs),
            Epilogue::PRelu(a) => xs
                .iter_mut()
                .for_each(|x| *x = if *x < 0.0 { a * *x } else { *x }),
            Epilogue::Relu => xs.iter_mut().for_each(|x| *x = x.max(0.0)),
        }
    }
}

/// `y = act(x·wᵀ + b)` over the last axis: x (…, K), w (N, K), b (N,) → (…, N).
pub fn linear(
    xs: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    act: Epilogue,
) -> Result<Tensor> {
    linear_impl(xs, WeightLayout::OutIn(weight), bias, None, act)
}

/// [`linear`] with the weight given transposed, `weight_t` (K, N) = wᵀ contiguous. The GEMM then reads its
/// right-hand side row by row: for the ViT's (320 × 3072 · 3072 × 768) `fc2` that is 1.8× faster than reading
/// w (N, K) by strides.
pub fn linear_transposed(
    xs: &Tensor,
    weight_t: &Tensor,
    bias: Option<&Tensor>,
    act: Epilogue,
) -> Result<Tensor> {
    linear_impl(xs, WeightLayout::InOut(weight_t), bias, None, act)
}

/// [`linear_residual`] with the weight given transposed as in [`linear_transposed`].
pub fn linear_residual_transposed(
    xs: &Tensor,
    weight_t: &Tensor,
    bias: Option<&Tensor>,
    residual: &Tensor,
) -> Result<Tensor> {
    linear_impl(
        xs,
        WeightLayout::InOut(weight_t),
        bias,
        Some(residual),
        Epilogue::None,
    )
}

/// How a linear layer's weight is stored.
#[derive(Clone, Copy)]
enum WeightLayout<'a> {
    /// (N, K), as in checkpoints.
    OutIn(&'a Tensor),
    /// (K, N), the transpose made contiguous.
    InOut(&'a Tensor),
}

/// `residual + x·wᵀ + b`, the GEMM accumulating straight into a copy of the residual stream.
pub fn linear_residual(
    xs: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    residual: &Tensor,
) -> Result<Tensor> {
    linear_impl(
        xs,
        WeightLayout::OutIn(weight),
        bias,
        Some(residual),
        Epilogue::None,
    )
}

fn linear_impl(
    xs: &Tensor,
    weight: WeightLayout,
    bias: Option<&Tensor>,
    residual: Option<&Tensor>,
    act: Epilogue,
) -> Result<Tensor> {
    let xs = xs.contiguous()?;
    let (weight, transposed) = match weight {
        WeightLayout::OutIn(w) => (w.contiguous()?, false),
        WeightLayout::InOut(w) => (w.contiguous()?, true),
    };
    let (n, k) = if transposed {
        let (k, n) = weight.dims2()?;
        (n, k)
    } else {
        weight.dims2()?
    };
    let dims = xs.dims();
    let Some((&last, lead)) = dims.split_last() else {
        candle_core::bail!("linear on a scalar")
    };
    if last != k {
        candle_core::bail!("linear: input has {last} features, weight expects {k}")
    }
    let m: usize = lead.iter().product();
    let (xs_s, xs_l) = xs.storage_and_layout();
    let x = contiguous_f32(&xs_s, xs_l)?;
    let (w_s, w_l) = weight.storage_and_layout();
    let w = contiguous_f32(&w_s, w_l)?;
    let mut accumulate = false;
    let mut out = match residual {
        Some(r) => {
            if r.dims() != [lead, &[n]].concat() {
                candle_core::bail!(
                    "linear: residual {:?} does not match output {lead:?}×{n}",
                    r.dims()
                )
            }
            let r = r.contiguous()?;
            let (r_s, r_l) = r.storage_and_layout();
            accumulate = true;
            contiguous_f32(&r_s, r_l)?.to_vec()
        }
        None => vec![0f32; m * n],
    };
    if let Some(bias) = bias {
        let bias = bias.contiguous()?;
        let (b_s, b_l) = bias.storage_and_layout();
        let b = contiguous_f32(&b_s, b_l)?;
        if b.len() != n {
            candle_core::bail!("linear: bias has {} entries, expected {n}", b.len())
        }
        if accumulate {
            out.chunks_exact_mut(n)
                .for_each(|row| row.iter_mut().zip(b).for_each(|(o, v)| *o += v));
        } else {
            out.chunks_exact_mut(n)
                .for_each(|row| row.copy_from_slice(b));
        }
        accumulate = true;
    }
    let (w_rs, w_cs) = if transposed { (n, 1) } else { (1, k) };
    // SAFETY: x is (m, k) row-major, wᵀ is read as (k, n) with strides (w_rs, w_cs), out is (m, n).
    unsafe {
        sgemm(
            m,
            n,
            k,
            x.as_ptr(),
            k,
            1,
            w.as_ptr(),
            w_rs,
            w_cs,
            out.as_mut_ptr(),
            n,
            1.0,
            accumulate,
            true,
        );
    }
    apply_parallel(&mut out, act);
    let mut shape = lead.to_vec();
    shape.push(n);
    Tensor::from_vec(out, shape, &Device::Cpu)
}

fn apply_parallel(xs: &mut [f32], act: Epilogue) {
    if act == Epilogue::None {
        return;
    }
    // Below ~32k elements waking the pool costs more than the pass itself (the DCP maps are 16k).
    let chunk = xs.len().div_ceil(threads()).max(1 << 15);
    xs.par_chunks_mut(chunk).for_each(|c| act.apply(c));
}

/// LayerNorm over the last axis with weight and bias (f64 statistics per row, as candle's fused kernel).
pub fn layer_norm(xs: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    let xs = xs.contiguous()?;
    let d = xs.dim(candle_core::D::Minus1)?;
    let (x_s, x_l) = xs.storage_and_layout();
    let x = contiguous_f32(&x_s, x_l)?;
    let weight = weight.contiguous()?;
    let bias = bias.contiguous()?;
    let (w_s, w_l) = weight.storage_and_layout();
    let w = contiguous_f32(&w_s, w_l)?;
    let (b_s, b_l) = bias.storage_and_layout();
    let b = contiguous_f32(&b_s, b_l)?;
    if w.len() != d || b.len() != d {
        candle_core::bail!(
            "layer_norm: {d} features but weight {} and bias {}",
            w.len(),
            b.len()
        )
    }
    let mut out = vec![0f32; x.len()];
    let rows_per_task = (x.len() / d).div_ceil(threads()).max(16);
    out.par_chunks_mut(rows_per_task * d)
        .zip(x.par_chunks(rows_per_task * d))
        .for_each(|(o, x)| {
            for (o, x) in o.chunks_exact_mut(d).zip(x.chunks_exact(d)) {
                simd::layer_norm_row(x, w, b, eps as f32, o);
            }
        });
    Tensor::from_vec(out, xs.dims(), &Device::Cpu)
}

/// Multi-head self-attention core on the output of the `qkv` projection: qkv (B, N, 3·D) laid out as
/// (3, heads, D/heads) per token → softmax(q·kᵀ·scale)·v with heads concatenated, (B, N, D).
pub fn attention(qkv: &Tensor, num_heads: usize, scale: f32) -> Result<Tensor> {
    let qkv = qkv.contiguous()?;
    let (b, n, d3) = qkv.dims3()?;
    let d = d3 / 3;
    if d * 3 != d3 || d % num_heads != 0 {
        candle_core::bail!("attention: qkv width {d3} does not split into 3 × {num_heads} heads")
    }
    let hd = d / num_heads;
    let (s, l) = qkv.storage_and_layout();
    let src = contiguous_f32(&s, l)?;
    let mut out = vec![0f32; b * n * d];
    let dst = SendPtr(out.as_mut_ptr());
    (0..b * num_heads).into_par_iter().for_each_init(
        || vec![0f32; n * n],
        |scores, task| {
            let (bi, h) = (task / num_heads, task % num_heads);
            let base = &src[bi * n * d3..(bi + 1) * n * d3];
            let q = base[h * hd..].as_ptr();
            let k = base[d + h * hd..].as_ptr();
            let v = base[2 * d + h * hd..].as_ptr();
            // SAFETY: q (n, hd) rows 3D apart; kᵀ (hd, n) read with strides (1, 3D); each task writes its own
            // (n, hd) column block of out.
            unsafe {
                sgemm(
                    n,
                    n,
                    hd,
                    q,
                    d3,
                    1,
                    k,
                    1,
                    d3,
                    scores.as_mut_ptr(),
                    n,
                    scale,
                    false,
                    false,
                );
            }
            scores.chunks_exact_mut(n).for_each(simd::softmax);
            unsafe {
                let o = dst.get().add(bi * n * d + h * hd);
                sgemm(
                    n,
                    hd,
                    n,
                    scores.as_ptr(),
                    n,
                    1,
                    v,
                    d3,
                    1,
                    o,
                    d,
                    1.0,
                    false,
                    false,
                );
            }
        },
    );
    Tensor::from_vec(out, (b, n, d), &Device::Cpu)
}

/// 2-D convolution (NCHW, groups 1, dilation 1) with bias and an epilogue, via im2col + GEMM.
pub fn conv2d(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    padding: usize,
    act: Epilogue,
) -> Result<Tensor> {
    let (mut out, dims) = conv2d_impl(xs, weight, bias, stride, padding)?;
    apply_parallel(&mut out, act);
    Tensor::from_vec(out, dims, &Device::Cpu)
}

/// `relu(scale[o]·conv(x)[o] + shift[o])`: a convolution followed by an inference BatchNorm (folded into a
/// per-channel affine map) and a ReLU, applied in one pass over the output.
pub fn conv2d_affine_relu(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    scale: &[f32],
    shift: &[f32],
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let (mut out, dims) = conv2d_impl(xs, weight, bias, stride, padding)?;
    let (_, o, oh, ow) = dims;
    if scale.len() != o || shift.len() != o {
        candle_core::bail!("conv2d_affine_relu: {o} channels, {} scales", scale.len())
    }
    out.chunks_exact_mut(oh * ow)
        .zip(scale.iter().zip(shift).cycle())
        .for_each(|(row, (&k, &m))| row.iter_mut().for_each(|v| *v = (*v * k + m).max(0.0)));
    Tensor::from_vec(out, dims, &Device::Cpu)
}

type Conv2dOut = (Vec<f32>, (usize, usize, usize, usize));

fn conv2d_impl(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    padding: usize,
) -> Result<Conv2dOut> {
    let xs = xs.contiguous()?;
    let weight = weight.contiguous()?;
    let bias = bias.contiguous()?;
    let (b, c, h, w) = xs.dims4()?;
    let (o, wc, kh, kw) = weight.dims4()?;
    if wc != c {
        candle_core::bail!("conv2d: input has {c} channels, weight expects {wc}")
    }
    if h + 2 * padding < kh || w + 2 * padding < kw || stride == 0 {
        candle_core::bail!("conv2d: kernel {kh}×{kw} larger than padded input {h}×{w}")
    }
    let oh = (h + 2 * padding - kh) / stride + 1;
    let ow = (w + 2 * padding - kw) / stride + 1;
    let p = oh * ow;
    let ckk = c * kh * kw;
    let (x_s, x_l) = xs.storage_and_layout();
    let x = contiguous_f32(&x_s, x_l)?;
    let (w_s, w_l) = weight.storage_and_layout();
    let wt = contiguous_f32(&w_s, w_l)?;
    let (b_s, b_l) = bias.storage_and_layout();
    let bs = contiguous_f32(&b_s, b_l)?;
    if bs.len() != o {
        candle_core::bail!("conv2d: bias has {} entries, expected {o}", bs.len())
    }
    let pointwise = kh == 1 && kw == 1 && stride == 1 && padding == 0;
    let mut cols = if pointwise {
        Vec::new()
    } else {
        vec![0f32; ckk * p]
    };
    let mut out = vec![0f32; b * o * p];
    for bi in 0..b {
        let image = &x[bi * c * h * w..(bi + 1) * c * h * w];
        let rhs = if pointwise {
            image
        } else {
            im2col(
                image,
                (c, h, w),
                (kh, kw),
                stride,
                padding,
                (oh, ow),
                &mut cols,
            );
            &cols[..]
        };
        let dst = &mut out[bi * o * p..(bi + 1) * o * p];
        dst.chunks_exact_mut(p)
            .zip(bs)
            .for_each(|(row, &v)| row.fill(v));
        // SAFETY: weight (o, ckk) row-major, rhs (ckk, p) row-major, dst (o, p).
        unsafe {
            sgemm(
                o,
                p,
                ckk,
                wt.as_ptr(),
                ckk,
                1,
                rhs.as_ptr(),
                p,
                1,
                dst.as_mut_ptr(),
                p,
                1.0,
                true,
                true,
            );
        }
    }
    Ok((out, (b, o, oh, ow)))
}

/// The logistic sigmoid of every element of a small CPU tensor (gate logits).
pub fn sigmoid_values(logits: &Tensor) -> Result<Vec<f32>> {
    Ok(logits
        .flatten_all()?
        .to_vec1::<f32>()?
        .into_iter()
        .map(|v| 1.0 / (1.0 + (-v).exp()))
        .collect())
}

/// The backbone input `concat(template, search + gate[token]·prompt + pos)`, (B, Lz + Lx, D), written in one
/// pass. `template` may have batch 1 (shared by every sample); `gate` None means a factor of 1.
pub fn assemble_tokens(
    template: &Tensor,
    search: &Tensor,
    prompt: Option<(&Tensor, Option<&[f32]>)>,
    pos: &Tensor,
) -> Result<Tensor> {
    let (b, lx, d) = search.dims3()?;
    let (bz, lz, dz) = template.dims3()?;
    if dz != d || (bz != b && bz != 1) || pos.elem_count() != lx * d {
        candle_core::bail!(
            "assemble_tokens: template {:?}, search {:?}, pos {:?}",
            template.dims(),
            search.dims(),
            pos.dims()
        )
    }
    let (template, search, pos) = (
        template.contiguous()?,
        search.contiguous()?,
        pos.contiguous()?,
    );
    let (t_s, t_l) = template.storage_and_layout();
    let z = contiguous_f32(&t_s, t_l)?;
    let (x_s, x_l) = search.storage_and_layout();
    let x = contiguous_f32(&x_s, x_l)?;
    let (p_s, p_l) = pos.storage_and_layout();
    let pe = contiguous_f32(&p_s, p_l)?;
    let prompt = match prompt {
        Some((p, gate)) => {
            if p.dims() != search.dims() || gate.is_some_and(|g| g.len() != lx) {
                candle_core::bail!(
                    "assemble_tokens: prompt {:?} vs search {:?}",
                    p.dims(),
                    search.dims()
                )
            }
            Some((p.contiguous()?, gate))
        }
        None => None,
    };
    let guard = prompt.as_ref().map(|(p, _)| p.storage_and_layout());
    let pv = match (&guard, &prompt) {
        (Some((s, l)), Some((_, gate))) => Some((contiguous_f32(s, l)?, *gate)),
        _ => None,
    };
    let n = lz + lx;
    let mut out = vec![0f32; b * n * d];
    for (bi, sample) in out.chunks_exact_mut(n * d).enumerate() {
        let zb = if bz == 1 { 0 } else { bi };
        sample[..lz * d].copy_from_slice(&z[zb * lz * d..(zb + 1) * lz * d]);
        let xs = &x[bi * lx * d..(bi + 1) * lx * d];
        for t in 0..lx {
            let dst = &mut sample[(lz + t) * d..(lz + t + 1) * d];
            let (xr, pr) = (&xs[t * d..(t + 1) * d], &pe[t * d..(t + 1) * d]);
            match pv {
                Some((p, gate)) => {
                    let f = gate.map_or(1.0, |g| g[t]);
                    let qr = &p[(bi * lx + t) * d..(bi * lx + t + 1) * d];
                    for i in 0..d {
                        dst[i] = xr[i] + f * qr[i] + pr[i];
                    }
                }
                None => {
                    for i in 0..d {
                        dst[i] = xr[i] + pr[i];
                    }
                }
            }
        }
    }
    Tensor::from_vec(out, (b, n, d), &Device::Cpu)
}

/// One GFA step on the token sequence h (B, Lz + Lx, D): the prompt is mixed with the previous one,
/// `q = (1 − g)·p + g·p_prev` (when `previous` is given), and injected into the search part,
/// `h[:, Lz + t] += gate[t]·q` (factor 1 without `gate`). Returns the new sequence and `q`, each written once.
pub fn gfa_inject(
    h: &Tensor,
    lz: usize,
    prompt: &Tensor,
    previous: Option<(&Tensor, f32)>,
    gate: Option<&[f32]>,
) -> Result<(Tensor, Tensor)> {
    let (b, n, d) = h.dims3()?;
    let lx = n.saturating_sub(lz);
    if prompt.dims() != [b, lx, d]
        || previous.is_some_and(|(p, _)| p.dims() != prompt.dims())
        || gate.is_some_and(|g| g.len() != lx)
    {
        candle_core::bail!(
            "gfa_inject: tokens {:?} vs prompt {:?}",
            h.dims(),
            prompt.dims()
        )
    }
    let (h, prompt) = (h.contiguous()?, prompt.contiguous()?);
    let (h_s, h_l) = h.storage_and_layout();
    let hv = contiguous_f32(&h_s, h_l)?;
    let (p_s, p_l) = prompt.storage_and_layout();
    let pv = contiguous_f32(&p_s, p_l)?;
    let mixed: Vec<f32> = match previous {
        Some((prev, g)) => {
            let prev = prev.contiguous()?;
            let (q_s, q_l) = prev.storage_and_layout();
            let qv = contiguous_f32(&q_s, q_l)?;
            pv.iter()
                .zip(qv)
                .map(|(p, q)| (1.0 - g) * p + g * q)
                .collect()
        }
        None => pv.to_vec(),
    };
    let mut out = hv.to_vec();
    for bi in 0..b {
        for t in 0..lx {
            let f = gate.map_or(1.0, |g| g[t]);
            let dst = &mut out[(bi * n + lz + t) * d..(bi * n + lz + t + 1) * d];
            let q = &mixed[(bi * lx + t) * d..(bi * lx + t + 1) * d];
            dst.iter_mut().zip(q.iter()).for_each(|(o, q)| *o += f * q);
        }
    }
    Ok((
        Tensor::from_vec(out, (b, n, d), &Device::Cpu)?,
        Tensor::from_vec(mixed, (b, lx, d), &Device::Cpu)?,
    ))
}

/// Layout of the tokens side of a 1×1 convolution between a token sequence and a square map.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TokenSide {
    /// tokens (B, P, C) in → map (B, O, s, s) out: `t2f` fused into the convolution.
    Input,
    /// map (B, C, s, s) in → tokens (B, P, O) out: `f2t` fused into the convolution.
    Output,
}

/// A 1×1 convolution (weight (O, C, 1, 1), bias (O,)) whose input or output is in token layout, so that the
/// `t2f` / `f2t` transposes cost nothing: the GEMM reads or writes the transposed operand by strides.
pub fn pointwise_tokens(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    side: TokenSide,
) -> Result<Tensor> {
    let xs = xs.contiguous()?;
    let weight = weight.contiguous()?;
    let bias = bias.contiguous()?;
    let (o, c, kh, kw) = weight.dims4()?;
    if kh != 1 || kw != 1 {
        candle_core::bail!("pointwise_tokens needs a 1×1 kernel, got {kh}×{kw}")
    }
    let (b, p, s) = match side {
        TokenSide::Input => {
            let (b, p, ch) = xs.dims3()?;
            let s = (p as f64).sqrt().round() as usize;
            if ch != c || s * s != p {
                candle_core::bail!(
                    "pointwise_tokens: tokens {:?} vs weight with {c} inputs",
                    xs.dims()
                )
            }
            (b, p, s)
        }
        TokenSide::Output => {
            let (b, ch, h, w) = xs.dims4()?;
            if ch != c || h != w {
                candle_core::bail!(
                    "pointwise_tokens: map {:?} vs weight with {c} inputs",
                    xs.dims()
                )
            }
            (b, h * w, h)
        }
    };
    let (x_s, x_l) = xs.storage_and_layout();
    let x = contiguous_f32(&x_s, x_l)?;
    let (w_s, w_l) = weight.storage_and_layout();
    let wt = contiguous_f32(&w_s, w_l)?;
    let (b_s, b_l) = bias.storage_and_layout();
    let bs = contiguous_f32(&b_s, b_l)?;
    if bs.len() != o {
        candle_core::bail!(
            "pointwise_tokens: bias has {} entries, expected {o}",
            bs.len()
        )
    }
    let mut out = vec![0f32; b * o * p];
    for bi in 0..b {
        let src = &x[bi * p * c..(bi + 1) * p * c];
        let dst = &mut out[bi * o * p..(bi + 1) * o * p];
        // SAFETY: all operands lie inside src / wt / dst as the strides say.
        unsafe {
            match side {
                TokenSide::Input => {
                    // map (O, P) = W (O, C) · tokensᵀ (C, P), tokens read with strides (1, C).
                    dst.chunks_exact_mut(p)
                        .zip(bs)
                        .for_each(|(row, &v)| row.fill(v));
                    sgemm(
                        o,
                        p,
                        c,
                        wt.as_ptr(),
                        c,
                        1,
                        src.as_ptr(),
                        1,
                        c,
                        dst.as_mut_ptr(),
                        p,
                        1.0,
                        true,
                        true,
                    );
                }
                TokenSide::Output => {
                    // tokens (P, O) = mapᵀ (P, C) · Wᵀ (C, O), map read with strides (1, P).
                    dst.chunks_exact_mut(o)
                        .for_each(|row| row.copy_from_slice(bs));
                    sgemm(
                        p,
                        o,
                        c,
                        src.as_ptr(),
                        1,
                        p,
                        wt.as_ptr(),
                        1,
                        c,
                        dst.as_mut_ptr(),
                        o,
                        1.0,
                        true,
                        true,
                    );
                }
            }
        }
    }
    match side {
        TokenSide::Input => Tensor::from_vec(out, (b, o, s, s), &Device::Cpu),
        TokenSide::Output => Tensor::from_vec(out, (b, p, o), &Device::Cpu),
    }
}

/// The transpose of a (R, C) matrix, contiguous (C, R), copied in 32 × 32 tiles so that both sides stay in
/// cache (candle's strided copy of a transposed weight takes several times longer).
pub fn transpose_2d(t: &Tensor) -> Result<Tensor> {
    let t = t.contiguous()?;
    let (r, c) = t.dims2()?;
    let (s, l) = t.storage_and_layout();
    let src = contiguous_f32(&s, l)?;
    let mut out = vec![0f32; r * c];
    const TILE: usize = 32;
    for i0 in (0..r).step_by(TILE) {
        for j0 in (0..c).step_by(TILE) {
            for i in i0..(i0 + TILE).min(r) {
                let row = &src[i * c..(i + 1) * c];
                for j in j0..(j0 + TILE).min(c) {
                    out[j * r + i] = row[j];
                }
            }
        }
    }
    Tensor::from_vec(out, (c, r), &Device::Cpu)
}

/// Rows (c, ki, kj), columns (oy, ox): `cols[row, col] = image[c, oy·s + ki − pad, ox·s + kj − pad]` or 0.
pub(crate) fn im2col(
    image: &[f32],
    (c, h, w): (usize, usize, usize),
    (kh, kw): (usize, usize),
    stride: usize,
    padding: usize,
    (oh, ow): (usize, usize),
    cols: &mut [f32],
) {
    let p = oh * ow;
    let per_channel = kh * kw * p;
    let fill = |(ci, rows): (usize, &mut [f32])| {
        let plane = &image[ci * h * w..(ci + 1) * h * w];
        for ki in 0..kh {
            for kj in 0..kw {
                let row = &mut rows[(ki * kw + kj) * p..(ki * kw + kj + 1) * p];
                for oy in 0..oh {
                    let iy = (oy * stride + ki) as isize - padding as isize;
                    let out_row = &mut row[oy * ow..(oy + 1) * ow];
                    if iy < 0 || iy >= h as isize {
                        out_row.fill(0.0);
                        continue;
                    }
                    let src = &plane[iy as usize * w..(iy as usize + 1) * w];
                    if stride == 1 {
                        // Output columns whose input column kj + ox − pad lies inside the image: one copy.
                        let lo = padding.saturating_sub(kj).min(ow);
                        let hi = (w + padding).saturating_sub(kj).clamp(lo, ow);
                        out_row[..lo].fill(0.0);
                        out_row[hi..].fill(0.0);
                        if hi > lo {
                            let start = lo + kj - padding;
                            out_row[lo..hi].copy_from_slice(&src[start..start + (hi - lo)]);
                        }
                        continue;
                    }
                    for (ox, v) in out_row.iter_mut().enumerate() {
                        let ix = (ox * stride + kj) as isize - padding as isize;
                        *v = if ix < 0 || ix >= w as isize {
                            0.0
                        } else {
                            src[ix as usize]
                        };
                    }
                }
            }
        }
    };
    if cols.len() >= 1 << 18 {
        cols.par_chunks_mut(per_channel).enumerate().for_each(fill);
    } else {
        cols.chunks_mut(per_channel).enumerate().for_each(fill);
    }
    debug_assert_eq!(cols.len(), c * kh * kw * p);
}

#[cfg(test)]
mod linear_tests {
    use super::*;

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .and_then(|d| d.abs())
            .and_then(|d| d.flatten_all())
            .and_then(|d| d.max(0))
            .and_then(|d| d.to_scalar::<f32>())
            .expect("difference")
    }

    /// The transposed-weight GEMMs against the (N, K) ones, with and without bias and residual.
    #[test]
    fn transposed_weight_matches_plain() -> Result<()> {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 7, 13), &dev)?;
        let w = Tensor::randn(0f32, 1.0, (11, 13), &dev)?;
        let b = Tensor::randn(0f32, 1.0, 11, &dev)?;
        let r = Tensor::randn(0f32, 1.0, (2, 7, 11), &dev)?;
        let wt = w.t()?.contiguous()?;
        assert_eq!(max_diff(&transpose_2d(&w)?, &wt), 0.0);
        let expect = x.broadcast_matmul(&w.t()?)?;
        for (bias, act) in [(None, Epilogue::None), (Some(&b), Epilogue::Gelu)] {
            let plain = linear(&x, &w, bias, act)?;
            let ours = linear_transposed(&x, &wt, bias, act)?;
            assert!(max_diff(&plain, &ours) < 1e-5);
        }
        assert!(max_diff(&linear(&x, &w, None, Epilogue::None)?, &expect) < 1e-4);
        let with_residual = linear_residual_transposed(&x, &wt, Some(&b), &r)?;
        let composed = ((&expect + &r)?.broadcast_add(&b))?;
        assert!(max_diff(&with_residual, &composed) < 1e-4);
        let no_bias = linear_residual_transposed(&x, &wt, None, &r)?;
        assert!(max_diff(&no_bias, &(&expect + &r)?) < 1e-4);
        Ok(())
    }
}

#[cfg(test)]
mod im2col_tests {
    use super::im2col;

    /// The stride-1 row copies against the definition, including paddings wider than the kernel.
    #[test]
    fn im2col_matches_definition() {
        let (c, h, w) = (2, 5, 4);
        let image: Vec<f32> = (0..c * h * w).map(|i| i as f32 + 1.0).collect();
        for (k, stride, pad) in [
            (3, 1, 1),
            (1, 1, 3),
            (5, 1, 2),
            (2, 1, 0),
            (3, 2, 1),
            (3, 1, 6),
        ] {
            let oh = (h + 2 * pad - k) / stride + 1;
            let ow = (w + 2 * pad - k) / stride + 1;
            let mut cols = vec![f32::NAN; c * k * k * oh * ow];
            im2col(&image, (c, h, w), (k, k), stride, pad, (oh, ow), &mut cols);
            for ci in 0..c {
                for ki in 0..k {
                    for kj in 0..k {
                        for oy in 0..oh {
                            for ox in 0..ow {
                                let iy = (oy * stride + ki) as isize - pad as isize;
                                let ix = (ox * stride + kj) as isize - pad as isize;
                                let inside =
                                    (0..h as isize).contains(&iy) && (0..w as isize).contains(&ix);
                                let expect = if inside {
                                    image[ci * h * w + iy as usize * w + ix as usize]
                                } else {
                                    0.0
                                };
                                let row = (ci * k + ki) * k + kj;
                                let got = cols[row * oh * ow + oy * ow + ox];
                                assert_eq!(
                                    got, expect,
                                    "k{k} s{stride} p{pad} c{ci} ({ki},{kj}) ({oy},{ox})"
                                );
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Element-wise maths written so that the compiler vectorises it, compiled for AVX-512 / AVX2 and picked at
/// run time.
pub(crate) mod simd {
    const LANES: usize = 16;

    /// e^x for x in float range, relative error about 2e-7 (Cephes-style polynomial on x − n·ln 2).
    #[inline(always)]
    fn exp(x: f32) -> f32 {
        let x = x.clamp(-87.0, 88.0);
        let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
        let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
        let mut p = 1.987_569_1e-4_f32;
        p = p * r + 1.398_199_9e-3;
        p = p * r + 8.333_452e-3;
        p = p * r + 4.166_579_6e-2;
        p = p * r + 1.666_666_5e-1;
        p = p * r + 0.5;
        let y = p * r * r + r + 1.0;
        // 2^n without a float→int conversion (which would not vectorise): adding 1.5·2²³ leaves n in the low
        // mantissa bits; n + 127 fits in 8 bits for the clamped range, the rest shifts out.
        let magic = (n + 12_582_912.0).to_bits();
        y * f32::from_bits(magic.wrapping_add(127) << 23)
    }

    /// Exact GELU `x·Φ(x)` with erfc from Abramowitz–Stegun 7.1.26 (absolute error below 1.5e-7), evaluated
    /// on |x| so that the negative tail keeps its relative accuracy.
    #[inline(always)]
    fn gelu_one(x: f32) -> f32 {
        let u = x.abs() * std::f32::consts::FRAC_1_SQRT_2;
        let t = 1.0 / (1.0 + 0.327_591_1 * u);
        let poly = t
            * (0.254_829_6
                + t * (-0.284_496_74 + t * (1.421_413_8 + t * (-1.453_152 + t * 1.061_405_4))));
        let erfc = poly * exp(-u * u);
        let phi2 = if x >= 0.0 { 2.0 - erfc } else { erfc };
        0.5 * x * phi2
    }

    /// d/dx [x·Φ(x)] = Φ(x) + x·φ(x), same erfc approximation as [`gelu_one`].
    #[inline(always)]
    fn gelu_grad_one(x: f32) -> f32 {
        let u = x.abs() * std::f32::consts::FRAC_1_SQRT_2;
        let t = 1.0 / (1.0 + 0.327_591_1 * u);
        let poly = t
            * (0.254_829_6
                + t * (-0.284_496_74 + t * (1.421_413_8 + t * (-1.453_152 + t * 1.061_405_4))));
        let gauss = exp(-u * u);
        let erfc = poly * gauss;
        let phi2 = if x >= 0.0 { 2.0 - erfc } else { erfc };
        // φ(x) = e^{−x²/2} / √(2π)
        0.5 * phi2 + x * gauss * 0.398_942_3
    }

    #[inline(always)]
    fn gelu_backward_impl(x: &[f32], g: &mut [f32]) {
        g.iter_mut()
            .zip(x)
            .for_each(|(g, &x)| *g *= gelu_grad_one(x));
    }

    /// `g ← g · GELU'(x)`.
    pub fn gelu_backward(x: &[f32], g: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f") {
            #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma")]
            unsafe fn avx512(x: &[f32], g: &mut [f32]) {
                gelu_backward_impl(x, g)
            }
            // SAFETY: the CPU has the features the function was compiled for.
            return unsafe { avx512(x, g) };
        }
        gelu_backward_impl(x, g)
    }

    #[inline(always)]
    fn gelu_impl(xs: &mut [f32]) {
        xs.iter_mut().for_each(|x| *x = gelu_one(*x));
    }

    #[inline(always)]
    fn softmax_impl(row: &mut [f32]) {
        let mut acc = [f32::NEG_INFINITY; LANES];
        let mut chunks = row.chunks_exact(LANES);
        for c in &mut chunks {
            for i in 0..LANES {
                acc[i] = acc[i].max(c[i]);
            }
        }
        let mut max = chunks
            .remainder()
            .iter()
            .fold(f32::NEG_INFINITY, |m, &v| m.max(v));
        max = acc.iter().fold(max, |m, &v| m.max(v));
        let mut sums = [0f32; LANES];
        let mut chunks = row.chunks_exact_mut(LANES);
        for c in &mut chunks {
            for i in 0..LANES {
                c[i] = exp(c[i] - max);
                sums[i] += c[i];
            }
        }
        let mut sum = 0f32;
        for v in chunks.into_remainder() {
            *v = exp(*v - max);
            sum += *v;
        }
        sum += sums.iter().sum::<f32>();
        let inv = 1.0 / sum;
        row.iter_mut().for_each(|v| *v *= inv);
    }

    #[inline(always)]
    fn layer_norm_impl(x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
        let d = x.len();
        let mut sums = [0f32; LANES];
        let mut chunks = x.chunks_exact(LANES);
        for c in &mut chunks {
            for i in 0..LANES {
                sums[i] += c[i];
            }
        }
        let mean = (sums.iter().sum::<f32>() + chunks.remainder().iter().sum::<f32>()) / d as f32;
        let mut sq = [0f32; LANES];
        let mut chunks = x.chunks_exact(LANES);
        for c in &mut chunks {
            for i in 0..LANES {
                let v = c[i] - mean;
                sq[i] += v * v;
            }
        }
        let rem: f32 = chunks
            .remainder()
            .iter()
            .map(|&v| (v - mean) * (v - mean))
            .sum();
        let var = (sq.iter().sum::<f32>() + rem) / d as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for (((o, &v), &w), &b) in out.iter_mut().zip(x).zip(w).zip(b) {
            *o = (v - mean) * inv * w + b;
        }
    }

    pub fn layer_norm_row(x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f") {
            #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma")]
            unsafe fn avx512(x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
                layer_norm_impl(x, w, b, eps, out)
            }
            // SAFETY: the CPU has the features the function was compiled for.
            return unsafe { avx512(x, w, b, eps, out) };
        }
        layer_norm_impl(x, w, b, eps, out)
    }

    macro_rules! dispatch {
        ($name:ident, $imp:ident, $avx512:ident, $avx2:ident) => {
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx2,fma")]
            unsafe fn $avx512(xs: &mut [f32]) {
                $imp(xs)
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            unsafe fn $avx2(xs: &mut [f32]) {
                $imp(xs)
            }
            pub fn $name(xs: &mut [f32]) {
                #[cfg(target_arch = "x86_64")]
                {
                    if std::arch::is_x86_feature_detected!("avx512f") {
                        // SAFETY: the CPU has the features the function was compiled for.
                        return unsafe { $avx512(xs) };
                    }
                    if std::arch::is_x86_feature_detected!("avx2")
                        && std::arch::is_x86_feature_detected!("fma")
                    {
                        return unsafe { $avx2(xs) };
                    }
                }
                $imp(xs)
            }
        };
    }

    dispatch!(gelu, gelu_impl, gelu_avx512, gelu_avx2);
    dispatch!(softmax, softmax_impl, softmax_avx512, softmax_avx2);

    #[cfg(test)]
    mod tests {
        use super::*;

        #[test]
        fn exp_matches_std() {
            for i in -2000..=2000 {
                let x = i as f32 * 0.04;
                let (ours, std) = (exp(x), x.exp());
                assert!(
                    (ours - std).abs() <= 4e-7 * std,
                    "exp({x}): {ours} vs {std}"
                );
            }
        }

        #[test]
        fn gelu_matches_erf_form() {
            let xs: Vec<f32> = (-1200..=1200).map(|i| i as f32 * 0.01).collect();
            let mut ys = xs.clone();
            gelu(&mut ys);
            for (&x, &y) in xs.iter().zip(&ys) {
                let exact = 0.5 * x as f64 * (1.0 + erf_f64(x as f64 / std::f64::consts::SQRT_2));
                assert!(
                    (y as f64 - exact).abs() < 2e-6 * (1.0 + x.abs() as f64),
                    "gelu({x}): {y} vs {exact}"
                );
            }
        }

        #[test]
        fn softmax_rows_sum_to_one_and_match() {
            let mut row: Vec<f32> = (0..37)
                .map(|i| ((i * 7919) % 101) as f32 * 0.3 - 12.0)
                .collect();
            let max = row.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
            let denom: f64 = row.iter().map(|&v| ((v - max) as f64).exp()).sum();
            let expect: Vec<f64> = row
                .iter()
                .map(|&v| ((v - max) as f64).exp() / denom)
                .collect();
            softmax(&mut row);
            for (a, b) in row.iter().zip(&expect) {
                assert!((*a as f64 - b).abs() < 1e-6, "{a} vs {b}");
            }
        }

        /// erf by its Taylor series (|x| < 3) or continued-fraction tail, in f64.
        fn erf_f64(x: f64) -> f64 {
            let ax = x.abs();
            let v = if ax < 3.0 {
                let mut term = ax;
                let mut sum = ax;
                for n in 1..200 {
                    term *= -ax * ax / n as f64;
                    sum += term / (2 * n + 1) as f64;
                }
                sum * 2.0 / std::f64::consts::PI.sqrt()
            } else {
                // erfc(x) ≈ e^{-x²}/(x√π) · continued fraction
                let mut f = 0.0;
                for k in (1..60).rev() {
                    f = (k as f64 / 2.0) / (ax + f);
                }
                1.0 - (-ax * ax).exp() / (std::f64::consts::PI.sqrt() * (ax + f))
            };
            v.copysign(x)
        }
    }
}
