//! End-to-end: the model commands of the README, run as a user would (`dcpt info`, `dcpt forward`,
//! `dcpt convert`, `dcpt export`) on the reference checkpoint and small generated ones.

use std::path::{Path, PathBuf};
use std::process::Command;

fn dcpt() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dcpt"))
}

fn repo() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("run dcpt");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "dcpt failed: {stdout}\n{stderr}");
    stdout
}

#[test]
fn info_reports_the_paper_counts() {
    let out = run_ok(
        dcpt()
            .args(["info", "--config"])
            .arg(repo().join("configs/dcpt-vitb-256.toml")),
    );
    assert!(out.contains("93,981,725"), "{out}");
    assert!(
        out.contains("prompt parameters:               3,030,683"),
        "{out}"
    );
    assert!(out.contains("62.25 GFLOP"), "{out}");
    let json = run_ok(
        dcpt()
            .args(["info", "--json", "--config"])
            .arg(repo().join("configs/tiny.toml")),
    );
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert!(v["parameters"]["total"].as_u64().unwrap() > 100_000);
}

#[test]
fn forward_reproduces_the_reference_outputs() {
    let Some(r) = dcpt_model::reference_or_skip!("") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let out_path = tmp.path().join("out.safetensors");
    let forward = |compare: &std::path::Path, tolerance: &str| {
        dcpt()
            .args(["forward", "--config"])
            .arg(repo().join("configs/reference-depth2.toml"))
            .arg("--weights")
            .arg(r.join("dcpt_depth2_official.pth.tar"))
            .arg("--inputs")
            .arg(r.join("dcpt_depth2_io.safetensors"))
            .arg("--out")
            .arg(&out_path)
            .arg("--compare")
            .arg(compare)
            .args(["--tolerance", tolerance])
            .output()
            .unwrap()
    };
    let o = forward(&r.join("dcpt_depth2_io.safetensors"), "1e-3");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("output.pred_boxes"), "{stdout}");
    let ours = candle_core::safetensors::load(&out_path, &candle_core::Device::Cpu).unwrap();
    let theirs = candle_core::safetensors::load(
        r.join("dcpt_depth2_io.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    for name in [
        "output.pred_boxes",
        "output.backbone_out",
        "output.score_map_tl",
        "output.score_map_br",
        "output.block_out.1",
    ] {
        let d = (&ours[name] - &theirs[name])
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-3, "{name}");
    }

    // --compare fails, for scripts, where a comparison cannot be made or (with --tolerance) is not met.
    let mut shifted = theirs.clone();
    let boxes = (&theirs["output.pred_boxes"] + 0.5).unwrap();
    shifted.insert("output.pred_boxes".into(), boxes);
    let inputs_only: std::collections::HashMap<String, candle_core::Tensor> = theirs
        .iter()
        .filter(|(k, _)| k.starts_with("input."))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    for (tensors, expected) in [
        (
            shifted,
            "beyond --tolerance 1e-3: output.pred_boxes (5.000e-1)",
        ),
        (inputs_only, "none of the"),
    ] {
        let file = tmp.path().join("compare.safetensors");
        candle_core::safetensors::save(&tensors, &file).unwrap();
        let o = forward(&file, "1e-3");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert!(err.contains(expected), "{err}");
    }
}

