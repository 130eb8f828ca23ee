//! Parameter counts, positional-embedding resampling, checkpoint round trips and loading errors.

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use common::{config, max_abs_diff};
use dcpt_model::checkpoint::{expected_tensors, read_tensors};
use dcpt_model::params::{count_parameters, forward_cost, is_trainable, lr_multiplier};
use dcpt_model::reference_or_skip;
use dcpt_model::{load_model, ModelError, Stage};

#[test]
fn paper_config_parameter_counts() {
    let cfg = config("dcpt-vitb-256.toml");
    let specs = expected_tensors(&cfg.model).unwrap();
    assert_eq!(
        specs.len(),
        765,
        "the official depth-12 key set has 765 entries"
    );
    let counts = count_parameters(&specs);
    assert_eq!(counts.total, 93_981_725);
    assert_eq!(counts.prompt, 3_030_683);
    assert_eq!(counts.trainable_prompt, 3_030_683);
    assert_eq!(counts.per_module["backbone.patch_embed_prompt"], 590_592);
    // The forward never reads cls_token, pos_embed or patch_embed_prompt.
    assert_eq!(
        counts.trainable_foundation,
        93_981_725 - 590_592 - 768 - 197 * 768
    );
}

#[test]
fn paper_config_flops() {
    let cfg = config("dcpt-vitb-256.toml");
    let cost = forward_cost(&cfg.model);
    // 62.6 GFLOP in the paper's profile includes the template prompt the authors compute and discard
    // (0.38 GFLOP); we do not compute it.
    let gflops = cost.flops() as f64 / 1e9;
    assert!((gflops - 62.25).abs() < 0.01, "{gflops}");
    let base = forward_cost(&dcpt_model::ModelConfig {
        prompt: dcpt_model::PromptConfig {
            dcp: false,
            ..Default::default()
        },
        ..cfg.model.clone()
    });
    assert_eq!(base.prompts, 0);
}

#[test]
fn base_config_has_no_prompt_tensors() {
    let mut cfg = config("dcpt-vitb-256.toml").model;
    cfg.prompt.dcp = false;
    let specs = expected_tensors(&cfg).unwrap();
    assert!(specs.iter().all(|s| !s.name.contains("prompt")));
    assert_eq!(
        count_parameters(&specs).total,
        93_981_725 - 590_592 - 3_030_683
    );
}

#[test]
fn stage_trainability() {
    assert!(is_trainable(
        Stage::Prompt,
        "backbone.prompt_blocks.3.conv0.weight"
    ));
    assert!(is_trainable(
        Stage::Prompt,
        "backbone.prompt_feature_gates.0.gate_logit"
    ));
    assert!(!is_trainable(
        Stage::Prompt,
        "backbone.blocks.0.attn.qkv.weight"
    ));
    assert!(!is_trainable(Stage::Prompt, "box_head.conv1_tl.0.weight"));
    assert!(is_trainable(
        Stage::Foundation,
        "box_head.conv1_tl.0.weight"
    ));
    assert!(!is_trainable(
        Stage::Foundation,
        "box_head.conv1_tl.1.running_mean"
    ));
    assert!(!is_trainable(
        Stage::Foundation,
        "backbone.patch_embed_prompt.proj.weight"
    ));
    assert_eq!(
        lr_multiplier(Stage::Foundation, "backbone.blocks.0.mlp.fc1.weight", 0.1),
        0.1
    );
    assert_eq!(
        lr_multiplier(Stage::Foundation, "box_head.conv5_tl.bias", 0.1),
        1.0
    );
    assert_eq!(
        lr_multiplier(Stage::Prompt, "backbone.prompt_norms.0.weight", 0.1),
        1.0
    );
}

#[test]
fn pos_embed_bicubic_matches_reference() {
    let Some(dir) = reference_or_skip!("") else {
        return;
    };
    let r = candle_core::safetensors::load(dir.join("pos_embed_interp.safetensors"), &Device::Cpu)
        .unwrap();
    let (z, x) =
        dcpt_model::pos_embed::template_and_search_pos_embed(&r["pos_embed"], 8, 16, &Device::Cpu)
            .unwrap();
    let dz = max_abs_diff(&z, &r["pos_embed_z"]);
    let dx = max_abs_diff(&x, &r["pos_embed_x"]);
    println!("pos_embed_z max diff {dz:.3e}, pos_embed_x max diff {dx:.3e}");
    assert!(dz < 1e-5 && dx < 1e-5, "z {dz} x {dx}");
}

/// The depth-2 reference weights, or `None` (skip reported) without the reference folder.
fn reference_tensors() -> Option<HashMap<String, Tensor>> {
    let path = reference_or_skip!("dcpt_depth2_weights.safetensors")?;
    Some(read_tensors(&path).unwrap().into_iter().collect())
}

