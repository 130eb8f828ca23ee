//! End-to-end: a new user's pipeline through the binary, as the README gives it — generate data in each real
//! format and check it, train the tiny foundation, then the prompt stage on it, and load both checkpoints in
//! `dcpt forward`-style use (`track`, `eval`), plus the quickstart at smoke size.

use std::path::{Path, PathBuf};
use std::process::Command;

fn dcpt() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dcpt"))
}

fn repo() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}

fn run(cmd: &mut Command) -> (bool, String, String) {
    let out = cmd.output().expect("run dcpt");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn run_ok(cmd: &mut Command) -> String {
    let (ok, stdout, stderr) = run(cmd);
    assert!(ok, "dcpt failed\nstdout: {stdout}\nstderr: {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    stdout + &stderr
}

fn synth(format: &str, out: &Path, night: bool, sequences: &str, frames: &str) {
    let mut cmd = dcpt();
    cmd.args(["data", "synth", "--format", format, "--out"])
        .arg(out);
    if night {
        cmd.arg("--night");
    }
    cmd.args([
        "--sequences",
        sequences,
        "--frames",
        frames,
        "--seed",
        "3",
        "--quiet",
    ]);
    run_ok(&mut cmd);
}

#[test]
fn synth_then_check_every_format() {
    let tmp = tempfile::tempdir().unwrap();
    for (format, night) in [
        ("got10k", false),
        ("lasot", true),
        ("bdd100k-night", true),
        ("uavdark135", true),
    ] {
        let dir = tmp.path().join(format);
        synth(format, &dir, night, "2", "24");
        let report = run_ok(
            dcpt()
                .args(["data", "check", "--format", format, "--root"])
                .arg(&dir),
        );
        assert!(report.contains("sequences"), "{format}: {report}");
    }
    // Nothing usable: a clear failure, not a panic.
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let (ok, _, stderr) = run(dcpt()
        .args(["data", "check", "--format", "got10k", "--root"])
        .arg(&empty));
    assert!(
        !ok && !stderr.contains("panicked") && stderr.contains("error"),
        "{stderr}"
    );
}

#[test]
fn train_foundation_then_prompt_then_track_and_eval() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let config = repo().join("configs/tiny.toml");
    synth("got10k", &t.join("day"), false, "3", "30");
    synth("bdd100k-night", &t.join("night"), true, "2", "30");
    synth("uavdark135", &t.join("bench"), true, "2", "12");

    let foundation = t.join("runs/foundation");
    run_ok(
        dcpt()
            .args(["train", "--stage", "foundation", "--config"])
            .arg(&config)
            .arg("--data")
            .arg(format!("got10k={}:1", t.join("day").display()))
            .args(["--from-scratch", "--out"])
            .arg(&foundation)
            .args([
                "--epochs",
                "1",
                "--samples-per-epoch",
                "32",
                "--batch-size",
                "8",
                "--quiet",
            ]),
    );
    let foundation_weights = foundation.join("weights.safetensors");
    assert!(foundation_weights.exists() && foundation.join("train.jsonl").exists());
    let log = std::fs::read_to_string(foundation.join("train.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 4, "one line per optimiser step: {log}");

    let prompt = t.join("runs/prompt");
    run_ok(
        dcpt()
            .args(["train", "--stage", "prompt", "--config"])
            .arg(&config)
            .arg("--foundation")
            .arg(&foundation_weights)
            .arg("--data")
            .arg(format!("bdd100k-night={}:4", t.join("night").display()))
            .arg("--data")
            .arg(format!("got10k={}:1", t.join("day").display()))
            .arg("--out")
            .arg(&prompt)
            .args([
                "--epochs",
                "1",
                "--samples-per-epoch",
                "16",
                "--batch-size",
                "8",
                "--quiet",
            ]),
    );
    let prompt_weights = prompt.join("weights.safetensors");
    assert!(prompt_weights.exists());

    // The foundation (base model) loads with its run's resolved config; the prompted one with its own.
    let frames = t.join("bench/data_seq");
    let first_seq = std::fs::read_dir(&frames)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .min()
        .unwrap();
    let seq_name = first_seq
        .file_name()
        .unwrap()
        .to_string_lossy()
        .into_owned();
    let anno =
        std::fs::read_to_string(t.join("bench/anno").join(format!("{seq_name}.txt"))).unwrap();
    let init = anno.lines().next().unwrap().trim().to_string();
    let boxes = t.join("boxes.txt");
    run_ok(
        dcpt()
            .args(["track", "--frames"])
            .arg(&first_seq)
            .args(["--init", &init, "--weights"])
            .arg(&foundation_weights)
            .arg("--config")
            .arg(foundation.join("config.toml"))
            .arg("--out")
            .arg(&boxes)
            .arg("--quiet"),
    );
    assert_eq!(std::fs::read_to_string(&boxes).unwrap().lines().count(), 12);

    let out = run_ok(
        dcpt()
            .args(["eval", "--bench", "uavdark135", "--data-root"])
            .arg(t.join("bench"))
            .arg("--weights")
            .arg(&prompt_weights)
            .arg("--config")
            .arg(prompt.join("config.toml"))
            .args(["--name", "DCPT", "--out"])
            .arg(t.join("results"))
            .arg("--quiet"),
    );
    assert!(out.contains("DCPT"), "{out}");
    assert!(t.join("results/DCPT/scores.json").exists());
}

#[test]
fn quickstart_smoke_size_runs_every_step() {
    let tmp = tempfile::tempdir().unwrap();
    let out = run_ok(
        dcpt()
            .args(["quickstart", "--smoke", "--ablation", "--out"])
            .arg(tmp.path().join("qs")),
    );
    assert!(
        out.contains("| Base |") && out.contains("| DCPT |"),
        "{out}"
    );
    // The ablation rows, each trained and scored.
    for row in [
        "| +DCP |",
        "| +DCP +GFA_pp |",
        "| +DCP +GFA_pp +GFA_pb (DCPT) |",
    ] {
        assert!(out.contains(row), "no ablation row {row}: {out}");
    }
    for run in ["prompt", "prompt-dcp", "prompt-dcp-gfapp"] {
        assert!(tmp
            .path()
            .join(format!("qs/runs/{run}/weights.safetensors"))
            .exists());
    }
    assert!(tmp
        .path()
        .join("qs/results/night/plots/success.png")
        .exists());
    // By default it trains on mixed scenes (patterns and photographs) and nights (simple and camera) and
    // benchmarks the patterns scenes under the simple night.
    let summary = std::fs::read_to_string(tmp.path().join("qs/summary.md")).unwrap();
    assert!(
        summary.contains("unseen patterns scenes")
            && summary.contains("simple night and day")
            && summary.contains("trained on mixed scenes and mixed nights"),
        "{summary}"
    );
    // The side-by-side GIF of a night sequence holds one frame per benchmark frame, two panels wide.
    let gif = std::fs::File::open(tmp.path().join("qs/night-side-by-side.gif")).unwrap();
    let mut decoder = gif::DecodeOptions::new().read_info(gif).unwrap();
    let width = decoder.width();
    let mut frames = 0;
    while decoder.read_next_frame().unwrap().is_some() {
        frames += 1;
    }
    assert_eq!(frames, 10);
    let still = image::open(tmp.path().join("qs/night-side-by-side.png")).unwrap();
    assert_eq!(still.width(), 2 * 320 + 4);
    assert!(width as u32 <= still.width());
    // A rerun with other options would skip every step as done and describe options its models were not made
    // with: refused. The same options resume (everything skipped); out-of-range minutes are refused.
    let qs = tmp.path().join("qs");
    let (ok, _, stderr) = run(dcpt()
        .args(["quickstart", "--smoke", "--seed", "8", "--out"])
        .arg(&qs));
    assert!(
        !ok && stderr.contains("holds a quickstart made with other options"),
        "{stderr}"
    );
    let again = run_ok(dcpt().args(["quickstart", "--smoke", "--out"]).arg(&qs));
    assert!(again.contains("| DCPT |"), "{again}");
    for minutes in ["inf", "NaN", "0", "2000"] {
        let (ok, _, stderr) = run(dcpt()
            .args(["quickstart", "--minutes", minutes, "--out"])
            .arg(tmp.path().join("qs-minutes")));
        assert!(
            !ok && stderr.contains("--minutes must be"),
            "{minutes}: {stderr}"
        );
    }
    // `dcpt render` names what is missing.
    let (ok, _, stderr) = run(dcpt()
        .args(["render", "--bench", "uavdark135", "--data-root"])
        .arg(qs.join("data/uavdark135-night"))
        .arg("--results")
        .arg(qs.join("results/night"))
        .args(["--trackers", "Base,Nobody", "--out"])
        .arg(tmp.path().join("x.gif")));
    assert!(
        !ok && stderr.contains("Nobody") && stderr.contains("no result folder"),
        "{stderr}"
    );
    assert!(!tmp.path().join("x.gif").exists());
    // A second run finds everything done and only re-scores.
    let again = run_ok(
        dcpt()
            .args(["quickstart", "--smoke", "--out"])
            .arg(tmp.path().join("qs")),
    );
    assert!(again.contains("already trained"), "{again}");
}

#[test]
fn interrupted_training_resumes_from_the_cli() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    synth("got10k", &t.join("day"), false, "3", "30");
    let run_dir = t.join("run");
    let out = run_ok(
        dcpt()
            .args(["train", "--stage", "foundation", "--config"])
            .arg(repo().join("configs/tiny.toml"))
            .arg("--data")
            .arg(format!("got10k={}:1", t.join("day").display()))
            .args(["--from-scratch", "--out"])
            .arg(&run_dir)
            .args([
                "--epochs",
                "2",
                "--samples-per-epoch",
                "16",
                "--batch-size",
                "8",
                "--max-steps",
                "3",
                "--log-plain",
            ]),
    );
    assert!(
        out.contains("--resume"),
        "an interrupted run says how to continue: {out}"
    );
    assert!(!run_dir.join("weights.safetensors").exists());
    run_ok(
        dcpt()
            .args(["train", "--resume"])
            .arg(&run_dir)
            .arg("--quiet"),
    );
    assert!(run_dir.join("weights.safetensors").exists());
    let log = std::fs::read_to_string(run_dir.join("train.jsonl")).unwrap();
    let steps: Vec<u64> = log
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                .as_u64()
                .unwrap()
        })
        .collect();
    assert_eq!(
        steps,
        vec![1, 2, 3, 4],
        "the resumed run continues the step count: {log}"
    );
}

