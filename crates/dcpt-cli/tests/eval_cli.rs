//! `dcpt score`, `dcpt eval`, `dcpt track` and `dcpt profile` run as a user runs them.

use std::path::{Path, PathBuf};
use std::process::Command;

use dcpt_eval::render::{Rgb, RgbImage};

fn dcpt() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dcpt"))
}

fn workdir(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("eval_cli_{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn run_ok(cmd: &mut Command) -> String {
    let (ok, text) = run(cmd);
    assert!(ok, "dcpt failed:\n{text}");
    text
}

/// The reference benchmark (`metrics/` in the reference folder), or `None` after reporting the skip.
fn metrics_dir() -> Option<PathBuf> {
    dcpt_model::reference_or_skip!("metrics/expected.json")
        .map(|p| p.parent().unwrap().to_path_buf())
}

fn repo_root() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}

#[test]
fn score_reference_results_matches_expected_json() {
    let dir = workdir("score");
    let Some(m) = metrics_dir() else {
        return;
    };
    let json = dir.join("scores.json");
    let text = run_ok(
        dcpt()
            .args(["score", "--bench", "uavdark135", "--data-root"])
            .arg(&m)
            .arg("--results")
            .arg(m.join("results"))
            .arg("--json")
            .arg(&json)
            .arg("--plots")
            .arg(dir.join("plots")),
    );
    assert!(text.contains("| alpha") && text.contains("70.61"), "{text}");
    let got: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let want: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(m.join("expected.json")).unwrap()).unwrap();
    for t in ["alpha", "beta"] {
        for k in ["success_auc", "precision_20px", "norm_precision_0.2"] {
            let (g, w) = (
                got["trackers"][t][k].as_f64().unwrap(),
                want["trackers"][t][k].as_f64().unwrap(),
            );
            assert!((g - w).abs() < 1e-6, "{t} {k}: {g} vs {w}");
        }
    }
    for f in ["success.png", "precision.svg", "norm_precision.png"] {
        assert!(dir.join("plots").join(f).is_file(), "{f}");
    }
}

#[test]
fn score_reports_bad_annotation_line() {
    let dir = workdir("score_bad");
    std::fs::create_dir_all(dir.join("anno")).unwrap();
    std::fs::create_dir_all(dir.join("results/t")).unwrap();
    std::fs::write(dir.join("anno/a.txt"), "1,2,3,4\n1,2,3\n").unwrap();
    std::fs::write(dir.join("results/t/a.txt"), "1,2,3,4\n1,2,3,4\n").unwrap();
    let out = dcpt()
        .args(["score", "--bench", "otb", "--data-root"])
        .arg(&dir)
        .arg("--results")
        .arg(dir.join("results"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("anno/a.txt:2:") && err.contains("expected 4 numbers"),
        "{err}"
    );
}

/// A two-sequence UAVDark135-layout benchmark with a bright moving box.
fn write_benchmark(root: &Path) {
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
            dcpt_data::image_io::write_png(&img, &frames.join(format!("{:05}.png", t + 1)))
                .unwrap();
            anno.push_str(&format!("{x},{y},{w},{h}\n"));
        }
        std::fs::create_dir_all(root.join("anno")).unwrap();
        std::fs::write(root.join("anno").join(format!("{name}.txt")), anno).unwrap();
    }
}

fn tiny_weights(dir: &Path) -> (PathBuf, PathBuf) {
    let config = repo_root().join("configs/tiny.toml");
    let cfg = dcpt_model::DcptConfig::from_toml_file(&config).expect("tiny config");
    let (varmap, _) =
        dcpt_model::checkpoint::fresh_varmap_model(&cfg.model, &candle_core::Device::Cpu).unwrap();
    let weights = dir.join("tiny.safetensors");
    dcpt_model::checkpoint::save_varmap(&varmap, &weights).unwrap();
    (config, weights)
}

