//! The fast inference kernels against candle's own ops, piece by piece and for the whole model, and the
//! training path: with variables in play the kernels must step aside so that gradients flow.
//! One test function, since switching the kernels off is process-wide.

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use common::{config, max_abs, max_abs_diff};
use dcpt_model::checkpoint::fresh_varmap_model;
use dcpt_model::kernels::{self, Epilogue, TokenSide};
use dcpt_model::ops::{map_to_tokens, tokens_to_map, Linear};
use dcpt_model::Dcpt;

fn close(name: &str, ours: &Tensor, theirs: &Tensor, rel: f32) {
    let diff = max_abs_diff(ours, theirs);
    let scale = max_abs(theirs).max(1.0);
    assert!(
        diff <= rel * scale,
        "{name}: max abs diff {diff} (scale {scale})"
    );
}

fn randn(shape: &[usize], seed: u64) -> Tensor {
    // Deterministic pseudo-random values without depending on candle's RNG state.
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

#[test]
fn fast_kernels_match_candle_and_leave_training_alone() {
    let dev = Device::Cpu;
    kernels::set_enabled(true);

    // Linear with each epilogue and with a fused residual (odd sizes: tails of every vector loop).
    let x = randn(&[2, 37, 29], 1);
    let w = randn(&[45, 29], 2);
    let b = randn(&[45], 3);
    let reference = x
        .broadcast_matmul(&w.t().unwrap())
        .unwrap()
        .broadcast_add(&b)
        .unwrap();
    close(
        "linear",
        &kernels::linear(&x, &w, Some(&b), Epilogue::None).unwrap(),
        &reference,
        1e-5,
    );
    close(
        "linear+gelu",
        &kernels::linear(&x, &w, Some(&b), Epilogue::Gelu).unwrap(),
        &reference.gelu_erf().unwrap(),
        1e-5,
    );
    close(
        "linear+relu",
        &kernels::linear(&x, &w, Some(&b), Epilogue::Relu).unwrap(),
        &reference.relu().unwrap(),
        1e-5,
    );
    let residual = randn(&[2, 37, 45], 4);
    close(
        "linear+residual",
        &kernels::linear_residual(&x, &w, Some(&b), &residual).unwrap(),
        &(&residual + &reference).unwrap(),
        1e-5,
    );

    // Attention straight from qkv against the permute/matmul/softmax form.
    let (bsz, n, heads, hd) = (2, 19, 3, 8);
    let d = heads * hd;
    let qkv = randn(&[bsz, n, 3 * d], 5);
    let scale = (hd as f64).powf(-0.5);
    let parts = qkv
        .reshape((bsz, n, 3, heads, hd))
        .unwrap()
        .permute((2, 0, 3, 1, 4))
        .unwrap();
    let q = (parts.get(0).unwrap() * scale)
        .unwrap()
        .contiguous()
        .unwrap();
    let k = parts.get(1).unwrap().contiguous().unwrap();
    let v = parts.get(2).unwrap().contiguous().unwrap();
    let wts = candle_nn::ops::softmax_last_dim(&q.matmul(&k.t().unwrap()).unwrap()).unwrap();
    let expect = wts
        .matmul(&v)
        .unwrap()
        .transpose(1, 2)
        .unwrap()
        .reshape((bsz, n, d))
        .unwrap();
    close(
        "attention",
        &kernels::attention(&qkv, heads, scale as f32).unwrap(),
        &expect,
        1e-5,
    );

    // Convolutions: 3×3 padded, strided, and 1×1, with PReLU.
    let img = randn(&[2, 5, 9, 9], 6);
    for (k, stride, pad) in [(3, 1, 1), (3, 2, 1), (1, 1, 0), (4, 4, 0)] {
        let w = randn(&[7, 5, k, k], 7);
        let b = randn(&[7], 8);
        let expect = img
            .conv2d(&w, pad, stride, 1, 1)
            .unwrap()
            .broadcast_add(&b.reshape((1, 7, 1, 1)).unwrap())
            .unwrap();
        close(
            &format!("conv {k}x{k} s{stride} p{pad}"),
            &kernels::conv2d(&img, &w, &b, stride, pad, Epilogue::None).unwrap(),
            &expect,
            1e-5,
        );
        let prelu = (expect.relu().unwrap()
            - (expect.neg().unwrap().relu().unwrap() * 0.25).unwrap())
        .unwrap();
        close(
            "conv+prelu",
            &kernels::conv2d(&img, &w, &b, stride, pad, Epilogue::PRelu(0.25)).unwrap(),
            &prelu,
            1e-5,
        );
    }

    // 1×1 convolutions with t2f / f2t folded in.
    let tokens = randn(&[2, 16, 6], 9);
    let w = randn(&[5, 6, 1, 1], 10);
    let b = randn(&[5], 11);
    let conv = |m: &Tensor, w: &Tensor, b: &Tensor| {
        let o = w.dim(0).unwrap();
        m.conv2d(w, 0, 1, 1, 1)
            .unwrap()
            .broadcast_add(&b.reshape((1, o, 1, 1)).unwrap())
            .unwrap()
    };
    close(
        "t2f+conv1x1",
        &kernels::pointwise_tokens(&tokens, &w, &b, TokenSide::Input).unwrap(),
        &conv(
            &tokens_to_map(&tokens).unwrap().contiguous().unwrap(),
            &w,
            &b,
        ),
        1e-5,
    );
    let map = randn(&[2, 6, 4, 4], 12);
    close(
        "conv1x1+f2t",
        &kernels::pointwise_tokens(&map, &w, &b, TokenSide::Output).unwrap(),
        &map_to_tokens(&conv(&map, &w, &b)).unwrap(),
        1e-5,
    );

    // LayerNorm against candle's.
    let x = randn(&[3, 7, 50], 13);
    let g = randn(&[50], 14);
    let beta = randn(&[50], 15);
    close(
        "layer_norm",
        &kernels::layer_norm(&x, &g, &beta, 1e-6).unwrap(),
        &candle_nn::ops::layer_norm_slow(&x, &g, &beta, 1e-6).unwrap(),
        1e-5,
    );

    // The whole prompted model, fast kernels on and off.
    let cfg = config("tiny.toml").model;
    let (varmap, _) = fresh_varmap_model(&cfg, &dev).unwrap();
    let tensors: HashMap<String, Tensor> = varmap
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect();
    let model = Dcpt::new(&cfg, VarBuilder::from_tensors(tensors, DType::F32, &dev)).unwrap();
    let z = randn(&[2, 3, cfg.template_size, cfg.template_size], 16);
    let s = randn(&[2, 3, cfg.search_size, cfg.search_size], 17);
    let fast = model.forward(&z, &s).unwrap();
    kernels::set_enabled(false);
    let plain = model.forward(&z, &s).unwrap();
    kernels::set_enabled(true);
    close(
        "model backbone_out",
        &fast.backbone_out,
        &plain.backbone_out,
        1e-4,
    );
    close(
        "model pred_boxes",
        &fast.pred_boxes,
        &plain.pred_boxes,
        1e-5,
    );
    close(
        "model score_map_tl",
        &fast.score_map_tl,
        &plain.score_map_tl,
        1e-4,
    );

    // Training: a variable weight keeps the op graph, and its gradient matches the plain path's.
    let wv = Var::from_tensor(&randn(&[45, 29], 2)).unwrap();
    let lin = Linear::new(wv.as_tensor().clone(), Some(randn(&[45], 3)));
    let x = randn(&[2, 37, 29], 1);
    let y = lin.forward_act(&x, Epilogue::Gelu).unwrap();
    assert!(y.track_op(), "a variable's output must track its op");
    let grad = y.sum_all().unwrap().backward().unwrap();
    let g_fast = grad
        .get(wv.as_tensor())
        .expect("gradient for the weight")
        .clone();
    kernels::set_enabled(false);
    let y = lin.forward_act(&x, Epilogue::Gelu).unwrap();
    let grad = y.sum_all().unwrap().backward().unwrap();
    kernels::set_enabled(true);
    close(
        "linear gradient",
        &g_fast,
        grad.get(wv.as_tensor()).unwrap(),
        1e-6,
    );
}