#[test]
fn train_precision_is_recorded_and_kept_by_resume() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    synth("got10k", &t.join("day"), false, "2", "20");
    let train = |out: &Path, extra: &[&str]| {
        let mut cmd = dcpt();
        cmd.args(["train", "--stage", "foundation", "--config"])
            .arg(repo().join("configs/tiny.toml"))
            .arg("--data")
            .arg(format!("got10k={}:1", t.join("day").display()))
            .args(["--from-scratch", "--out"])
            .arg(out)
            .args([
                "--epochs",
                "1",
                "--samples-per-epoch",
                "16",
                "--batch-size",
                "8",
            ])
            .args(extra);
        cmd
    };
    // bf16 is a backend of the fused kernels: refused on candle's, before a run folder is made.
    let refused = t.join("refused");
    let (ok, _, stderr) = run(&mut train(
        &refused,
        &["--precision", "bf16", "--kernels", "candle", "--quiet"],
    ));
    assert!(!ok && stderr.contains("--kernels candle"), "{stderr}");
    assert!(!refused.join("run.json").exists());

    // No --precision: auto, bf16 where AMX or the AVX-512 BF16 dot products run, fp32 elsewhere; recorded in
    // run.json and kept by --resume.
    let expect = if dcpt_kernels::cpu::detect::available() {
        "bf16"
    } else {
        "fp32"
    };
    let run_dir = t.join("auto");
    let out = run_ok(&mut train(&run_dir, &["--max-steps", "1", "--log-plain"]));
    assert!(out.contains(&format!("{expect} precision")), "{out}");
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("run.json")).unwrap()).unwrap();
    assert_eq!(info["precision"], expect, "{info}");
    let (ok, _, stderr) = run(dcpt().args(["train", "--resume"]).arg(&run_dir).args([
        "--precision",
        "fp32",
        "--quiet",
    ]));
    assert!(
        !ok && stderr.contains("--precision"),
        "--resume keeps the run's precision: {stderr}"
    );
    let out = run_ok(
        dcpt()
            .args(["train", "--resume"])
            .arg(&run_dir)
            .arg("--log-plain"),
    );
    assert!(out.contains(&format!("{expect} precision")), "{out}");
    assert!(run_dir.join("weights.safetensors").exists());
}
