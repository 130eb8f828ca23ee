//! The fused ops at inference (no gradient: their epilogues fused in) against candle's composed ops, piece by
//! piece, and the whole model built on `Kernels::Fused` against the same weights on `Kernels::Candle`.

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use common::{config, max_abs, max_abs_diff, randn};
use dcpt_kernels::ops::{self as fused, Activation, BatchNormInput, LinearWeight, TokenSide};
use dcpt_kernels::ops::{map_to_tokens, tokens_to_map};
use dcpt_model::checkpoint::fresh_varmap_model_seeded;
use dcpt_model::{Dcpt, Kernels};

fn close(name: &str, ours: &Tensor, theirs: &Tensor, rel: f32) {
    let diff = max_abs_diff(ours, theirs);
    let scale = max_abs(theirs).max(1.0);
    assert!(
        diff <= rel * scale,
        "{name}: max abs diff {diff} (scale {scale})"
    );
}

#[test]
fn inference_epilogues_match_candle() {
    let dev = Device::Cpu;
    // Linear with each epilogue and with a fused residual (odd sizes: tails of every vector loop).
    let x = randn(&[2, 37, 29], 1);
    let w = randn(&[45, 29], 2);
    let b = randn(&[45], 3);
    let wt = w.t().unwrap().contiguous().unwrap();
    let reference = x
        .broadcast_matmul(&w.t().unwrap())
        .unwrap()
        .broadcast_add(&b)
        .unwrap();
    close(
        "linear",
        &fused::linear(&x, LinearWeight::Stored(&w), &b, Activation::None).unwrap(),
        &reference,
        1e-5,
    );
    close(
        "linear+gelu",
        &fused::linear(&x, LinearWeight::Transposed(&wt), &b, Activation::Gelu).unwrap(),
        &reference.gelu_erf().unwrap(),
        1e-5,
    );
    close(
        "linear+relu",
        &fused::linear(&x, LinearWeight::Stored(&w), &b, Activation::Relu).unwrap(),
        &reference.relu().unwrap(),
        1e-5,
    );
    let residual = randn(&[2, 37, 45], 4);
    close(
        "linear+residual",
        &fused::linear_residual(&x, LinearWeight::Transposed(&wt), &b, &residual).unwrap(),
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
        &fused::attention(&qkv, heads, scale as f32).unwrap(),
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
            &fused::conv2d(&img, &w, &b, stride, pad).unwrap(),
            &expect,
            1e-5,
        );
        let prelu = (expect.relu().unwrap()
            - (expect.neg().unwrap().relu().unwrap() * 0.25).unwrap())
        .unwrap();
        close(
            "conv+prelu",
            &fused::conv2d_prelu(
                &img,
                &w,
                &b,
                &Tensor::new(&[0.25f32], &dev).unwrap(),
                stride,
                pad,
            )
            .unwrap(),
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
        &fused::pointwise_tokens(&tokens, &w, &b, TokenSide::Input).unwrap(),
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
        &fused::pointwise_tokens(&map, &w, &b, TokenSide::Output).unwrap(),
        &map_to_tokens(&conv(&map, &w, &b)).unwrap(),
        1e-5,
    );

    // LayerNorm against candle's.
    let x = randn(&[3, 7, 50], 13);
    let g = randn(&[50], 14);
    let beta = randn(&[50], 15);
    close(
        "layer_norm",
        &fused::layer_norm(&x, &g, &beta, 1e-6).unwrap(),
        &candle_nn::ops::layer_norm_slow(&x, &g, &beta, 1e-6).unwrap(),
        1e-5,
    );

    // Convolution, folded BatchNorm (running statistics) and ReLU in one epilogue.
    let w = randn(&[7, 5, 3, 3], 18);
    let b = randn(&[7], 19);
    let (g, beta) = (randn(&[7], 20), randn(&[7], 21));
    let rm = randn(&[7], 22);
    let rv = (randn(&[7], 23).abs().unwrap() + 0.5).unwrap();
    let bn = BatchNormInput {
        weight: &g,
        bias: &beta,
        running_mean: &rm,
        running_var: &rv,
        eps: 1e-5,
        batch_stats: false,
    };
    let (ours, stats) = fused::conv2d_bn_relu(&img, &w, &b, 1, 1, bn).unwrap();
    assert!(stats.is_none());
    let shape = (1, 7, 1, 1);
    let scale = ((&rv + 1e-5).unwrap().sqrt().unwrap().recip().unwrap() * &g).unwrap();
    let shift = (&beta - (&rm * &scale).unwrap()).unwrap();
    let expect = img
        .conv2d(&w, 1, 1, 1, 1)
        .unwrap()
        .broadcast_add(&b.reshape(shape).unwrap())
        .unwrap()
        .broadcast_mul(&scale.reshape(shape).unwrap())
        .unwrap()
        .broadcast_add(&shift.reshape(shape).unwrap())
        .unwrap()
        .relu()
        .unwrap();
    close("conv+bn+relu folded", &ours, &expect, 1e-5);
}

