//! Each fused differentiable op of `dcpt_model::autograd` against candle's composed ops: the forward values
//! and the gradient of `Σ out·R` (R random) with respect to every input.

use candle_core::{Device, Tensor, Var, D};
use dcpt_model::autograd;

fn randn(shape: &[usize], seed: u64) -> Tensor {
    let n: usize = shape.iter().product();
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let v: Vec<f32> = (0..n)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn var(shape: &[usize], seed: u64) -> Var {
    Var::from_tensor(&randn(shape, seed)).unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

fn max_abs(a: &Tensor) -> f32 {
    a.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// Compares outputs and the gradients of `Σ out·R` for every var.
fn check(name: &str, ours: &Tensor, theirs: &Tensor, vars: &[&Var], rel: f32) {
    let scale = max_abs(theirs).max(1.0);
    let diff = max_abs_diff(ours, theirs);
    assert!(
        diff <= rel * scale,
        "{name} forward: diff {diff} (scale {scale})"
    );
    let r = randn(ours.dims(), 99);
    let g1 = (ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let g2 = (theirs * &r)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    for (i, v) in vars.iter().enumerate() {
        let a = g1
            .get(v)
            .unwrap_or_else(|| panic!("{name}: no gradient for input {i}"));
        let b = g2.get(v).expect("reference gradient");
        let scale = max_abs(b).max(1.0);
        let diff = max_abs_diff(a, b);
        assert!(
            diff <= rel * scale,
            "{name} grad {i}: diff {diff} (scale {scale})"
        );
    }
}

#[test]
fn linear_matches_candle() {
    let (x, w, b) = (var(&[3, 37, 29], 1), var(&[45, 29], 2), var(&[45], 3));
    let ours = autograd::linear(&x, &w, &b).unwrap();
    let theirs = x
        .broadcast_matmul(&w.t().unwrap())
        .unwrap()
        .broadcast_add(&b)
        .unwrap();
    check("linear", &ours, &theirs, &[&x, &w, &b], 1e-5);
}

#[test]
fn frozen_inputs_get_no_gradient() {
    let x = var(&[2, 5, 7], 1);
    let w = randn(&[4, 7], 2);
    let b = randn(&[4], 3);
    let grads = autograd::linear(&x, &w, &b)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    assert!(grads.get(&x).is_some());
    assert!(grads.get(&w).is_none() && grads.get(&b).is_none());
}

#[test]
fn layer_norm_matches_candle() {
    let x = Var::from_tensor(
        &(randn(&[2, 33, 70], 4) * 3.0)
            .unwrap()
            .affine(1.0, 0.5)
            .unwrap(),
    )
    .unwrap();
    let (w, b) = (var(&[70], 5), var(&[70], 6));
    let ours = autograd::layer_norm(&x, &w, &b, 1e-6).unwrap();
    let theirs = candle_nn::ops::layer_norm_slow(&x, &w, &b, 1e-6).unwrap();
    check("layer_norm", &ours, &theirs, &[&x, &w, &b], 1e-4);
}

#[test]
fn attention_matches_candle() {
    let (b, n, heads, hd) = (2, 19, 3, 8);
    let d = heads * hd;
    let qkv = Var::from_tensor(&(randn(&[b, n, 3 * d], 7) * 2.0).unwrap()).unwrap();
    let scale = (hd as f64).powf(-0.5);
    let ours = autograd::attention(&qkv, heads, scale as f32).unwrap();
    let t = qkv
        .reshape((b, n, 3, heads, hd))
        .unwrap()
        .permute((2, 0, 3, 1, 4))
        .unwrap();
    let q = (t.get(0).unwrap() * scale).unwrap().contiguous().unwrap();
    let k = t.get(1).unwrap().contiguous().unwrap();
    let v = t.get(2).unwrap().contiguous().unwrap();
    let p = candle_nn::ops::softmax(&q.matmul(&k.t().unwrap()).unwrap(), D::Minus1).unwrap();
    let theirs = p
        .matmul(&v)
        .unwrap()
        .transpose(1, 2)
        .unwrap()
        .reshape((b, n, d))
        .unwrap();
    check("attention", &ours, &theirs, &[&qkv], 1e-5);
}

#[test]
fn gelu_and_prelu_match_candle() {
    let x = Var::from_tensor(&(randn(&[4, 1000], 8) * 6.0).unwrap()).unwrap();
    check(
        "gelu",
        &autograd::gelu(&x).unwrap(),
        &x.gelu_erf().unwrap(),
        &[&x],
        1e-5,
    );
    let a = Var::from_tensor(&Tensor::new(&[0.3f32], &Device::Cpu).unwrap()).unwrap();
    let theirs =
        (x.relu().unwrap() - x.neg().unwrap().relu().unwrap().broadcast_mul(&a).unwrap()).unwrap();
    check(
        "prelu",
        &autograd::prelu(&x, &a).unwrap(),
        &theirs,
        &[&x, &a],
        1e-5,
    );
}

#[test]
fn residual_add_matches_candle() {
    let (x, y) = (var(&[3, 5, 6], 9), var(&[3, 5, 6], 10));
    let s = Tensor::new(&[0.0f32, 1.25, 2.0], &Device::Cpu)
        .unwrap()
        .reshape((3, 1, 1))
        .unwrap();
    let theirs = (x.as_tensor() + y.broadcast_mul(&s).unwrap()).unwrap();
    check(
        "scaled add",
        &autograd::residual_add(&x, &y, Some(&s)).unwrap(),
        &theirs,
        &[&x, &y],
        1e-6,
    );
    let theirs = (x.as_tensor() + y.as_tensor()).unwrap();
    check(
        "add",
        &autograd::residual_add(&x, &y, None).unwrap(),
        &theirs,
        &[&x, &y],
        1e-6,
    );
}

#[test]
fn conv2d_matches_candle() {
    // (candle's own conv backward needs an exact fit for stride 2, hence 8×8 with a 2×2 kernel there)
    for (k, stride, padding, seed) in [(3, 1, 1, 11), (1, 1, 0, 12), (2, 2, 0, 13), (3, 1, 0, 14)] {
        let x = var(&[3, 5, 9 - stride + 1, 8], seed);
        let w = var(&[6, 5, k, k], seed + 100);
        let b = var(&[6], seed + 200);
        let ours = autograd::conv2d(&x, &w, &b, stride, padding).unwrap();
        let theirs = x
            .conv2d(&w, padding, stride, 1, 1)
            .unwrap()
            .broadcast_add(&b.reshape((1, 6, 1, 1)).unwrap())
            .unwrap();
        check(
            &format!("conv2d k{k} s{stride} p{padding}"),
            &ours,
            &theirs,
            &[&x, &w, &b],
            1e-4,
        );
    }
}

#[test]
fn batch_norm_relu_matches_candle_in_both_modes() {
    let x = Var::from_tensor(
        &(randn(&[3, 4, 5, 6], 15) * 2.0)
            .unwrap()
            .affine(1.0, 0.3)
            .unwrap(),
    )
    .unwrap();
    let (w, b) = (var(&[4], 16), var(&[4], 17));
    let eps = 1e-5;
    let shape = (1, 4, 1, 1);
    let composed = |mean: &Tensor, var: &Tensor| {
        let inv = (var + eps).unwrap().sqrt().unwrap().recip().unwrap();
        let scale = (inv * w.as_tensor()).unwrap();
        let shift = (b.as_tensor() - (mean * &scale).unwrap()).unwrap();
        x.broadcast_mul(&scale.reshape(shape).unwrap())
            .unwrap()
            .broadcast_add(&shift.reshape(shape).unwrap())
            .unwrap()
            .relu()
            .unwrap()
    };
    // Batch statistics, through which the gradient flows.
    let mean = x
        .mean_keepdim(0)
        .unwrap()
        .mean_keepdim(2)
        .unwrap()
        .mean_keepdim(3)
        .unwrap()
        .flatten_all()
        .unwrap();
    let centred = x.broadcast_sub(&mean.reshape(shape).unwrap()).unwrap();
    let var_b = centred
        .sqr()
        .unwrap()
        .mean_keepdim(0)
        .unwrap()
        .mean_keepdim(2)
        .unwrap()
        .mean_keepdim(3)
        .unwrap()
        .flatten_all()
        .unwrap();
    let stats = autograd::channel_stats(&x).unwrap();
    let ours = autograd::batch_norm_relu(&x, &w, &b, stats, eps, true).unwrap();
    check(
        "bn train",
        &ours,
        &composed(&mean, &var_b),
        &[&x, &w, &b],
        1e-4,
    );
    // Fixed (running) statistics.
    let rm = Tensor::new(&[0.1f32, -0.2, 0.3, 0.0], &Device::Cpu).unwrap();
    let rv = Tensor::new(&[1.5f32, 0.5, 2.0, 1.0], &Device::Cpu).unwrap();
    let stats = autograd::ChannelStats {
        mean: rm.to_vec1().unwrap(),
        var: rv.to_vec1().unwrap(),
    };
    let ours = autograd::batch_norm_relu(&x, &w, &b, stats, eps, false).unwrap();
    check("bn eval", &ours, &composed(&rm, &rv), &[&x, &w, &b], 1e-4);
}
