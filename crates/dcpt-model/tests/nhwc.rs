//! The position-major convolutions of `cpu::nhwc` (AMX bf16 and the fp32 fallback) against f64 references,
//! and the packed inference paths built on them — the DCP block and the corner head — against the per-layer
//! fp32 ops on the same weights.
//!
//! Tolerances, per element, as in `tests/amx.rs`: with S = Σ|w·x| over the K = kh·kw·C terms of an output,
//! rounding both inputs to bf16 (relative u = 2⁻⁸ each) moves a product by at most (2u + u²)·|w·x|, and f32
//! accumulation adds at most about K·2⁻²⁴·S. The folded BatchNorm's `scale·w` and `scale·b + shift` are
//! formed in f32 (one rounding each, 2⁻²⁴ relative) before the bf16 rounding, and the bias add rounds once
//! more: a few 2⁻²⁴·|b'| on top. ReLU and PReLU (slope in [0, 1]) are 1-Lipschitz, so the bound carries
//! through them. The fp32 path has the same bound with u = 0.
//!
//! For whole blocks the errors of the layers compound. To first order each GEMM adds a relative error of at
//! most √(2/3)·u ≈ 3.2e-3 in Frobenius norm on random inputs (see `tests/amx.rs`), and with layers of gain
//! about one these add along the longest chain of GEMMs: L layers give at most L·3.2e-3.

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use dcpt_kernels::cpu::activation::Activation;
use dcpt_kernels::cpu::nhwc::{Conv, Map};
use dcpt_kernels::cpu::{amx, detect};
use dcpt_kernels::Backend;
use dcpt_model::dcp::DcpBlock;
use dcpt_model::head::{BatchNormMode, CornerHead};
use dcpt_model::{Kernels, ModelOptions, Precision};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const U_BF16: f64 = 1.0 / 256.0;
const U_F32: f64 = 1.0 / 16_777_216.0;

fn amx_or_skip(test: &str) -> bool {
    if detect::available() {
        return true;
    }
    println!(
        "{test}: skipped, the bf16 GEMMs cannot run here ({})",
        detect::unavailable_reason().unwrap_or("unknown")
    );
    false
}

fn uniform(rng: &mut ChaCha8Rng, len: usize, lo: f32, hi: f32) -> Vec<f32> {
    (0..len).map(|_| rng.random_range(lo..hi)).collect()
}

/// One convolution problem on a (B, H, W, C) map at row stride `ld` ≥ C.
struct Problem {
    dims: (usize, usize, usize, usize),
    ld: usize,
    x: Vec<f32>,
    /// (O, C, k, k).
    o: usize,
    k: usize,
    padding: usize,
    w: Vec<f32>,
    bias: Vec<f32>,
    scale: Vec<f32>,
    shift: Vec<f32>,
}

impl Problem {
    fn random(
        (b, h, w, c): (usize, usize, usize, usize),
        o: usize,
        k: usize,
        padding: usize,
        seed: u64,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let ld = c + 3;
        let fan_in = (c * k * k) as f32;
        Problem {
            dims: (b, h, w, c),
            ld,
            x: uniform(&mut rng, b * h * w * ld, -1.0, 1.0),
            o,
            k,
            padding,
            w: uniform(&mut rng, o * c * k * k, -1.0, 1.0)
                .into_iter()
                .map(|v| v / fan_in.sqrt())
                .collect(),
            bias: uniform(&mut rng, o, -0.5, 0.5),
            scale: uniform(&mut rng, o, 0.5, 2.0),
            shift: uniform(&mut rng, o, -0.5, 0.5),
        }
    }