/// A builder of models on the same seeded weights, as plain tensors, frozen (as a loaded checkpoint is).
fn same_weights(
    name: &str,
) -> (
    impl Fn(dcpt_model::ModelOptions) -> Dcpt,
    dcpt_model::ModelConfig,
) {
    let dev = Device::Cpu;
    let cfg = config(name).model;
    let (varmap, _) = fresh_varmap_model_seeded(&cfg, &dev, 5).unwrap();
    let tensors: HashMap<String, Tensor> = varmap
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect();
    let model_cfg = cfg.clone();
    let build = move |options| {
        let vb = VarBuilder::from_tensors(tensors.clone(), DType::F32, &dev);
        Dcpt::with_options(&model_cfg, options, vb)
            .unwrap()
            .freeze()
            .unwrap()
    };
    (build, cfg)
}

/// The same weights on each kernel set.
fn both_models(name: &str) -> (Dcpt, Dcpt, dcpt_model::ModelConfig) {
    use dcpt_model::ModelOptions;
    let (build, cfg) = same_weights(name);
    (
        build(ModelOptions::fp32(Kernels::Fused)),
        build(ModelOptions::fp32(Kernels::Candle)),
        cfg,
    )
}

#[test]
fn whole_model_matches_on_both_kernel_sets() {
    let (fast, plain, cfg) = both_models("tiny.toml");
    assert_eq!(
        (fast.kernels(), plain.kernels()),
        (Kernels::Fused, Kernels::Candle)
    );
    let z = randn(&[2, 3, cfg.template_size, cfg.template_size], 16);
    let s = randn(&[2, 3, cfg.search_size, cfg.search_size], 17);
    let a = fast.forward(&z, &s).unwrap();
    let b = plain.forward(&z, &s).unwrap();
    close("model backbone_out", &a.backbone_out, &b.backbone_out, 1e-4);
    close("model pred_boxes", &a.pred_boxes, &b.pred_boxes, 1e-5);
    close("model score_map_tl", &a.score_map_tl, &b.score_map_tl, 1e-4);
    close("model score_map_br", &a.score_map_br, &b.score_map_br, 1e-4);
}

#[test]
fn the_fused_kernels_refuse_a_device_they_do_not_run_on() {
    // Only checkable as a message here (no GPU in CI): the check itself names the way out.
    assert!(Kernels::Fused.check_device(&Device::Cpu).is_ok());
    assert!(Kernels::Candle.check_device(&Device::Cpu).is_ok());
    assert_eq!("candle".parse::<Kernels>().unwrap(), Kernels::Candle);
    assert!("fast"
        .parse::<Kernels>()
        .unwrap_err()
        .contains("fused or candle"));
}

