//! Foundation initialisation from a timm/MAE ViT checkpoint, from a path and from the offline hub cache.

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use common::{config, max_abs_diff};
use dcpt_model::checkpoint::{expected_tensors, fresh_varmap_model};
use dcpt_model::init::{
    init_backbone_from_mae, resolve_from_hub_cache, DEFAULT_MAE_FILE, DEFAULT_MAE_REPO,
};

/// A ViT encoder in timm's naming for the tiny config's widths, plus MAE decoder tensors to be ignored.
fn fake_mae(cfg: &dcpt_model::ModelConfig) -> HashMap<String, Tensor> {
    let dev = Device::Cpu;
    let mut t = HashMap::new();
    for spec in expected_tensors(cfg).unwrap() {
        if let Some(rest) = spec.name.strip_prefix("backbone.") {
            let timm = rest.starts_with("blocks.")
                || rest.starts_with("patch_embed.")
                || rest.starts_with("norm.")
                || rest == "cls_token";
            if timm {
                t.insert(
                    rest.to_string(),
                    Tensor::randn(0f32, 1.0, spec.shape.as_slice(), &dev).unwrap(),
                );
            }
        }
    }
    let g = cfg.mae_grid;
    t.insert(
        "pos_embed".into(),
        Tensor::randn(0f32, 1.0, (1, g * g + 1, cfg.embed_dim), &dev).unwrap(),
    );
    t.insert(
        "mask_token".into(),
        Tensor::zeros((1, 1, cfg.embed_dim), DType::F32, &dev).unwrap(),
    );
    t.insert(
        "decoder_embed.weight".into(),
        Tensor::zeros((8, cfg.embed_dim), DType::F32, &dev).unwrap(),
    );
    t
}

#[test]
fn mae_init_copies_encoder_and_resamples_positions() {
    let cfg = config("tiny.toml").model;
    let mae = fake_mae(&cfg);
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("mae.safetensors");
    dcpt_io::save_safetensors(&path, &mae, None).unwrap();

    let (varmap, _model) = fresh_varmap_model(&cfg, &Device::Cpu).unwrap();
    let head_before = varmap.data().lock().unwrap()["box_head.conv5_tl.weight"]
        .as_tensor()
        .copy()
        .unwrap();
    let report = init_backbone_from_mae(&cfg, &varmap, &path).unwrap();
    assert!(report.ignored.contains(&"mask_token".to_string()));
    assert!(report.ignored.contains(&"decoder_embed.weight".to_string()));

    let data = varmap.data().lock().unwrap();
    for name in [
        "blocks.0.attn.qkv.weight",
        "blocks.3.mlp.fc2.bias",
        "patch_embed.proj.weight",
        "norm.weight",
        "cls_token",
    ] {
        let ours = data[&format!("backbone.{name}")].as_tensor();
        assert_eq!(max_abs_diff(ours, &mae[name]), 0.0, "{name}");
    }
    let (z, x) =
        dcpt_model::pos_embed::template_and_search_pos_embed(&mae["pos_embed"], 4, 8, &Device::Cpu)
            .unwrap();
    assert_eq!(
        max_abs_diff(data["backbone.pos_embed_z"].as_tensor(), &z),
        0.0
    );
    assert_eq!(
        max_abs_diff(data["backbone.pos_embed_x"].as_tensor(), &x),
        0.0
    );
    assert_eq!(
        max_abs_diff(data["box_head.conv5_tl.weight"].as_tensor(), &head_before),
        0.0,
        "head stays fresh"
    );
}

#[test]
fn non_vit_checkpoint_is_refused() {
    let cfg = config("tiny.toml").model;
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("other.safetensors");
    let mut t = HashMap::new();
    t.insert(
        "fc.weight".to_string(),
        Tensor::zeros((2, 2), DType::F32, &Device::Cpu).unwrap(),
    );
    dcpt_io::save_safetensors(&path, &t, None).unwrap();
    let (varmap, _m) = fresh_varmap_model(&cfg, &Device::Cpu).unwrap();
    let err = init_backbone_from_mae(&cfg, &varmap, &path)
        .unwrap_err()
        .to_string();
    assert!(err.contains("does not look like a ViT encoder"), "{err}");
}

/// One test for everything that reads the process environment, so parallel tests never race on it.
#[test]
fn hub_cache_lookup_is_offline_and_explains_misses() {
    let tmp = tempfile::tempdir().unwrap();
    let hub = tmp.path().join("hub");
    std::env::set_var("HF_HUB_CACHE", &hub);

    let err = resolve_from_hub_cache(DEFAULT_MAE_REPO, DEFAULT_MAE_FILE)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(DEFAULT_MAE_REPO) && err.contains(DEFAULT_MAE_FILE),
        "{err}"
    );
    assert!(err.contains(&hub.display().to_string()), "{err}");

    // The layout huggingface_hub writes: refs/main holds the commit, snapshots/<commit>/<file>.
    let repo_dir = hub.join("models--timm--vit_base_patch16_224.mae");
    std::fs::create_dir_all(repo_dir.join("refs")).unwrap();
    std::fs::write(repo_dir.join("refs/main"), "0123abcd").unwrap();
    let snapshot = repo_dir.join("snapshots/0123abcd");
    std::fs::create_dir_all(&snapshot).unwrap();
    std::fs::write(snapshot.join(DEFAULT_MAE_FILE), b"x").unwrap();
    assert_eq!(
        resolve_from_hub_cache(DEFAULT_MAE_REPO, DEFAULT_MAE_FILE).unwrap(),
        snapshot.join(DEFAULT_MAE_FILE)
    );

    std::env::remove_var("HF_HUB_CACHE");
    std::env::set_var("HF_HOME", tmp.path());
    assert_eq!(
        resolve_from_hub_cache(DEFAULT_MAE_REPO, DEFAULT_MAE_FILE).unwrap(),
        snapshot.join(DEFAULT_MAE_FILE)
    );
    std::env::remove_var("HF_HOME");
}