fn write(tensors: &HashMap<String, Tensor>) -> (tempfile::TempDir, std::path::PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ckpt.safetensors");
    dcpt_io::save_safetensors(&path, tensors, None).unwrap();
    (dir, path)
}

#[test]
fn missing_key_is_named() {
    let cfg = config("reference-depth2.toml");
    let Some(mut t) = reference_tensors() else {
        return;
    };
    t.remove("backbone.prompt_gates.0.gate_logit");
    t.insert(
        "backbone.extra.weight".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    );
    let (_d, path) = write(&t);
    let err = load_model(&cfg.model, &path, &Device::Cpu).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, ModelError::KeyMismatch { .. }), "{msg}");
    assert!(
        msg.contains("backbone.prompt_gates.0.gate_logit") && msg.contains("backbone.extra.weight"),
        "{msg}"
    );
}

#[test]
fn wrong_shape_names_tensor_and_both_shapes() {
    let cfg = config("reference-depth2.toml");
    let Some(mut t) = reference_tensors() else {
        return;
    };
    t.insert(
        "backbone.norm.weight".into(),
        Tensor::zeros(767, DType::F32, &Device::Cpu).unwrap(),
    );
    let (_d, path) = write(&t);
    let msg = load_model(&cfg.model, &path, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("backbone.norm.weight") && msg.contains("[767]") && msg.contains("[768]"),
        "{msg}"
    );
}

#[test]
fn truncated_and_foreign_files_are_errors() {
    let Some(reference) = reference_or_skip!("") else {
        return;
    };
    let cfg = config("reference-depth2.toml");
    let dir = tempfile::tempdir().unwrap();
    for (name, source) in [
        ("weights.safetensors", "dcpt_depth2_weights.safetensors"),
        ("official.pth.tar", "dcpt_depth2_official.pth.tar"),
    ] {
        let bytes = std::fs::read(reference.join(source)).unwrap();
        let path = dir.path().join(name);
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        let err = load_model(&cfg.model, &path, &Device::Cpu).unwrap_err();
        assert!(err.to_string().contains(name), "{err}");
    }
    let text = dir.path().join("notes.txt");
    std::fs::write(&text, "this is not a checkpoint\n").unwrap();
    let err = load_model(&cfg.model, &text, &Device::Cpu).unwrap_err();
    assert!(matches!(err, ModelError::NotACheckpoint { .. }), "{err}");
    let empty = dir.path().join("empty.pth");
    std::fs::write(&empty, b"").unwrap();
    assert!(load_model(&cfg.model, &empty, &Device::Cpu)
        .unwrap_err()
        .to_string()
        .contains("empty"));
    let err = load_model(&cfg.model, &dir.path().join("absent.pth"), &Device::Cpu).unwrap_err();
    assert!(err.to_string().contains("absent.pth"), "{err}");
}

#[test]
fn half_precision_files_load_and_convert() {
    let Some(reference) = reference_tensors() else {
        return;
    };
    let t: HashMap<String, Tensor> = reference
        .into_iter()
        .map(|(k, v)| {
            let v = if v.dtype() == DType::F16 {
                v.to_dtype(DType::BF16).unwrap()
            } else {
                v
            };
            (k, v)
        })
        .collect();
    let (_d, path) = write(&t);
    let cfg = config("reference-depth2.toml");
    load_model(&cfg.model, &path, &Device::Cpu).unwrap();
}

#[test]
fn save_and_reload_gives_identical_outputs() {
    let Some(dir) = reference_or_skip!("") else {
        return;
    };
    let cfg = config("reference-depth2.toml");
    let device = Device::Cpu;
    let original = load_model(
        &cfg.model,
        &dir.join("dcpt_depth2_official.pth.tar"),
        &device,
    )
    .unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let converted = tmp.path().join("converted.safetensors");
    let conversion = dcpt_model::checkpoint::convert_to_safetensors(
        &dir.join("dcpt_depth2_official.pth.tar"),
        &converted,
    )
    .unwrap();
    assert_eq!(conversion.written, 185);
    assert!(conversion.left_out.is_empty(), "{conversion:?}");
    let reloaded = load_model(&cfg.model, &converted, &device).unwrap();
    let io =
        candle_core::safetensors::load(dir.join("dcpt_depth2_io.safetensors"), &device).unwrap();
    let a = original
        .forward(&io["input.template"], &io["input.search"])
        .unwrap();
    let b = reloaded
        .forward(&io["input.template"], &io["input.search"])
        .unwrap();
    assert_eq!(max_abs_diff(&a.backbone_out, &b.backbone_out), 0.0);
    assert_eq!(max_abs_diff(&a.pred_boxes, &b.pred_boxes), 0.0);
    // The converted file keeps the full official key set, including the unused tensors.
    assert_eq!(read_tensors(&converted).unwrap().len(), 185);
}