#[test]
fn precision_requests_resolve_as_documented() {
    use dcpt_kernels::cpu::detect::Isa;
    use dcpt_model::{Machine, Precision, PrecisionRequest, Workload};
    let amx = Machine {
        bf16: Ok(dcpt_kernels::cpu::detect::Bf16Unit::AmxTiles),
        tier: Isa::Amx,
    };
    let avx2 = Machine {
        bf16: Err("no AMX on this CPU"),
        tier: Isa::Avx2,
    };
    let portable = Machine {
        bf16: Err("no AMX on this CPU"),
        tier: Isa::Portable,
    };
    let dots = Machine {
        bf16: Ok(dcpt_kernels::cpu::detect::Bf16Unit::Avx512Bf16),
        tier: Isa::Avx512,
    };
    // auto: bf16 on the fused kernels where AMX runs, int8-bf16 for inference on the AVX-512 BF16 dot
    // products and int8 on other AVX2 CPUs, fp32 for training without a bf16 unit and on candle's kernels;
    // the forced fallback is never an error.
    for (workload, kernels, machine, expected) in [
        (Workload::Inference, Kernels::Fused, amx, Precision::Bf16),
        (
            Workload::Inference,
            Kernels::Fused,
            dots,
            Precision::Int8Bf16,
        ),
        (Workload::Training, Kernels::Fused, dots, Precision::Bf16),
        (Workload::Inference, Kernels::Fused, avx2, Precision::Int8),
        (Workload::Training, Kernels::Fused, avx2, Precision::Fp32),
        (
            Workload::Inference,
            Kernels::Fused,
            portable,
            Precision::Fp32,
        ),
        (Workload::Inference, Kernels::Candle, amx, Precision::Fp32),
    ] {
        assert_eq!(
            PrecisionRequest::Auto
                .resolve(workload, kernels, machine)
                .unwrap(),
            expected
        );
    }
    let inference = Workload::Inference;
    assert_eq!(
        PrecisionRequest::Fp32
            .resolve(inference, Kernels::Fused, amx)
            .unwrap(),
        Precision::Fp32
    );
    // An explicit bf16 that cannot run says why.
    let e = PrecisionRequest::Bf16
        .resolve(inference, Kernels::Fused, avx2)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("needs AMX") && e.contains("no AMX on this CPU"),
        "{e}"
    );
    let e = PrecisionRequest::Bf16
        .resolve(inference, Kernels::Candle, amx)
        .unwrap_err()
        .to_string();
    assert!(e.contains("--kernels candle"), "{e}");
    assert!("fp16"
        .parse::<PrecisionRequest>()
        .unwrap_err()
        .contains("fp32, bf16, int8, int8-bf16 or auto"));
}

/// bf16 (AMX) against fp32 on the same fused model: the boxes agree to a fraction of a pixel of the crop, the
/// backbone tokens to bf16's rounding. Skipped, with the reason, where AMX cannot run.
#[test]
fn bf16_forward_stays_close_to_fp32() {
    use dcpt_model::{ModelOptions, Precision};
    if let Some(reason) = dcpt_kernels::cpu::detect::unavailable_reason() {
        eprintln!("skipped bf16_forward_stays_close_to_fp32: {reason}");
        return;
    }
    let (build, cfg) = same_weights("tiny.toml");
    let fp32 = build(ModelOptions::fp32(Kernels::Fused));
    let bf16 = build(ModelOptions {
        kernels: Kernels::Fused,
        precision: Precision::Bf16,
    });
    assert_eq!(bf16.precision(), Precision::Bf16);
    let z = randn(&[2, 3, cfg.template_size, cfg.template_size], 26);
    let s = randn(&[2, 3, cfg.search_size, cfg.search_size], 27);
    let (a, b) = (fp32.forward(&z, &s).unwrap(), bf16.forward(&z, &s).unwrap());
    let boxes = max_abs_diff(&a.pred_boxes, &b.pred_boxes);
    let tokens = max_abs_diff(&a.backbone_out, &b.backbone_out) / max_abs(&a.backbone_out);
    eprintln!("bf16 vs fp32: pred_boxes {boxes:.2e}, backbone_out {tokens:.2e} of its max");
    assert!(boxes < 2e-3, "boxes moved by {boxes} of the crop");
    assert!(
        tokens < 5e-2,
        "backbone tokens differ by {tokens} of their scale"
    );
    assert!(boxes > 0.0 || tokens > 0.0, "bf16 ran the fp32 path");
}