#[test]
fn convert_then_load_and_errors_name_the_file() {
    let Some(r) = dcpt_model::reference_or_skip!("") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let converted = tmp.path().join("converted.safetensors");
    let stdout = run_ok(
        dcpt()
            .args(["convert", "--weights"])
            .arg(r.join("dcpt_depth2_official.pth.tar"))
            .arg("--out")
            .arg(&converted)
            .arg("--config")
            .arg(repo().join("configs/reference-depth2.toml")),
    );
    assert!(stdout.contains("wrote 185 tensors"), "{stdout}");
    run_ok(
        dcpt()
            .args(["info", "--config"])
            .arg(repo().join("configs/reference-depth2.toml"))
            .arg("--weights")
            .arg(&converted),
    );

    // The paper config does not fit the depth-2 file: a clear error, exit code 1, no panic.
    let bad = dcpt()
        .args(["info", "--config"])
        .arg(repo().join("configs/dcpt-vitb-256.toml"))
        .arg("--weights")
        .arg(&converted)
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(
        stderr.contains("missing key") && stderr.contains("backbone.blocks.11"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(Path::new(&converted).exists());
}

/// A tiny-config checkpoint of zeros, with `nan_in` (if any) holding a NaN.
fn tiny_checkpoint(dir: &Path, nan_in: Option<&str>) -> PathBuf {
    use candle_core::{Device, Tensor};
    let cfg = dcpt_model::DcptConfig::from_toml_file(&repo().join("configs/tiny.toml")).unwrap();
    let mut tensors = std::collections::HashMap::new();
    for s in dcpt_model::checkpoint::expected_tensors(&cfg.model).unwrap() {
        let t = Tensor::zeros(s.shape.as_slice(), s.dtype, &Device::Cpu).unwrap();
        let t = if Some(s.name.as_str()) == nan_in {
            (t + f64::NAN).unwrap()
        } else {
            t
        };
        tensors.insert(s.name, t);
    }
    let path = dir.join(if nan_in.is_some() {
        "nan.safetensors"
    } else {
        "tiny.safetensors"
    });
    candle_core::safetensors::save(&tensors, &path).unwrap();
    path
}

#[test]
fn failed_conversions_leave_no_output() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out.safetensors");
    let junk = tmp.path().join("junk.pth");
    std::fs::write(&junk, b"not a checkpoint").unwrap();
    let good = tiny_checkpoint(tmp.path(), None);
    let nan = tiny_checkpoint(tmp.path(), Some("backbone.norm.bias"));
    let cases: [(&Path, &str, &str); 3] = [
        (&junk, "configs/tiny.toml", "junk.pth"),
        (&good, "configs/dcpt-vitb-256.toml", "has shape"),
        (&nan, "configs/tiny.toml", "backbone.norm.bias"),
    ];
    for (input, config, expect) in cases {
        let res = dcpt()
            .args(["convert", "--weights"])
            .arg(input)
            .arg("--out")
            .arg(&out)
            .arg("--config")
            .arg(repo().join(config))
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&res.stderr);
        assert_eq!(res.status.code(), Some(1), "{stderr}");
        assert!(stderr.contains(expect), "{expect}: {stderr}");
        assert!(
            !out.exists(),
            "{} left behind for {}",
            out.display(),
            input.display()
        );
    }
    run_ok(
        dcpt()
            .args(["convert", "--weights"])
            .arg(&good)
            .arg("--out")
            .arg(&out)
            .arg("--config")
            .arg(repo().join("configs/tiny.toml")),
    );
    assert!(out.exists());
}

#[test]
fn empty_batches_absurd_sizes_and_nan_conversions_are_refused_without_a_panic() {
    use candle_core::{DType, Device, Tensor};
    let tmp = tempfile::tempdir().unwrap();
    let weights = tiny_checkpoint(tmp.path(), None);
    let inputs = tmp.path().join("inputs.safetensors");
    let empty = |shape: &[usize]| Tensor::zeros(shape, DType::F32, &Device::Cpu).unwrap();
    let tensors = std::collections::HashMap::from([
        ("input.template".to_string(), empty(&[0, 3, 64, 64])),
        ("input.search".to_string(), empty(&[0, 3, 128, 128])),
    ]);
    candle_core::safetensors::save(&tensors, &inputs).unwrap();
    let out = tmp.path().join("out.safetensors");
    for kernels in ["fused", "candle"] {
        let res = dcpt()
            .args(["forward", "--config"])
            .arg(repo().join("configs/tiny.toml"))
            .arg("--weights")
            .arg(&weights)
            .arg("--inputs")
            .arg(&inputs)
            .arg("--out")
            .arg(&out)
            .args(["--kernels", kernels])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&res.stderr);
        assert_eq!(res.status.code(), Some(1), "{kernels}: {stderr}");
        assert!(
            stderr.contains("inputs.safetensors")
                && stderr.contains("the template batch has shape [0, 3, 64, 64]"),
            "{kernels}: {stderr}"
        );
        assert!(!out.exists());
    }

    // Sizes far beyond any ViT: a clear error at once, naming the line and key (not a panic, not minutes).
    let tiny = std::fs::read_to_string(repo().join("configs/tiny.toml")).unwrap();
    for (from, to, expect) in [
        (
            "depth = 4",
            "depth = 3000",
            "line 7: [model] `depth` is 3000, expected 1 to 256",
        ),
        (
            "embed_dim = 64",
            "embed_dim = 4000000000",
            "[model] `embed_dim` is 4000000000",
        ),
        (
            "embed_dim = 64",
            "embed_dim = 0",
            "[model] `embed_dim` is 0",
        ),
        (
            "search_factor = 3.0",
            "search_factor = -3.0",
            "[tracker] `search_factor` is -3",
        ),
    ] {
        let config = tmp.path().join("absurd.toml");
        std::fs::write(&config, tiny.replace(from, to)).unwrap();
        let res = dcpt()
            .args(["info", "--config"])
            .arg(&config)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&res.stderr);
        assert_eq!(res.status.code(), Some(1), "{to}: {stderr}");
        assert!(
            stderr.contains("absurd.toml") && stderr.contains(expect),
            "{to}: {stderr}"
        );
    }

    // `convert` without --config checks the values too: a NaN checkpoint is not written.
    let nan = tiny_checkpoint(tmp.path(), Some("backbone.norm.weight"));
    let res = dcpt()
        .args(["convert", "--weights"])
        .arg(&nan)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert_eq!(res.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("backbone.norm.weight") && stderr.contains("NaN"),
        "{stderr}"
    );
    assert!(!out.exists());
}

