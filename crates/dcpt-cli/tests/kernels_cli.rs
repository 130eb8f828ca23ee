//! `--kernels candle` is honoured by every command that runs the model (`forward`, `eval`, `track`, `profile`,
//! `train`): each reports the kernels its model was built on, and a misspelt value is refused.

use std::path::{Path, PathBuf};
use std::process::Command;

use dcpt_eval::render::{Rgb, RgbImage};

fn dcpt() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dcpt"))
}

fn repo_root() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}

fn run(cmd: &mut Command) -> (bool, String) {
    let out = cmd.output().expect("run dcpt");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

fn run_ok(cmd: &mut Command) -> String {
    let (ok, text) = run(cmd);
    assert!(ok, "dcpt failed:\n{text}");
    text
}

/// Tiny config and seeded random weights for it.
fn tiny(dir: &Path) -> (PathBuf, PathBuf, dcpt_model::ModelConfig) {
    let config = repo_root().join("configs/tiny.toml");
    let cfg = dcpt_model::DcptConfig::from_toml_file(&config)
        .unwrap()
        .model;
    let (varmap, _) =
        dcpt_model::checkpoint::fresh_varmap_model_seeded(&cfg, &candle_core::Device::Cpu, 3)
            .unwrap();
    let weights = dir.join("tiny.safetensors");
    dcpt_model::checkpoint::save_varmap(&varmap, &weights).unwrap();
    (config, weights, cfg)
}

/// A two-sequence benchmark in the UAVDark135 layout, four frames each.
fn benchmark(root: &Path) {
    for (s, name) in ["night01", "night02"].iter().enumerate() {
        let frames = root.join("data_seq").join(name);
        std::fs::create_dir_all(&frames).unwrap();
        let mut anno = String::new();
        for t in 0..4u32 {
            let (x, y, w, h) = (60 + 4 * t + 10 * s as u32, 40 + 2 * t, 30, 22);
            let img = RgbImage::from_fn(192, 128, |px, py| {
                if px >= x && px < x + w && py >= y && py < y + h {
                    Rgb([230, 220, 200])
                } else {
                    Rgb([(px % 17) as u8 + 5, (py % 13) as u8 + 5, 12])
                }
            });
            dcpt_eval::render::write_png(&img, &frames.join(format!("{:05}.png", t + 1))).unwrap();
            anno.push_str(&format!("{x},{y},{w},{h}\n"));
        }
        std::fs::create_dir_all(root.join("anno")).unwrap();
        std::fs::write(root.join("anno").join(format!("{name}.txt")), anno).unwrap();
    }
}

#[test]
fn every_model_command_honours_kernels_candle() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let (config, weights, cfg) = tiny(dir);

    // profile: the default is fused on the CPU; candle when asked.
    let profile = |extra: &[&str]| {
        run_ok(
            dcpt()
                .args(["profile", "--runs", "2", "--warmup", "1", "--config"])
                .arg(&config)
                .args(extra),
        )
    };
    assert!(profile(&[]).contains("kernels: fused, precision: fp32"));
    assert!(profile(&["--kernels", "candle"]).contains("kernels: candle, precision: fp32"));
    // bf16 where AMX runs; where it cannot, `auto` falls back to fp32 and an explicit bf16 says why.
    let auto = profile(&["--precision", "auto"]);
    match dcpt_model::cpu::amx::unavailable_reason() {
        None => {
            assert!(auto.contains("precision: bf16"), "{auto}");
            assert!(profile(&["--precision", "bf16"]).contains("precision: bf16"));
        }
        Some(reason) => {
            assert!(auto.contains("precision: fp32"), "{auto}");
            let (ok, text) = run(dcpt()
                .args(["profile", "--precision", "bf16", "--config"])
                .arg(&config));
            assert!(!ok && text.contains(reason), "{text}");
        }
    }
    let (ok, text) = run(dcpt()
        .args([
            "profile",
            "--precision",
            "bf16",
            "--kernels",
            "candle",
            "--config",
        ])
        .arg(&config));
    assert!(!ok && text.contains("--kernels candle"), "{text}");

    // forward
    let dev = candle_core::Device::Cpu;
    let inputs = dir.join("inputs.safetensors");
    let (t, s) = (cfg.template_size, cfg.search_size);
    candle_core::safetensors::save(
        &std::collections::HashMap::from([
            (
                "input.template".to_string(),
                candle_core::Tensor::randn(0f32, 1.0, (1, 3, t, t), &dev).unwrap(),
            ),
            (
                "input.search".to_string(),
                candle_core::Tensor::randn(0f32, 1.0, (1, 3, s, s), &dev).unwrap(),
            ),
        ]),
        &inputs,
    )
    .unwrap();
    let text = run_ok(
        dcpt()
            .args(["forward", "--kernels", "candle", "--config"])
            .arg(&config)
            .arg("--weights")
            .arg(&weights)
            .arg("--inputs")
            .arg(&inputs)
            .arg("--out")
            .arg(dir.join("out.safetensors")),
    );
    assert!(text.contains("model on candle kernels"), "{text}");

    // track and eval
    let bench = dir.join("bench");
    benchmark(&bench);
    let text = run_ok(
        dcpt()
            .args([
                "track",
                "--quiet",
                "--kernels",
                "candle",
                "--init",
                "60,40,30,22",
            ])
            .arg("--frames")
            .arg(bench.join("data_seq/night01"))
            .arg("--weights")
            .arg(&weights)
            .arg("--config")
            .arg(&config)
            .arg("--out")
            .arg(dir.join("boxes.txt")),
    );
    assert!(text.contains("model on candle kernels"), "{text}");
    let text = run_ok(
        dcpt()
            .args([
                "eval",
                "--bench",
                "uavdark135",
                "--quiet",
                "--kernels",
                "candle",
            ])
            .arg("--data-root")
            .arg(&bench)
            .arg("--weights")
            .arg(&weights)
            .arg("--config")
            .arg(&config)
            .arg("--out")
            .arg(dir.join("results")),
    );
    assert!(text.contains("model on candle kernels"), "{text}");

    // train: a couple of foundation steps on generated data
    let day = dir.join("day");
    run_ok(
        dcpt()
            .args([
                "data",
                "synth",
                "--format",
                "got10k",
                "--sequences",
                "2",
                "--frames",
                "24",
                "--quiet",
            ])
            .arg("--out")
            .arg(&day),
    );
    let text = run_ok(
        dcpt()
            .args([
                "train",
                "--stage",
                "foundation",
                "--kernels",
                "candle",
                "--config",
            ])
            .arg(&config)
            .arg("--data")
            .arg(format!("got10k={}:1", day.display()))
            .args(["--from-scratch", "--out"])
            .arg(dir.join("run"))
            .args([
                "--epochs",
                "1",
                "--samples-per-epoch",
                "8",
                "--batch-size",
                "4",
                "--log-plain",
            ]),
    );
    assert!(text.contains("model on candle kernels"), "{text}");
}

#[test]
fn a_misspelt_kernels_value_is_refused() {
    let (ok, text) = run(dcpt()
        .args(["profile", "--kernels", "fast", "--config"])
        .arg(repo_root().join("configs/tiny.toml")));
    assert!(!ok);
    assert!(text.contains("expected fused or candle"), "{text}");
}