/// int8 (the ViT blocks' linears) against fp32 on the same fused model with random weights: the boxes within a
/// few thousandths of the crop, the score maps and backbone tokens within a few percent of their scale. Skipped,
/// with the reason, where int8 cannot run (below AVX2).
#[test]
fn int8_forward_stays_close_to_fp32() {
    int8_forward_close_to_fp32(dcpt_model::PrecisionRequest::Int8);
}

/// The same bounds for int8-bf16 (its other products in bf16). Skipped, with the reason, where it cannot run
/// (below AVX2, or without a bf16 unit).
#[test]
fn int8_bf16_forward_stays_close_to_fp32() {
    int8_forward_close_to_fp32(dcpt_model::PrecisionRequest::Int8Bf16);
}

fn int8_forward_close_to_fp32(request: dcpt_model::PrecisionRequest) {
    use dcpt_model::ModelOptions;
    let precision = match request.resolve_here(dcpt_model::Workload::Inference, Kernels::Fused) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("skipped the {request:?} forward against fp32: {e}");
            return;
        }
    };
    let (build, cfg) = same_weights("tiny.toml");
    let fp32 = build(ModelOptions::fp32(Kernels::Fused));
    let int8 = build(ModelOptions {
        kernels: Kernels::Fused,
        precision,
    });
    assert_eq!(int8.precision(), precision);
    let z = randn(&[2, 3, cfg.template_size, cfg.template_size], 26);
    let s = randn(&[2, 3, cfg.search_size, cfg.search_size], 27);
    let (a, b) = (fp32.forward(&z, &s).unwrap(), int8.forward(&z, &s).unwrap());
    let boxes = max_abs_diff(&a.pred_boxes, &b.pred_boxes);
    let tl = max_abs_diff(&a.score_map_tl, &b.score_map_tl) / max_abs(&a.score_map_tl);
    let br = max_abs_diff(&a.score_map_br, &b.score_map_br) / max_abs(&a.score_map_br);
    let tokens = max_abs_diff(&a.backbone_out, &b.backbone_out) / max_abs(&a.backbone_out);
    eprintln!(
        "{precision} vs fp32: pred_boxes {boxes:.2e}, score maps {tl:.2e} and {br:.2e} of their max, \
         backbone_out {tokens:.2e} of its max"
    );
    assert!(boxes < 5e-3, "boxes moved by {boxes} of the crop");
    assert!(
        tl < 5e-2 && br < 5e-2,
        "score maps differ by {tl} and {br} of their scale"
    );
    assert!(
        tokens < 5e-2,
        "backbone tokens differ by {tokens} of their scale"
    );
    assert!(tokens > 0.0, "{precision} ran the fp32 path");
    if precision == dcpt_model::Precision::Int8Bf16 {
        // The DCP blocks stay f32 (`Precision::dcp_backend`), the head is on the bf16 unit.
        let layers = format!("{int8:?}");
        assert!(
            layers.contains("PackedDcp(fp32") && !layers.contains("PackedDcp(bf16"),
            "DCP blocks not all f32"
        );
        assert!(layers.contains("PackedHead(bf16)"), "head not on bf16");
        // Its int8 linears are int8's, its other products not f32's.
        let int8 = build(ModelOptions {
            kernels: Kernels::Fused,
            precision: dcpt_model::Precision::Int8,
        });
        let c = int8.forward(&z, &s).unwrap();
        let apart = max_abs_diff(&b.score_map_tl, &c.score_map_tl);
        assert!(apart > 0.0, "int8-bf16 ran int8's f32 layers");
    }
}