#[test]
fn eval_tracks_resumes_and_scores() {
    let dir = workdir("eval");
    let bench = dir.join("UAVDark135");
    write_benchmark(&bench);
    let (config, weights) = tiny_weights(&dir);
    let results = dir.join("results");
    let eval = |extra: &[&str]| {
        let mut cmd = dcpt();
        cmd.args([
            "eval",
            "--bench",
            "uavdark135",
            "--quiet",
            "--name",
            "tiny",
            "--data-root",
        ])
        .arg(&dir)
        .arg("--weights")
        .arg(&weights)
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(&results)
        .args(extra);
        run_ok(&mut cmd)
    };
    let first = eval(&[]);
    assert!(
        first.contains("tracked 2 sequences, 0 already done"),
        "{first}"
    );
    let tracker = results.join("tiny");
    for seq in ["night01", "night02"] {
        let boxes = std::fs::read_to_string(tracker.join(format!("{seq}.txt"))).unwrap();
        assert_eq!(boxes.lines().count(), 4, "{boxes}");
        assert_eq!(
            std::fs::read_to_string(tracker.join(format!("{seq}_time.txt")))
                .unwrap()
                .lines()
                .count(),
            4
        );
    }
    assert!(tracker.join("scores.json").is_file() && tracker.join("scores.md").is_file());
    assert!(tracker.join("plots/success.png").is_file());

    let again = eval(&[]);
    assert!(
        again.contains("tracked 0 sequences, 2 already done"),
        "{again}"
    );
    std::fs::remove_file(tracker.join("night02.txt")).unwrap();
    let resumed = eval(&[]);
    assert!(
        resumed.contains("tracked 1 sequences, 1 already done"),
        "{resumed}"
    );
    let subset = eval(&["--sequences", "night01"]);
    assert!(subset.contains("(1 sequences)"), "{subset}");

    // The written results read back through `dcpt score`, frames not needed.
    let json = dir.join("scores.json");
    let text = run_ok(
        dcpt()
            .args(["score", "--bench", "uavdark135", "--data-root"])
            .arg(&bench)
            .arg("--results")
            .arg(&results)
            .arg("--json")
            .arg(&json),
    );
    assert!(text.contains("| tiny"), "{text}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let auc = v["trackers"]["tiny"]["success_auc"].as_f64().unwrap();
    assert!((0.0..=100.0).contains(&auc));
    assert!(v["trackers"]["tiny"]["fps"].as_f64().unwrap() > 0.0);
}

#[test]
fn track_writes_boxes_and_renders() {
    let dir = workdir("track");
    write_benchmark(&dir.join("bench"));
    let (config, weights) = tiny_weights(&dir);
    let boxes = dir.join("boxes.txt");
    let text = run_ok(
        dcpt()
            .args(["track", "--init", "60,40,30,22", "--frames"])
            .arg(dir.join("bench/data_seq/night01"))
            .arg("--weights")
            .arg(&weights)
            .arg("--config")
            .arg(&config)
            .arg("--out")
            .arg(&boxes)
            .arg("--render")
            .arg(dir.join("render")),
    );
    assert!(text.contains("fps"), "{text}");
    let lines: Vec<String> = std::fs::read_to_string(&boxes)
        .unwrap()
        .lines()
        .map(String::from)
        .collect();
    assert_eq!(lines.len(), 4);
    assert_eq!(lines[0], "60,40,30,22");
    assert_eq!(std::fs::read_dir(dir.join("render")).unwrap().count(), 4);
}

#[test]
fn track_refuses_a_file_another_run_writes_and_a_frame_gap_under_gt() {
    let dir = workdir("track_guard");
    write_benchmark(&dir.join("bench"));
    let (config, weights) = tiny_weights(&dir);
    let frames = dir.join("bench/data_seq/night01");
    let gt = dir.join("bench/anno/night01.txt");
    let track = |frames: &Path, out: &Path, extra: &[&str]| {
        let mut cmd = dcpt();
        cmd.args(["track", "-q", "--init", "60,40,30,22", "--frames"])
            .arg(frames)
            .arg("--weights")
            .arg(&weights)
            .arg("--config")
            .arg(&config)
            .arg("--out")
            .arg(out)
            .args(extra);
        run(&mut cmd)
    };

    // Another writer holds the file (as a running `dcpt track` does): refused, the file untouched.
    let boxes = dir.join("boxes.txt");
    std::fs::write(&boxes, "1,2,3,4\n").unwrap();
    let held = std::fs::File::open(&boxes).unwrap();
    held.try_lock().unwrap();
    let (ok, text) = track(&frames, &boxes, &[]);
    assert!(
        !ok && text.contains("being written by another `dcpt track`"),
        "{text}"
    );
    assert_eq!(std::fs::read_to_string(&boxes).unwrap(), "1,2,3,4\n");
    drop(held);
    let (ok, text) = track(&frames, &boxes, &[]);
    assert!(ok, "{text}");
    assert_eq!(std::fs::read_to_string(&boxes).unwrap().lines().count(), 4);

    // A hidden companion file (macOS's `._` AppleDouble) is no frame.
    std::fs::write(frames.join("._00001.png"), b"\x00\x05\x16\x07Mac OS X").unwrap();
    let (ok, text) = track(&frames, &boxes, &[]);
    assert!(ok, "{text}");

    // A missing frame would shift every later box onto another frame's row of --gt.
    std::fs::remove_file(frames.join("00002.png")).unwrap();
    let gt_arg = gt.to_str().unwrap();
    let plots = dir.join("plots");
    let plots_arg = plots.to_str().unwrap();
    let (ok, text) = track(&frames, &boxes, &["--gt", gt_arg, "--plots", plots_arg]);
    assert!(!ok && text.contains("frame number 2 is missing"), "{text}");
    // Without ground truth the folder is tracked as it is.
    let (ok, text) = track(&frames, &boxes, &[]);
    assert!(ok, "{text}");
    assert_eq!(std::fs::read_to_string(&boxes).unwrap().lines().count(), 3);
}

#[test]
fn profile_reports_params_flops_fps() {
    let text = run_ok(
        dcpt()
            .args(["profile", "--runs", "3", "--warmup", "1", "--config"])
            .arg(repo_root().join("configs/tiny.toml")),
    );
    assert!(
        text.contains("parameters:") && text.contains("FLOPs per forward") && text.contains("fps"),
        "{text}"
    );
    // The times say what produced them: the CPU's model and the threads, beside the device.
    let named = match dcpt_model::cpu_model() {
        Some(model) => format!("device: cpu ({model}, "),
        None => "device: cpu (".to_string(),
    };
    assert!(
        text.contains(&named) && text.contains(" threads), kernels:"),
        "{text}"
    );
}

/// Results are tied to what made them: other weights under the same name are refused (or replaced with
/// --retrack), a folder without a manifest is refused, the default name of a run's `weights.safetensors` is the
/// run's folder, `--sequences a,a` counts a once, and frames without annotation or beyond it are reported.
#[test]
fn eval_results_are_tied_to_the_weights_that_made_them() {
    let dir = workdir("manifest");
    let bench = dir.join("UAVDark135");
    write_benchmark(&bench);
    let (config, weights_a) = tiny_weights(&dir);
    let cfg = dcpt_model::DcptConfig::from_toml_file(&config).unwrap();
    let run = dir.join("runs/prompt");
    std::fs::create_dir_all(&run).unwrap();
    let (varmap, _) =
        dcpt_model::checkpoint::fresh_varmap_model_seeded(&cfg.model, &candle_core::Device::Cpu, 7)
            .unwrap();
    let weights_b = run.join("weights.safetensors");
    dcpt_model::checkpoint::save_varmap(&varmap, &weights_b).unwrap();
    let results = dir.join("results");
    let eval = |weights: &Path, extra: &[&str]| {
        let mut cmd = dcpt();
        cmd.args(["eval", "--bench", "uavdark135", "--quiet", "--data-root"])
            .arg(&dir)
            .arg("--weights")
            .arg(weights)
            .arg("--config")
            .arg(&config)
            .arg("--out")
            .arg(&results)
            .args(extra);
        cmd.output().unwrap()
    };
    let text = |o: &std::process::Output| {
        format!(
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        )
    };

    let first = eval(&weights_a, &["--name", "t"]);
    assert!(first.status.success(), "{}", text(&first));
    let other = eval(&weights_b, &["--name", "t"]);
    let msg = text(&other);
    assert_eq!(other.status.code(), Some(1), "{msg}");
    assert!(
        msg.contains("results of another run")
            && msg.contains("weights")
            && msg.contains("--retrack"),
        "{msg}"
    );
    let retracked = eval(&weights_b, &["--name", "t", "--retrack"]);
    let msg = text(&retracked);
    assert!(
        retracked.status.success() && msg.contains("tracked 2 sequences, 0 already done"),
        "{msg}"
    );
    let resumed = eval(&weights_b, &["--name", "t"]);
    assert!(text(&resumed).contains("tracked 0 sequences, 2 already done"));

    // A damaged time file only feeds FPS: scoring notes it and goes on, and a resume tracks that sequence again.
    let times = results.join("t/night01_time.txt");
    std::fs::write(&times, b"0.01\n0.0\xff\n").unwrap();
    let scored = dcpt()
        .args(["score", "--bench", "uavdark135", "--data-root"])
        .arg(&dir)
        .arg("--results")
        .arg(&results)
        .args(["--trackers", "t"])
        .output()
        .unwrap();
    let msg = text(&scored);
    assert!(
        scored.status.success()
            && msg.contains("night01_time.txt")
            && msg.contains("left out of FPS"),
        "{msg}"
    );
    let resumed = eval(&weights_b, &["--name", "t"]);
    assert!(
        text(&resumed).contains("tracked 1 sequences, 1 already done"),
        "{}",
        text(&resumed)
    );
    assert!(dcpt_eval::results::read_times(&times).is_ok());

    // A manifest that records no sequence yet (a run killed in its first), beside a file of the user's: the run
    // starts, leaving the file alone.
    std::fs::write(results.join("t/notes.txt"), "mine\n").unwrap();
    let manifest_path = results.join("t/manifest.json");
    let mut manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&manifest_path).unwrap()).unwrap();
    manifest["sequences"] = serde_json::json!({});
    std::fs::write(&manifest_path, manifest.to_string()).unwrap();
    let restarted = eval(&weights_b, &["--name", "t"]);
    assert!(
        restarted.status.success()
            && text(&restarted).contains("tracked 2 sequences, 0 already done"),
        "{}",
        text(&restarted)
    );
    assert_eq!(
        std::fs::read_to_string(results.join("t/notes.txt")).unwrap(),
        "mine\n"
    );
    // The other kernels' boxes differ in the last digits and their speed by several times: not mixed in.
    let candle = eval(&weights_b, &["--name", "t", "--kernels", "candle"]);
    let msg = text(&candle);
    assert_eq!(candle.status.code(), Some(1), "{msg}");
    assert!(
        msg.contains("kernels fused vs candle (--kernels fused continues them)"),
        "{msg}"
    );

    // Results nobody recorded: refused.
    std::fs::create_dir_all(results.join("old")).unwrap();
    std::fs::write(results.join("old/night01.txt"), "1,1,1,1\n").unwrap();
    let msg = text(&eval(&weights_a, &["--name", "old"]));
    assert!(msg.contains("without a manifest.json"), "{msg}");

    // Default name from the run folder; duplicates in --sequences count once; unannotated and extra frames.
    std::fs::create_dir_all(bench.join("data_seq/night03")).unwrap();
    std::fs::copy(
        bench.join("data_seq/night01/00001.png"),
        bench.join("data_seq/night03/00001.png"),
    )
    .unwrap();
    std::fs::copy(
        bench.join("data_seq/night01/00004.png"),
        bench.join("data_seq/night01/00005.png"),
    )
    .unwrap();
    let named = eval(&weights_b, &["--sequences", "night01,night01"]);
    let msg = text(&named);
    assert!(named.status.success(), "{msg}");
    assert!(results.join("prompt/night01.txt").is_file(), "{msg}");
    assert!(msg.contains("(1 sequences)"), "{msg}");
    assert!(
        msg.contains("have no annotation file") && msg.contains("night03"),
        "{msg}"
    );
    assert!(
        msg.contains("the last 1 frames (00005.png) are not tracked"),
        "{msg}"
    );
}