    fn map(&self) -> Map<'_> {
        Map::strided(&self.x, self.dims, self.ld)
    }

    fn out_size(&self) -> (usize, usize) {
        let (_, h, w, _) = self.dims;
        (
            h + 2 * self.padding + 1 - self.k,
            w + 2 * self.padding + 1 - self.k,
        )
    }

    fn conv(&self, backend: Backend, affine: bool) -> Conv {
        let (_, _, _, c) = self.dims;
        let affine = affine.then_some((&self.scale[..], &self.shift[..]));
        Conv::new(
            backend,
            &self.w,
            (self.o, c, self.k, self.k),
            &self.bias,
            self.padding,
            affine,
        )
        .unwrap()
    }

    fn run(&self, conv: &Conv, act: Activation) -> Vec<f32> {
        let (b, _, _, _) = self.dims;
        let (oh, ow) = self.out_size();
        let mut out = vec![f32::NAN; b * oh * ow * self.o];
        conv.forward(self.map(), &mut out, act).unwrap();
        out
    }

    /// (act(scale·(conv + b) + shift) in f64, S = Σ|scale·w·x|, |b'|), position-major.
    fn reference(&self, affine: bool, act: Activation) -> Vec<(f64, f64, f64)> {
        let (b, h, w, c) = self.dims;
        let (oh, ow) = self.out_size();
        let mut out = Vec::with_capacity(b * oh * ow * self.o);
        for bi in 0..b {
            for oy in 0..oh {
                for ox in 0..ow {
                    for j in 0..self.o {
                        let s = if affine { self.scale[j] as f64 } else { 1.0 };
                        let t = if affine { self.shift[j] as f64 } else { 0.0 };
                        let (mut dot, mut abs) = (0f64, 0f64);
                        for ci in 0..c {
                            for ki in 0..self.k {
                                for kj in 0..self.k {
                                    let (iy, ix) = (oy + ki, ox + kj);
                                    if iy < self.padding || ix < self.padding {
                                        continue;
                                    }
                                    let (iy, ix) = (iy - self.padding, ix - self.padding);
                                    if iy >= h || ix >= w {
                                        continue;
                                    }
                                    let v = self.x[((bi * h + iy) * w + ix) * self.ld + ci] as f64;
                                    let wt =
                                        self.w[((j * c + ci) * self.k + ki) * self.k + kj] as f64;
                                    dot += s * wt * v;
                                    abs += (s * wt * v).abs();
                                }
                            }
                        }
                        let bias = s * self.bias[j] as f64 + t;
                        let y = dot + bias;
                        let y = match act {
                            Activation::None => y,
                            Activation::Relu => y.max(0.0),
                            Activation::PRelu(a) => {
                                if y < 0.0 {
                                    a as f64 * y
                                } else {
                                    y
                                }
                            }
                            Activation::Gelu => unreachable!("the convolutions here have no GELU"),
                        };
                        out.push((y, abs, bias.abs()));
                    }
                }
            }
        }
        out
    }

    /// Checks `got` element by element against the f64 reference with the bound of the module comment, `u`
    /// the relative rounding of the GEMM inputs (bf16, or 0 for fp32). Returns the largest error.
    fn check(&self, name: &str, got: &[f32], affine: bool, act: Activation, u: f64) -> f64 {
        let (_, _, _, c) = self.dims;
        let k = (c * self.k * self.k) as f64;
        let reference = self.reference(affine, act);
        assert_eq!(got.len(), reference.len());
        let mut worst = 0f64;
        for (i, (&g, &(y, s, b))) in got.iter().zip(&reference).enumerate() {
            let bound = (2.0 * u + u * u + (k + 4.0) * U_F32) * s + 4.0 * U_F32 * (b + y.abs());
            let err = (g as f64 - y).abs();
            assert!(
                err <= bound,
                "{name}: element {i}: {g} vs {y} (error {err:.3e} > bound {bound:.3e})"
            );
            worst = worst.max(err);
        }
        worst
    }
}

/// The shapes the model runs (3×3 "same" on 64/32 channels, 1×1 from and to the embedding, the head's
/// 9·D-wide first layer at a smaller D) and awkward ones: K not a multiple of 32 (C = 3), positions not a
/// multiple of 16, batches, a non-square map, padding wider than needed, a kernel that shrinks the map.
/// ((B, H, W, C), O, k, padding).
type Shape = ((usize, usize, usize, usize), usize, usize, usize);

const SHAPES: [Shape; 8] = [
    ((1, 16, 16, 64), 32, 3, 1),
    ((1, 16, 16, 32), 64, 3, 1),
    ((1, 16, 16, 96), 64, 1, 0),
    ((2, 8, 8, 160), 40, 3, 1),
    ((2, 5, 7, 3), 17, 3, 1),
    ((1, 6, 3, 20), 33, 3, 2),
    ((3, 7, 6, 12), 5, 3, 0),
    ((1, 9, 9, 40), 16, 5, 2),
];