#[test]
fn varmap_round_trip_keeps_every_tensor() {
    let cfg = config("tiny.toml");
    let (varmap, _model) =
        dcpt_model::checkpoint::fresh_varmap_model(&cfg.model, &Device::Cpu).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("w.safetensors");
    dcpt_model::checkpoint::save_varmap(&varmap, &path).unwrap();
    let model = load_model(&cfg.model, &path, &Device::Cpu).unwrap();
    let t = Tensor::zeros((2, 3, 64, 64), DType::F32, &Device::Cpu).unwrap();
    let s = Tensor::ones((2, 3, 128, 128), DType::F32, &Device::Cpu).unwrap();
    let out = model.forward(&t, &s).unwrap();
    assert_eq!(out.pred_boxes.dims(), &[2, 1, 4]);
    assert_eq!(out.score_map_tl.dims(), &[2, 1, 8, 8]);
}

#[test]
fn seeded_fresh_models_are_reproducible() {
    let cfg = config("tiny.toml").model;
    let snapshot = |seed| {
        let (varmap, _) =
            dcpt_model::checkpoint::fresh_varmap_model_seeded(&cfg, &Device::Cpu, seed).unwrap();
        let data = varmap.data().lock().unwrap();
        let mut names: Vec<_> = data.keys().cloned().collect();
        names.sort();
        names
            .into_iter()
            .map(|n| {
                data[&n]
                    .as_tensor()
                    .flatten_all()
                    .unwrap()
                    .to_dtype(DType::F64)
                    .unwrap()
                    .to_vec1::<f64>()
                    .unwrap()
            })
            .collect::<Vec<_>>()
    };
    let a = snapshot(3);
    assert_eq!(a, snapshot(3));
    assert_ne!(a, snapshot(4));
    // The gates keep their documented initial logits.
    let (varmap, _) =
        dcpt_model::checkpoint::fresh_varmap_model_seeded(&cfg, &Device::Cpu, 3).unwrap();
    let data = varmap.data().lock().unwrap();
    let g = data["backbone.prompt_gates.0.gate_logit"]
        .as_tensor()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(g, vec![-10.0]);
}

#[test]
fn non_finite_weights_are_refused_naming_the_tensor() {
    let cfg = config("tiny.toml");
    let mut tensors: HashMap<String, Tensor> = expected_tensors(&cfg.model)
        .unwrap()
        .into_iter()
        .map(|s| {
            let t = Tensor::zeros(s.shape.as_slice(), s.dtype, &Device::Cpu).unwrap();
            (s.name, t)
        })
        .collect();
    let (_d, path) = write(&tensors);
    load_model(&cfg.model, &path, &Device::Cpu).expect("finite weights load");
    let name = "backbone.norm.weight";
    let n = tensors[name].elem_count();
    let mut values = vec![1.0f32; n];
    values[0] = f32::NAN;
    values[n - 1] = f32::INFINITY;
    tensors.insert(
        name.into(),
        Tensor::from_vec(values, n, &Device::Cpu).unwrap(),
    );
    let (_d, path) = write(&tensors);
    let msg = load_model(&cfg.model, &path, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains(name) && msg.contains("1 NaN, 1 infinite") && msg.contains("ckpt.safetensors"),
        "{msg}"
    );
}

/// Zero tensors under every name a model of `cfg` has.
fn zero_checkpoint(cfg: &dcpt_model::ModelConfig) -> HashMap<String, Tensor> {
    expected_tensors(cfg)
        .unwrap()
        .into_iter()
        .map(|s| {
            let t = Tensor::zeros(s.shape.as_slice(), s.dtype, &Device::Cpu).unwrap();
            (s.name, t)
        })
        .collect()
}

#[test]
fn data_parallel_prefix_is_stripped() {
    let cfg = config("tiny.toml");
    let tensors: HashMap<String, Tensor> = zero_checkpoint(&cfg.model)
        .into_iter()
        .map(|(k, v)| (format!("module.{k}"), v))
        .collect();
    let (_d, path) = write(&tensors);
    load_model(&cfg.model, &path, &Device::Cpu).expect("a DataParallel save loads");
    // Only when every key has it: one stray `module.` key is an unexpected key like any other.
    let mut tensors = zero_checkpoint(&cfg.model);
    tensors.insert(
        "module.extra".into(),
        Tensor::zeros(1, DType::F32, &Device::Cpu).unwrap(),
    );
    let (_d, path) = write(&tensors);
    let msg = load_model(&cfg.model, &path, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("1 unexpected key(s) [module.extra]"), "{msg}");
}