#[test]
fn eval_refuses_mixed_frame_sizes_and_reports_names_not_utf8() {
    let dir = workdir("mixed_sizes");
    let bench = dir.join("UAVDark135");
    write_benchmark(&bench);
    let (config, weights) = tiny_weights(&dir);
    let results = dir.join("results");
    let eval = || {
        run(dcpt()
            .args(["eval", "--bench", "uavdark135", "--quiet", "--name", "t"])
            .arg("--data-root")
            .arg(&dir)
            .arg("--weights")
            .arg(&weights)
            .arg("--config")
            .arg(&config)
            .arg("--out")
            .arg(&results))
    };
    // A frame of another size: the sequence's boxes are pixel positions, so it is refused before anything is
    // tracked (the other sequence too), naming the frame and both sizes.
    let frame = bench.join("data_seq/night02/00003.png");
    let original = std::fs::read(&frame).unwrap();
    dcpt_data::image_io::write_png(&RgbImage::new(128, 192), &frame).unwrap();
    let (ok, msg) = eval();
    assert!(!ok, "{msg}");
    assert!(
        msg.contains("1 of the 2 sequences to track cannot be tracked")
            && msg.contains("night02")
            && msg.contains("00003.png: 128x192")
            && msg.contains("is 192x128")
            && msg.contains("--sequences"),
        "{msg}"
    );
    assert!(!results.join("t/night01.txt").exists(), "{msg}");
    std::fs::write(&frame, original).unwrap();

    // A sequence whose name is not UTF-8 cannot be named in results: left out, and said so.
    #[cfg(unix)]
    {
        use std::ffi::OsStr;
        use std::os::unix::ffi::OsStrExt;
        let odd = OsStr::from_bytes(b"night\xff03");
        let mut anno = odd.to_os_string();
        anno.push(".txt");
        std::fs::create_dir_all(bench.join("data_seq").join(odd)).unwrap();
        for f in ["00001.png", "00002.png"] {
            std::fs::copy(
                bench.join("data_seq/night01").join(f),
                bench.join("data_seq").join(odd).join(f),
            )
            .unwrap();
        }
        std::fs::write(bench.join("anno").join(&anno), "60,40,30,22\n61,40,30,22\n").unwrap();
    }
    let (ok, msg) = eval();
    assert!(ok, "{msg}");
    assert!(msg.contains("tracked 2 sequences"), "{msg}");
    #[cfg(unix)]
    assert!(
        msg.contains("1 sequence file(s)/folder(s) left out")
            && msg.contains("not UTF-8")
            && msg.contains("night\u{FFFD}03.txt"),
        "{msg}"
    );
    #[cfg(unix)]
    {
        let (ok, msg) = run(dcpt()
            .args(["score", "--bench", "uavdark135", "--data-root"])
            .arg(&bench)
            .arg("--results")
            .arg(&results));
        assert!(
            ok && msg.contains("left out") && msg.contains("not UTF-8"),
            "{msg}"
        );
    }
}