#[test]
fn amx_conv_matches_f64_within_the_bf16_bound() {
    if !amx_or_skip("amx_conv_matches_f64_within_the_bf16_bound") {
        return;
    }
    for (n, &(dims, o, k, pad)) in SHAPES.iter().enumerate() {
        let p = Problem::random(dims, o, k, pad, 100 + n as u64);
        for (affine, act) in [
            (false, Activation::None),
            (true, Activation::Relu),
            (false, Activation::PRelu(0.25)),
        ] {
            let conv = p.conv(Backend::Bf16, affine);
            assert_eq!(conv.backend(), Backend::Bf16);
            let name = format!("amx {dims:?} → {o}, k{k} p{pad}, affine {affine}, {act:?}");
            let worst = p.check(&name, &p.run(&conv, act), affine, act, U_BF16);
            // Inputs are not bf16-representable, so an AMX result equal to f64 everywhere would mean the
            // f32 path ran.
            assert!(
                worst > 1e-6,
                "{name}: no bf16 rounding visible ({worst:.2e})"
            );
        }
    }
}

#[test]
fn fp32_fallback_conv_matches_f64() {
    for (n, &(dims, o, k, pad)) in SHAPES.iter().enumerate() {
        let p = Problem::random(dims, o, k, pad, 200 + n as u64);
        for (affine, act) in [
            (false, Activation::None),
            (true, Activation::Relu),
            (true, Activation::PRelu(0.5)),
        ] {
            let conv = p.conv(Backend::Fp32, affine);
            assert_eq!(conv.backend(), Backend::Fp32);
            let name = format!("fp32 {dims:?} → {o}, k{k} p{pad}, affine {affine}, {act:?}");
            p.check(&name, &p.run(&conv, act), affine, act, 0.0);
        }
    }
}

#[test]
fn conv_shape_errors_say_what_was_expected() {
    let p = Problem::random((1, 4, 4, 8), 4, 3, 1, 7);
    let conv = p.conv(Backend::Fp32, false);
    let mut short = vec![0f32; 3];
    let e = conv
        .forward(p.map(), &mut short, Activation::None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("16 positions × 4 channels"), "{e}");
    let wrong = Map::new(&p.x, (1, 4, 4, 7));
    let mut out = vec![0f32; 64];
    let e = conv
        .forward(wrong, &mut out, Activation::None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("7 channels"), "{e}");
    let e = Conv::new(Backend::Fp32, &p.w[1..], (4, 8, 3, 3), &p.bias, 1, None)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("weight of 287"), "{e}");
}

/// Seeded values for every parameter a builder registers (in name order, so the same seed gives the same
/// weights), as plain tensors: what a loaded checkpoint gives, so the layers see frozen weights.
/// BatchNorm statistics and affine parameters get values away from their identity initialisation so that
/// folding them is tested.
fn seeded_tensors(seed: u64, register: impl FnOnce(VarBuilder)) -> HashMap<String, Tensor> {
    let varmap = VarMap::new();
    register(VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu));
    let data = varmap.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    names
        .into_iter()
        .map(|name| {
            let t = data[name].as_tensor();
            let n = t.elem_count();
            let values = if t.dtype() != DType::F32 {
                return (name.clone(), t.detach());
            } else if name.ends_with("running_var") {
                uniform(&mut rng, n, 0.5, 2.0)
            } else if name.ends_with("running_mean") {
                uniform(&mut rng, n, -0.3, 0.3)
            } else if name.contains("act.weight") {
                uniform(&mut rng, n, 0.1, 0.4)
            } else {
                // Keep each layer's scale (PyTorch-style fan-in init), jitter it.
                let bound = t
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                let bound = if bound > 0.0 { bound } else { 0.1 };
                uniform(&mut rng, n, -bound, bound)
                    .into_iter()
                    .map(|v| {
                        if name.ends_with(".1.weight") {
                            1.0 + v
                        } else {
                            v
                        }
                    })
                    .collect()
            };
            let tensor = Tensor::from_vec(values, t.shape(), &Device::Cpu).unwrap();
            (name.clone(), tensor)
        })
        .collect()
}