#[test]
fn foundation_and_prompted_checkpoints_are_named_as_such() {
    let prompted = config("tiny.toml").model;
    let mut base = prompted.clone();
    base.prompt.dcp = false;
    let (_d, foundation) = write(&zero_checkpoint(&base));
    let err = load_model(&prompted, &foundation, &Device::Cpu).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(err, ModelError::FoundationCheckpoint { .. })
            && msg.contains("this is a foundation checkpoint")
            && msg.contains("dcp = false")
            && msg.contains("prompt stage"),
        "{msg}"
    );
    let (_d, dcpt) = write(&zero_checkpoint(&prompted));
    let err = load_model(&base, &dcpt, &Device::Cpu).unwrap_err();
    assert!(
        matches!(err, ModelError::PromptedCheckpoint { .. }),
        "{err}"
    );
}

#[test]
fn key_mismatch_lists_are_capped_with_counts() {
    let cfg = config("tiny.toml");
    let renamed: HashMap<String, Tensor> = zero_checkpoint(&cfg.model)
        .into_iter()
        .map(|(k, v)| (format!("net.{k}"), v))
        .collect();
    let n = renamed.len();
    let (_d, path) = write(&renamed);
    let msg = load_model(&cfg.model, &path, &Device::Cpu)
        .unwrap_err()
        .to_string();
    let more = n - dcpt_model::error::LISTED_KEYS - 1;
    assert!(
        msg.contains(&format!("{n} missing key(s)"))
            && msg.contains(&format!("{n} unexpected key(s)"))
            && msg.contains(&format!("… and {more} more …, net.box_head"))
            && msg.len() < 2000,
        "{} chars: {msg}",
        msg.len()
    );
}

#[test]
fn empty_or_misshapen_input_batches_are_refused_on_both_kernels() {
    let cfg = config("tiny.toml").model;
    let (_d, path) = write(&zero_checkpoint(&cfg));
    for kernels in [dcpt_model::Kernels::Fused, dcpt_model::Kernels::Candle] {
        let model =
            dcpt_model::load_model_with_kernels(&cfg, &path, &Device::Cpu, kernels).unwrap();
        let z = |shape: &[usize]| Tensor::zeros(shape, DType::F32, &Device::Cpu).unwrap();
        for (template, search, name) in [
            (z(&[0, 3, 64, 64]), z(&[0, 3, 128, 128]), "template"),
            (z(&[1, 3, 64, 64]), z(&[0, 3, 128, 128]), "search"),
            (z(&[1, 3, 64, 64]), z(&[1, 3, 128, 0]), "search"),
            (z(&[1, 3, 64]), z(&[1, 3, 128, 128]), "template"),
        ] {
            let err = model.check_inputs(&template, &search).unwrap_err();
            let msg = err.to_string();
            assert!(
                matches!(err, ModelError::InputShape { name: n, .. } if n == name)
                    && msg.contains(&format!(
                        "{:?}",
                        if name == "template" {
                            template.dims()
                        } else {
                            search.dims()
                        }
                    )),
                "{kernels:?}: {msg}"
            );
            let msg = model.forward(&template, &search).unwrap_err().to_string();
            assert!(
                msg.contains(&format!("the {name} batch has shape")),
                "{kernels:?}: {msg}"
            );
        }
        // One template broadcasts over the search batch; two templates for one search image is no pairing.
        let (two, one) = (z(&[2, 3, 64, 64]), z(&[1, 3, 128, 128]));
        let err = model.check_inputs(&two, &one).unwrap_err();
        assert!(
            matches!(
                err,
                ModelError::BatchMismatch {
                    template: 2,
                    search: 1
                }
            ),
            "{kernels:?}: {err}"
        );
        let msg = model.forward(&two, &one).unwrap_err().to_string();
        assert!(
            msg.contains("the template batch holds 2 images and the search batch 1"),
            "{kernels:?}: {msg}"
        );
        let (template, searches) = (z(&[1, 3, 64, 64]), z(&[2, 3, 128, 128]));
        model.check_inputs(&template, &searches).unwrap();
        assert_eq!(
            model
                .forward(&template, &searches)
                .unwrap()
                .pred_boxes
                .dims(),
            &[2, 1, 4]
        );
    }
}

#[test]
fn convert_refuses_non_finite_tensors_naming_them() {
    let cfg = config("tiny.toml");
    let mut tensors = zero_checkpoint(&cfg.model);
    let name = "backbone.patch_embed.proj.weight";
    let shape = tensors[name].dims().to_vec();
    let mut values = vec![0f32; tensors[name].elem_count()];
    values[3] = f32::NAN;
    tensors.insert(
        name.into(),
        Tensor::from_vec(values, shape, &Device::Cpu).unwrap(),
    );
    let (dir, path) = write(&tensors);
    let out = dir.path().join("out.safetensors");
    let msg = dcpt_model::checkpoint::convert_to_safetensors(&path, &out)
        .unwrap_err()
        .to_string();
    assert!(msg.contains(name) && msg.contains("1 NaN"), "{msg}");
    assert!(!out.exists(), "nothing is written");
}