/// Runs dcpt and returns whether it succeeded, with its stdout and stderr together.
fn run(cmd: &mut Command) -> (bool, String) {
    let out = cmd.output().expect("run dcpt");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

/// `--kernels candle` and `--precision` are honoured by every command that runs the model (`forward`,
/// `eval`, `track`, `profile`, `train`): each reports what its model was built on.
#[test]
fn every_model_command_honours_kernels_candle() {
    let dir = &workdir("kernels");
    let (config, weights) = tiny_weights(dir);
    let cfg = dcpt_model::DcptConfig::from_toml_file(&config)
        .unwrap()
        .model;

    // profile: the default is fused on the CPU; candle when asked.
    let profile = |extra: &[&str]| {
        run_ok(
            dcpt()
                .args(["profile", "--runs", "2", "--warmup", "1", "--config"])
                .arg(&config)
                .args(extra),
        )
    };
    assert!(profile(&["--precision", "fp32"]).contains("kernels: fused, precision: fp32"));
    // candle's ops have no bf16 path: the default (auto) is fp32 there on every CPU.
    assert!(profile(&["--kernels", "candle"]).contains("kernels: candle, precision: fp32"));
    // bf16 where AMX runs; where it cannot, `auto` (also the default) takes int8-bf16 on the AVX-512 BF16 dot
    // products, int8 on other AVX2 CPUs (fp32 below AVX2). An explicit bf16 runs on the dot products where the
    // CPU has them, and elsewhere says why not.
    use dcpt_kernels::cpu::detect::{self, Bf16Unit, Isa};
    let auto = profile(&["--precision", "auto"]);
    let default = profile(&[]);
    // What auto takes without the AMX tiles (here, or under DCPT_NO_AMX), up to the " (on …)" that follows.
    let without_amx = if detect::isa() >= Isa::Avx512 && detect::cpu_has_avx512_bf16() {
        "kernels: fused, precision: int8-bf16 ("
    } else if detect::isa() >= Isa::Avx2 {
        "kernels: fused, precision: int8 ("
    } else {
        "kernels: fused, precision: fp32 ("
    };
    if detect::bf16_unit() == Ok(Bf16Unit::AmxTiles) {
        assert!(auto.contains("kernels: fused, precision: bf16"), "{auto}");
        assert!(
            default.contains("kernels: fused, precision: bf16"),
            "{default}"
        );
    } else {
        assert!(auto.contains(without_amx), "{auto}");
        assert!(default.contains(without_amx), "{default}");
        // Where auto chose int8 or int8-bf16, the log says so and names the parity path; an explicit choice
        // is not annotated.
        let noted = default.contains("auto's choice on this CPU; --precision fp32");
        assert_eq!(noted, !without_amx.contains("fp32"), "{default}");
        assert!(!profile(&["--precision", "fp32"]).contains("auto's choice"));
    }
    let explicit_bf16 = |env: Option<&str>| {
        let mut cmd = dcpt();
        if let Some(var) = env {
            cmd.env(var, "1");
        }
        run(cmd
            .args([
                "profile",
                "--runs",
                "2",
                "--warmup",
                "1",
                "--precision",
                "bf16",
                "--config",
            ])
            .arg(&config))
    };
    let (ok, text) = explicit_bf16(None);
    match detect::unavailable_reason() {
        None => assert!(ok && text.contains("precision: bf16"), "{text}"),
        Some(reason) => assert!(!ok && text.contains(reason), "{text}"),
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
    // DCPT_NO_AMX takes the no-AMX path on any CPU: the default falls back to int8-bf16 on the AVX-512 BF16
    // dot products, else int8 (fp32 below AVX2); bf16 runs on the dot products where the CPU has them and is
    // refused elsewhere.
    let no_amx = |extra: &[&str]| {
        run(dcpt()
            .env(detect::DISABLE_ENV, "1")
            .args(["profile", "--runs", "2", "--warmup", "1", "--config"])
            .arg(&config)
            .args(extra))
    };
    let (ok, text) = no_amx(&[]);
    assert!(ok && text.contains(without_amx), "{text}");
    let (ok, text) = explicit_bf16(Some(detect::DISABLE_ENV));
    if detect::isa() >= Isa::Avx512 && detect::cpu_has_avx512_bf16() {
        assert!(ok && text.contains("precision: bf16"), "{text}");
    } else {
        assert!(!ok && text.contains("DCPT_NO_AMX is set"), "{text}");
    }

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
    let forward = |extra: &[&str]| {
        run_ok(
            dcpt()
                .arg("forward")
                .args(extra)
                .arg("--config")
                .arg(&config)
                .arg("--weights")
                .arg(&weights)
                .arg("--inputs")
                .arg(&inputs)
                .arg("--out")
                .arg(dir.join("out.safetensors")),
        )
    };
    let text = forward(&["--kernels", "candle"]);
    assert!(text.contains("model on candle kernels"), "{text}");
    // `forward` is the parity tool: fp32 unless asked, where the other commands default to auto.
    let text = forward(&[]);
    assert!(text.contains("model on fused kernels, fp32"), "{text}");

    // track and eval
    let bench = dir.join("bench");
    write_benchmark(&bench);
    let text = run_ok(
        dcpt()
            .args(["track", "--kernels", "candle", "--init", "60,40,30,22"])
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

/// `dcpt eval` with the test benchmark of `dir` and the tiny config's weights, into `results`.
fn eval_cmd(dir: &Path, config: &Path, weights: &Path, results: &Path, extra: &[&str]) -> Command {
    let mut cmd = dcpt();
    cmd.args(["eval", "--bench", "uavdark135", "--quiet", "--data-root"])
        .arg(dir)
        .arg("--weights")
        .arg(weights)
        .arg("--config")
        .arg(config)
        .arg("--out")
        .arg(results)
        .args(extra);
    cmd
}

/// A failed start (a config the weights do not fit) writes nothing, so the corrected command then runs; a
/// second `dcpt eval` into a folder another one holds is refused naming the lock and its pid, and a lock
/// file left by a dead run does not block.
#[test]
fn eval_writes_nothing_before_it_can_start_and_one_run_holds_a_folder() {
    let dir = workdir("start_and_lock");
    write_benchmark(&dir.join("UAVDark135"));
    let (config, weights) = tiny_weights(&dir);
    let results = dir.join("results");
    let wrong = dir.join("deeper.toml");
    std::fs::write(
        &wrong,
        std::fs::read_to_string(&config)
            .unwrap()
            .replace("depth = 4", "depth = 5"),
    )
    .unwrap();
    let (ok, msg) = run(&mut eval_cmd(
        &dir,
        &wrong,
        &weights,
        &results,
        &["--name", "t"],
    ));
    assert!(!ok, "{msg}");
    assert!(
        !results.join("t").exists(),
        "a run that could not start left {:?}",
        std::fs::read_dir(results.join("t")).map(|d| d.count())
    );
    let (ok, msg) = run(&mut eval_cmd(
        &dir,
        &config,
        &weights,
        &results,
        &["--name", "t"],
    ));
    assert!(
        ok && msg.contains("tracked 2 sequences, 0 already done"),
        "{msg}"
    );

    // Another run holds the folder (this test process, through the same lock).
    let folder = dcpt_eval::ResultDir::new(results.join("u"));
    let held = folder.lock().unwrap();
    let (ok, msg) = run(&mut eval_cmd(
        &dir,
        &config,
        &weights,
        &results,
        &["--name", "u"],
    ));
    assert!(!ok, "{msg}");
    assert!(
        msg.contains(&folder.lock_path().display().to_string())
            && msg.contains(&format!("process {}", std::process::id())),
        "{msg}"
    );
    assert!(!folder.manifest_path().exists(), "{msg}");
    drop(held);
    // What a killed run leaves: the lock file with its pid, no lock held.
    std::fs::write(folder.lock_path(), "4194303999\n").unwrap();
    let (ok, msg) = run(&mut eval_cmd(
        &dir,
        &config,
        &weights,
        &results,
        &["--name", "u"],
    ));
    assert!(ok && msg.contains("tracked 2 sequences"), "{msg}");
}

/// A name is one folder name (`--name ..` is refused and deletes nothing), and `--retrack` never deletes
/// files no manifest lists: pointed at a benchmark's annotation folder it refuses.
#[test]
fn eval_names_stay_inside_out_and_retrack_deletes_only_its_own_files() {
    let dir = workdir("names");
    let bench = dir.join("UAVDark135");
    write_benchmark(&bench);
    let (config, weights) = tiny_weights(&dir);
    let results = dir.join("results");
    std::fs::create_dir_all(&results).unwrap();
    std::fs::write(dir.join("victim.txt"), "keep\n").unwrap();
    for name in ["..", ".", "", "a/../.."] {
        let (ok, msg) = run(&mut eval_cmd(
            &dir,
            &config,
            &weights,
            &results,
            &["--name", name, "--retrack"],
        ));
        assert!(
            !ok && msg.contains("--name") && msg.contains("tracker name"),
            "{name}: {msg}"
        );
    }
    assert!(dir.join("victim.txt").is_file());
    let (ok, msg) = run(&mut eval_cmd(
        &dir,
        &config,
        &weights,
        &bench,
        &["--name", "anno", "--retrack"],
    ));
    // Refused before anything is deleted: a result folder inside the benchmark is an output over an input (and
    // `--retrack` deletes only files a manifest lists: `replace_deletes_only_the_files_a_manifest_lists`).
    assert!(
        !ok && msg.contains("inside the benchmark's annotation folder"),
        "{msg}"
    );
    for seq in ["night01", "night02"] {
        assert_eq!(
            std::fs::read_to_string(bench.join(format!("anno/{seq}.txt")))
                .unwrap()
                .lines()
                .count(),
            4
        );
    }
}

/// `--trackers a,a` scores `a` once; `render --trackers ""` says the list is empty.
#[test]
fn tracker_lists_are_deduplicated_and_an_empty_one_is_refused() {
    let dir = workdir("tracker_lists");
    std::fs::create_dir_all(dir.join("anno")).unwrap();
    std::fs::create_dir_all(dir.join("results/t")).unwrap();
    std::fs::write(dir.join("anno/a.txt"), "1,2,3,4\n1,2,3,4\n").unwrap();
    std::fs::write(dir.join("results/t/a.txt"), "1,2,3,4\n1,2,3,4\n").unwrap();
    let text = run_ok(
        dcpt()
            .args([
                "score",
                "--bench",
                "otb",
                "--trackers",
                "t,t",
                "--data-root",
            ])
            .arg(&dir)
            .arg("--results")
            .arg(dir.join("results")),
    );
    assert_eq!(text.matches("| t ").count(), 1, "{text}");
    let (ok, msg) = run(dcpt()
        .args(["render", "--bench", "otb", "--trackers", "", "--data-root"])
        .arg(&dir)
        .arg("--results")
        .arg(dir.join("results"))
        .arg("--out")
        .arg(dir.join("r.gif")));
    assert!(
        !ok && msg.contains("--trackers") && msg.contains("list of trackers is empty"),
        "{msg}"
    );
}

/// Outputs are refused, before anything is written, where they would land in an input: `eval` results inside
/// the benchmark, a `render` inside the benchmark or over the result folders, `convert --out` over its input.
#[test]
fn outputs_inside_or_over_inputs_are_refused() {
    let dir = workdir("outputs_over_inputs");
    let bench = dir.join("UAVDark135");
    write_benchmark(&bench);
    let (config, weights) = tiny_weights(&dir);
    let listing = |p: &Path| {
        let mut v: Vec<PathBuf> = walk(p);
        v.sort();
        v
    };
    let before = listing(&bench);
    let (ok, text) = run(dcpt()
        .args(["eval", "--bench", "uavdark135", "--data-root"])
        .arg(&bench)
        .arg("--weights")
        .arg(&weights)
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(bench.join("data_seq"))
        .args(["--name", "T", "--quiet"]));
    assert!(
        !ok && text.contains("is inside the benchmark's frames folder"),
        "{text}"
    );
    let results = dir.join("results");
    std::fs::create_dir_all(results.join("T")).unwrap();
    for (out, expected) in [
        (
            bench.join("data_seq/night01/"),
            "is inside the benchmark's frames folder",
        ),
        (
            bench.join("anno/render.mp4"),
            "is inside the benchmark's annotation folder",
        ),
        (results.join("T/"), "is inside the --results folder"),
    ] {
        let (ok, text) = run(dcpt()
            .args(["render", "--bench", "uavdark135", "--data-root"])
            .arg(&bench)
            .arg("--results")
            .arg(&results)
            .args(["--trackers", "T", "--out"])
            .arg(&out));
        assert!(!ok && text.contains(expected), "{}: {text}", out.display());
    }
    assert_eq!(listing(&bench), before, "an input changed");
    let copy = dir.join("copy.safetensors");
    std::fs::copy(&weights, &copy).unwrap();
    let bytes = std::fs::read(&copy).unwrap();
    let (ok, text) = run(dcpt()
        .args(["convert", "--weights"])
        .arg(&copy)
        .arg("--out")
        .arg(&copy));
    assert!(!ok && text.contains("is the --weights input"), "{text}");
    assert_eq!(std::fs::read(&copy).unwrap(), bytes);
}

fn walk(p: &Path) -> Vec<PathBuf> {
    let mut out = vec![p.to_path_buf()];
    if p.is_dir() {
        for e in std::fs::read_dir(p).unwrap() {
            out.extend(walk(&e.unwrap().path()));
        }
    }
    out
}

/// `render` refuses a NaN result row with its file and line, as `score` does.
#[test]
fn render_refuses_a_nan_result_row() {
    let dir = workdir("render_nan");
    let bench = dir.join("UAVDark135");
    write_benchmark(&bench);
    let tracker = dir.join("results/nan");
    std::fs::create_dir_all(&tracker).unwrap();
    for entry in std::fs::read_dir(bench.join("anno")).unwrap() {
        let anno = entry.unwrap().path();
        let mut rows: Vec<String> = std::fs::read_to_string(&anno)
            .unwrap()
            .lines()
            .map(String::from)
            .collect();
        rows[1] = "NaN,NaN,NaN,NaN".into();
        std::fs::write(
            tracker.join(anno.file_name().unwrap()),
            rows.join("\n") + "\n",
        )
        .unwrap();
    }
    let (ok, msg) = run(dcpt()
        .args([
            "render",
            "--bench",
            "uavdark135",
            "--trackers",
            "nan",
            "--data-root",
        ])
        .arg(&bench)
        .arg("--results")
        .arg(dir.join("results"))
        .arg("--out")
        .arg(dir.join("r.gif")));
    assert!(
        !ok && msg.contains(".txt:2: the result box is NaN"),
        "{msg}"
    );
    assert!(!dir.join("r.gif").exists());
}