fn vb(tensors: &HashMap<String, Tensor>) -> VarBuilder<'static> {
    VarBuilder::from_tensors(tensors.clone(), DType::F32, &Device::Cpu)
}

fn tokens(b: usize, l: usize, d: usize, seed: u64) -> Tensor {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Tensor::from_vec(
        uniform(&mut rng, b * l * d, -2.0, 2.0),
        (b, l, d),
        &Device::Cpu,
    )
    .unwrap()
}

/// (max |a − b| / max |b|, ‖a − b‖ / ‖b‖).
fn errors(a: &Tensor, b: &Tensor) -> (f64, f64) {
    let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
    let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
    let (mut max_d, mut max_b, mut sd, mut sb) = (0f64, 0f64, 0f64, 0f64);
    for (&x, &y) in a.iter().zip(&b) {
        let d = (x as f64 - y as f64).abs();
        max_d = max_d.max(d);
        max_b = max_b.max((y as f64).abs());
        sd += d * d;
        sb += (y as f64) * (y as f64);
    }
    (max_d / max_b, (sd / sb).sqrt())
}

/// The paper's DCP block shape: 768-wide tokens of a 16 × 16 search map, 64 channels.
const DCP: (usize, usize, usize) = (768, 64, 16);
/// GEMMs on the longest chain of a DCP block: conv0, the fusion's 1×1, three clue blocks of three, conv4.
const DCP_CHAIN: f64 = 12.0;

fn dcp_tensors() -> HashMap<String, Tensor> {
    let (d, c, _) = DCP;
    seeded_tensors(11, |vb| {
        DcpBlock::new(d, c, Kernels::Fused, vb).unwrap();
    })
}

#[test]
fn packed_dcp_block_matches_the_per_layer_ops() {
    let (d, c, s) = DCP;
    let weights = dcp_tensors();
    let block = DcpBlock::new(d, c, Kernels::Fused, vb(&weights)).unwrap();
    let x = tokens(2, s * s, d, 12);
    let expect = block.forward_tokens(&x).unwrap();
    // The fallback: the same position-major code in f32.
    let fp32 = block
        .pack(Backend::Fp32)
        .unwrap()
        .forward_tokens(&x)
        .unwrap();
    let (max_rel, frob) = errors(&fp32, &expect);
    eprintln!("packed DCP fp32: max {max_rel:.2e}, Frobenius {frob:.2e}");
    assert!(
        max_rel < 1e-4 && frob < 1e-5,
        "fp32 packed DCP: {max_rel:.2e} / {frob:.2e}"
    );
    if !amx_or_skip("packed_dcp_block_matches_the_per_layer_ops (bf16 part)") {
        return;
    }
    let bf16 = block
        .pack(Backend::Bf16)
        .unwrap()
        .forward_tokens(&x)
        .unwrap();
    let (max_rel, frob) = errors(&bf16, &expect);
    let bound = DCP_CHAIN * (2.0f64 / 3.0).sqrt() * U_BF16;
    eprintln!("packed DCP bf16: max {max_rel:.2e}, Frobenius {frob:.2e} (bound {bound:.2e})");
    assert!(
        frob < bound,
        "bf16 packed DCP: Frobenius {frob:.2e} ≥ {bound:.2e}"
    );
    assert!(frob > 1e-5, "bf16 packed DCP: no bf16 rounding visible");
    // The model's bf16 block, frozen, takes the packed path; a gradient-tracking input does not.
    let options = ModelOptions {
        kernels: Kernels::Fused,
        precision: Precision::Bf16,
    };
    let built = DcpBlock::with_options(d, c, options, vb(&weights))
        .unwrap()
        .freeze()
        .unwrap();
    let ys = built.forward_tokens(&x).unwrap();
    assert_eq!(
        errors(&ys, &bf16).0,
        0.0,
        "bf16 block did not take the packed path"
    );
    let var = candle_core::Var::from_tensor(&x).unwrap();
    let ys = built.forward_tokens(var.as_tensor()).unwrap();
    assert_eq!(
        errors(&ys, &expect).0,
        0.0,
        "a gradient-tracking input took the packed path"
    );
}