#[test]
fn refusals_are_plain_messages_even_with_rust_backtrace_set() {
    let tmp = tempfile::tempdir().unwrap();
    let res = dcpt()
        .env("RUST_BACKTRACE", "1")
        .args([
            "forward",
            "--precision",
            "bf16",
            "--kernels",
            "candle",
            "--weights",
        ])
        .arg(tmp.path().join("w.safetensors"))
        .arg("--inputs")
        .arg(tmp.path().join("i.safetensors"))
        .arg("--out")
        .arg(tmp.path().join("o.safetensors"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert_eq!(res.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("--precision bf16"), "{stderr}");
    assert_eq!(
        stderr.trim().lines().count(),
        1,
        "one line, no backtrace: {stderr}"
    );
}

#[test]
fn export_writes_the_graph_and_refuses_what_info_refuses() {
    let tmp = tempfile::tempdir().unwrap();
    let weights = tiny_checkpoint(tmp.path(), None);
    let out = tmp.path().join("tiny.onnx");
    let export = |config: &str, out: &Path| {
        dcpt()
            .args(["export", "--config"])
            .arg(repo().join(config))
            .arg("--weights")
            .arg(&weights)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    let ok = export("configs/tiny.toml", &out);
    let stdout = String::from_utf8_lossy(&ok.stdout);
    assert!(
        ok.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    assert!(
        stdout.contains("template [1, 3, 64, 64]")
            && stdout.contains("pred_boxes [1, 1, 4]")
            && stdout.contains("score_map_br [1, 1, 8, 8]")
            && stdout.contains("opset 17"),
        "{stdout}"
    );
    let bytes = std::fs::read(&out).unwrap();
    assert!(bytes.len() > 4 * 100_000, "{} bytes", bytes.len());

    // Weights that do not fit the config: the error `dcpt info` gives, word for word, and nothing written.
    let mismatched = tmp.path().join("paper.onnx");
    let bad = export("configs/dcpt-vitb-256.toml", &mismatched);
    let info = dcpt()
        .args(["info", "--config"])
        .arg(repo().join("configs/dcpt-vitb-256.toml"))
        .arg("--weights")
        .arg(&weights)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert_eq!(bad.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("has shape"), "{stderr}");
    assert_eq!(stderr, String::from_utf8_lossy(&info.stderr));
    assert!(!mismatched.exists());

    // An output that cannot be written (its parent is a file): an error naming it, no file, no temporary.
    let blocked = tmp.path().join("not-a-dir");
    std::fs::write(&blocked, b"x").unwrap();
    let unwritable = blocked.join("model.onnx");
    let bad = export("configs/tiny.toml", &unwritable);
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert_eq!(bad.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("not-a-dir"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    // An existing directory in the way: the rename fails, the temporary file is removed.
    let dir_in_the_way = tmp.path().join("dir.onnx");
    std::fs::create_dir(&dir_in_the_way).unwrap();
    let bad = export("configs/tiny.toml", &dir_in_the_way);
    assert_eq!(bad.status.code(), Some(1));
    let left: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".tmp"))
        .collect();
    assert!(left.is_empty(), "temporary files left: {left:?}");
    assert!(std::fs::read_dir(&dir_in_the_way).unwrap().next().is_none());
}
