//! Each fused op of `dcpt_kernels::ops` against candle's composed ops while gradients flow: the forward
//! values and the gradient of `Σ out·R` (R random) with respect to every input.

mod common;

use candle_core::{Device, Tensor, Var, D};
use common::{max_abs, max_abs_diff, randn};
use dcpt_kernels::ops::{self, Activation, BatchNormInput, LinearWeight, TokenSide};
use dcpt_kernels::ops::{map_to_tokens, tokens_to_map};

fn var(shape: &[usize], seed: u64) -> Var {
    Var::from_tensor(&randn(shape, seed)).unwrap()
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
    let ours = ops::linear(&x, LinearWeight::Stored(&w), &b, Activation::None).unwrap();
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
    let grads = ops::linear(&x, LinearWeight::Stored(&w), &b, Activation::None)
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
    let ours = ops::layer_norm(&x, &w, &b, 1e-6).unwrap();
    let theirs = candle_nn::ops::layer_norm_slow(&x, &w, &b, 1e-6).unwrap();
    check("layer_norm", &ours, &theirs, &[&x, &w, &b], 1e-4);
}

#[test]
fn attention_matches_candle() {
    let (b, n, heads, hd) = (2, 19, 3, 8);
    let d = heads * hd;
    let qkv = Var::from_tensor(&(randn(&[b, n, 3 * d], 7) * 2.0).unwrap()).unwrap();
    let scale = (hd as f64).powf(-0.5);
    let ours = ops::attention(&qkv, heads, scale as f32).unwrap();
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

/// The int8 path's attention (numerators with the FMA exp, each output row divided by its sum afterwards)
/// is the f32 one to a few units in the last place, on the paper's shape (320 tokens, 12 heads of 64) and a
/// ragged one, with logits spread wide enough that the largest key dominates some rows.
#[test]
fn int8_path_attention_is_the_f32_one() {
    use dcpt_kernels::Precision;
    for (b, n, heads, hd, spread, seed) in [(1, 320, 12, 64, 1.0, 11), (2, 37, 3, 8, 4.0, 12)] {
        let qkv = (randn(&[b, n, 3 * heads * hd], seed) * spread).unwrap();
        let scale = (hd as f32).powf(-0.5);
        let f32_path = ops::attention_with(&qkv, heads, scale, Precision::Fp32).unwrap();
        let int8_path = ops::attention_with(&qkv, heads, scale, Precision::Int8).unwrap();
        let scale = max_abs(&f32_path).max(1.0);
        let diff = max_abs_diff(&int8_path, &f32_path);
        assert!(diff <= 1e-5 * scale, "{b}×{n}, {heads} heads: diff {diff}");
        assert!(
            diff > 0.0 || n < 64,
            "the two forms should differ in some last bit"
        );
    }
}

#[test]
fn gelu_and_prelu_match_candle() {
    let x = Var::from_tensor(&(randn(&[4, 1000], 8) * 6.0).unwrap()).unwrap();
    check(
        "gelu",
        &ops::gelu(&x).unwrap(),
        &x.gelu_erf().unwrap(),
        &[&x],
        1e-5,
    );
    let a = Var::from_tensor(&Tensor::new(&[0.3f32], &Device::Cpu).unwrap()).unwrap();
    let theirs =
        (x.relu().unwrap() - x.neg().unwrap().relu().unwrap().broadcast_mul(&a).unwrap()).unwrap();
    check(
        "prelu",
        &ops::prelu(&x, &a).unwrap(),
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
        &ops::residual_add(&x, &y, Some(&s)).unwrap(),
        &theirs,
        &[&x, &y],
        1e-6,
    );
    let theirs = (x.as_tensor() + y.as_tensor()).unwrap();
    check(
        "add",
        &ops::residual_add(&x, &y, None).unwrap(),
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
        let ours = ops::conv2d(&x, &w, &b, stride, padding).unwrap();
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
    let stats = ops::channel_stats(&x).unwrap();
    let ours = ops::batch_norm_relu(&x, &w, &b, stats, eps, true).unwrap();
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
    let stats = ops::ChannelStats {
        mean: rm.to_vec1().unwrap(),
        var: rv.to_vec1().unwrap(),
    };
    let ours = ops::batch_norm_relu(&x, &w, &b, stats, eps, false).unwrap();
    check("bn eval", &ours, &composed(&rm, &rv), &[&x, &w, &b], 1e-4);
}

#[test]
fn linear_epilogues_and_transposed_weights_keep_their_gradients() {
    let (x, w, b) = (var(&[2, 9, 13], 21), var(&[11, 13], 22), var(&[11], 23));
    let reference = x
        .broadcast_matmul(&w.t().unwrap())
        .unwrap()
        .broadcast_add(&b)
        .unwrap();
    // GELU asked for while gradients flow: the op runs plain and a differentiable GELU follows.
    let ours = ops::linear(&x, LinearWeight::Stored(&w), &b, Activation::Gelu).unwrap();
    check(
        "linear+gelu",
        &ours,
        &reference.gelu_erf().unwrap(),
        &[&x, &w, &b],
        1e-5,
    );
    let r = var(&[2, 9, 11], 24);
    let ours = ops::linear_residual(&x, LinearWeight::Stored(&w), &b, &r).unwrap();
    let theirs = (r.as_tensor() + &reference).unwrap();
    check("linear+residual", &ours, &theirs, &[&x, &w, &b, &r], 1e-5);
    // A frozen weight given transposed: the input gradient still flows.
    let wt = w.as_tensor().t().unwrap().contiguous().unwrap().detach();
    let ours = ops::linear(&x, LinearWeight::Transposed(&wt), &b, Activation::None).unwrap();
    let theirs = x
        .broadcast_matmul(&w.as_tensor().detach().t().unwrap())
        .unwrap()
        .broadcast_add(&b)
        .unwrap();
    check("linear, transposed weight", &ours, &theirs, &[&x, &b], 1e-5);
}

#[test]
fn pointwise_tokens_match_candle_on_both_sides() {
    let tokens = var(&[2, 16, 6], 31);
    let map = var(&[2, 6, 4, 4], 32);
    let (w, b) = (var(&[5, 6, 1, 1], 33), var(&[5], 34));
    let conv = |m: &Tensor| {
        m.conv2d(&w, 0, 1, 1, 1)
            .unwrap()
            .broadcast_add(&b.reshape((1, 5, 1, 1)).unwrap())
            .unwrap()
    };
    let ours = ops::pointwise_tokens(&tokens, &w, &b, TokenSide::Input).unwrap();
    let theirs = conv(&tokens_to_map(&tokens).unwrap().contiguous().unwrap());
    check("t2f+conv1x1", &ours, &theirs, &[&tokens, &w, &b], 1e-5);
    let ours = ops::pointwise_tokens(&map, &w, &b, TokenSide::Output).unwrap();
    let theirs = map_to_tokens(&conv(&map)).unwrap();
    check("conv1x1+f2t", &ours, &theirs, &[&map, &w, &b], 1e-5);
}

#[test]
fn conv_compositions_match_candle_while_training() {
    let x = var(&[2, 4, 7, 6], 41);
    let (w, b) = (var(&[5, 4, 3, 3], 42), var(&[5], 43));
    let slope = Var::from_tensor(&Tensor::new(&[0.2f32], &Device::Cpu).unwrap()).unwrap();
    let conv = x
        .conv2d(&w, 1, 1, 1, 1)
        .unwrap()
        .broadcast_add(&b.reshape((1, 5, 1, 1)).unwrap())
        .unwrap();
    let prelu = (conv.relu().unwrap()
        - conv
            .neg()
            .unwrap()
            .relu()
            .unwrap()
            .broadcast_mul(&slope)
            .unwrap())
    .unwrap();
    let ours = ops::conv2d_prelu(&x, &w, &b, &slope, 1, 1).unwrap();
    check("conv+prelu", &ours, &prelu, &[&x, &w, &b, &slope], 1e-4);
    // Running statistics with a gradient flowing: not folded, the differentiable BatchNorm+ReLU follows.
    let (g, beta) = (var(&[5], 44), var(&[5], 45));
    let rm = Tensor::new(&[0.1f32, -0.2, 0.3, 0.0, 0.05], &Device::Cpu).unwrap();
    let rv = Tensor::new(&[1.5f32, 0.5, 2.0, 1.0, 0.7], &Device::Cpu).unwrap();
    let bn = BatchNormInput {
        weight: &g,
        bias: &beta,
        running_mean: &rm,
        running_var: &rv,
        eps: 1e-5,
        batch_stats: false,
    };
    let (ours, stats) = ops::conv2d_bn_relu(&x, &w, &b, 1, 1, bn).unwrap();
    assert!(
        stats.is_none(),
        "running statistics are not batch statistics"
    );
    let scale = ((&rv + 1e-5).unwrap().sqrt().unwrap().recip().unwrap() * g.as_tensor()).unwrap();
    let shift = (beta.as_tensor() - (&rm * &scale).unwrap()).unwrap();
    let theirs = conv
        .broadcast_mul(&scale.reshape((1, 5, 1, 1)).unwrap())
        .unwrap()
        .broadcast_add(&shift.reshape((1, 5, 1, 1)).unwrap())
        .unwrap()
        .relu()
        .unwrap();
    check(
        "conv+bn(running)+relu",
        &ours,
        &theirs,
        &[&x, &w, &b, &g, &beta],
        1e-4,
    );
}

#[test]
fn gfa_mix_and_injection_match_candle() {
    let (b, lz, lx, d) = (2, 4, 9, 6);
    let p = var(&[b, lx, d], 51);
    let q = var(&[b, lx, d], 52);
    let logit = Var::from_tensor(&Tensor::new(&[0.4f32], &Device::Cpu).unwrap()).unwrap();
    let g = candle_nn::ops::sigmoid(&logit).unwrap();
    let theirs = (p.broadcast_mul(&g.affine(-1.0, 1.0).unwrap()).unwrap()
        + q.broadcast_mul(&g).unwrap())
    .unwrap();
    let ours = ops::sigmoid_mix(&p, &q, &logit).unwrap();
    check("prompt mix", &ours, &theirs, &[&p, &q, &logit], 1e-5);

    let h = var(&[b, lz + lx, d], 53);
    let gate = Var::from_tensor(&(randn(&[lx], 54) * 3.0).unwrap()).unwrap();
    let inject = |weighed: &Tensor| {
        let search = (h.narrow(1, lz, lx).unwrap() + weighed).unwrap();
        Tensor::cat(&[&h.narrow(1, 0, lz).unwrap(), &search], 1).unwrap()
    };
    let f = candle_nn::ops::sigmoid(&gate)
        .unwrap()
        .reshape((1, lx, 1))
        .unwrap();
    let theirs = inject(&p.broadcast_mul(&f).unwrap());
    let ours = ops::add_gated_tokens(&h, lz, &p, Some(&gate)).unwrap();
    check("gated injection", &ours, &theirs, &[&h, &p, &gate], 1e-5);
    let ours = ops::add_gated_tokens(&h, lz, &p, None).unwrap();
    check("injection", &ours, &inject(p.as_tensor()), &[&h, &p], 1e-5);
}