/// The paper head's structure (four conv-BN-ReLU layers halving the channels, a 1×1 score layer) at a smaller
/// width, so the f32 reference stays quick: D = 192 tokens of a 16 × 16 map, 64 channels.
const HEAD: (usize, usize, usize) = (192, 64, 16);
/// GEMMs on a tower: four 3×3 layers (the 1×1 score layer is f32).
const HEAD_CHAIN: f64 = 4.0;

#[test]
fn packed_head_matches_the_per_layer_ops() {
    let (d, c, s) = HEAD;
    let image = 16 * s;
    let weights = seeded_tensors(21, |vb| {
        CornerHead::new(d, c, s, image, Kernels::Fused, vb).unwrap();
    });
    let head = CornerHead::new(d, c, s, image, Kernels::Fused, vb(&weights)).unwrap();
    let x = tokens(2, s * s, d, 22);
    let expect = head.forward_tokens(&x, BatchNormMode::Eval).unwrap();
    let check = |name: &str, (tl, br): (Tensor, Tensor), max_bound: f64, frob_bound: f64| {
        for (which, got, want) in [
            ("tl", &tl, &expect.score_map_tl),
            ("br", &br, &expect.score_map_br),
        ] {
            assert_eq!(got.dims(), want.dims());
            let (max_rel, frob) = errors(got, want);
            eprintln!("packed head {name} {which}: max {max_rel:.2e}, Frobenius {frob:.2e}");
            assert!(
                max_rel < max_bound && frob < frob_bound,
                "packed head {name} {which}: {max_rel:.2e} / {frob:.2e}"
            );
            if name == "bf16" {
                assert!(frob > 1e-6, "bf16 packed head: no bf16 rounding visible");
            }
        }
    };
    let packed = head.pack(Backend::Fp32).unwrap();
    check("fp32", packed.score_maps(&x).unwrap(), 1e-4, 1e-5);
    if !amx_or_skip("packed_head_matches_the_per_layer_ops (bf16 part)") {
        return;
    }
    let bound = HEAD_CHAIN * (2.0f64 / 3.0).sqrt() * U_BF16;
    let packed = head.pack(Backend::Bf16).unwrap();
    check("bf16", packed.score_maps(&x).unwrap(), 1.0, bound);
    // The bf16 head, frozen, takes the packed path in Eval mode only.
    let options = ModelOptions {
        kernels: Kernels::Fused,
        precision: Precision::Bf16,
    };
    let built = CornerHead::with_options(d, c, s, image, options, vb(&weights))
        .unwrap()
        .freeze()
        .unwrap();
    let ours = built.forward_tokens(&x, BatchNormMode::Eval).unwrap();
    let (tl, _) = packed.score_maps(&x).unwrap();
    assert_eq!(
        errors(&ours.score_map_tl, &tl).0,
        0.0,
        "bf16 head did not take the packed path"
    );
    let train = built.forward_tokens(&x, BatchNormMode::Train).unwrap();
    let reference = head.forward_tokens(&x, BatchNormMode::Train).unwrap();
    assert_eq!(
        errors(&train.score_map_tl, &reference.score_map_tl).0,
        0.0,
        "training-mode BatchNorm took the packed path"
    );
}

/// im2row writes rows in tap-sized pieces (`RowBlock::write_row_segment`); a piece off the tile grid is an
/// error that names the rule, on both backends, and a piece that ends at K may be short.
#[test]
fn row_segments_must_start_and_end_on_tiles() {
    let backends: &[Backend] = if detect::available() {
        &[Backend::Bf16, Backend::Fp32]
    } else {
        &[Backend::Fp32]
    };
    for &backend in backends {
        let mut a = amx::PackedA::new(backend, 3, 80).unwrap();
        let mut blocks = a.row_blocks_mut();
        let block = &mut blocks[0];
        block.write_row_segment(1, 32, &[1.0; 32]).unwrap();
        block.write_row_segment(1, 64, &[2.0; 16]).unwrap();
        for (k0, len) in [(16, 32), (32, 20), (64, 32)] {
            let e = block
                .write_row_segment(1, k0, &vec![0.0; len])
                .unwrap_err()
                .to_string();
            assert!(e.contains("multiples of 32"), "{}: {e}", backend.name());
        }
        drop(blocks);
        let row = a.row(1).unwrap();
        assert_eq!(&row[32..64], &[1.0; 32][..]);
        assert_eq!(&row[64..], &[2.0; 16][..]);
    }
}
