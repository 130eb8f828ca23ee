//! `dcpt data check` and `dcpt train` on damaged input and in awkward situations, run as a user runs them.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn dcpt() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dcpt"))
}

fn repo_root() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn synth_got10k(out: &Path, sequences: &str, frames: &str) {
    let o = dcpt()
        .args(["data", "synth", "--format", "got10k", "--out"])
        .arg(out)
        .args([
            "--sequences",
            sequences,
            "--frames",
            frames,
            "--seed",
            "5",
            "--quiet",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
}

fn check(root: &Path, decode: &str) -> Output {
    dcpt()
        .args(["data", "check", "--format", "got10k", "--root"])
        .arg(root)
        .args(["--decode", decode])
        .output()
        .unwrap()
}

#[test]
fn data_check_decodes_n_frames_a_sequence_and_fails_on_problems() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("got");
    synth_got10k(&root, "2", "24");
    let clean = check(&root, "2");
    assert!(clean.status.success(), "{}", text(&clean));
    assert!(
        text(&clean).contains("decoded      4 of 4 sampled visible frames"),
        "{}",
        text(&clean)
    );

    // A truncated frame in the middle: the first and last frames do not show it, 24 a sequence do.
    let frame = root.join("train/GOT-10k_Train_000001/00000012.jpg");
    let bytes = std::fs::read(&frame).unwrap();
    std::fs::write(&frame, &bytes[..bytes.len() / 2]).unwrap();
    assert!(check(&root, "2").status.success());
    let damaged = check(&root, "24");
    let msg = text(&damaged);
    assert_eq!(damaged.status.code(), Some(1), "{msg}");
    assert!(
        msg.contains("00000012.jpg")
            && msg.contains("truncated JPEG")
            && msg.contains("1 problem in"),
        "{msg}"
    );
    std::fs::write(&frame, &bytes).unwrap();

    // A missing frame is one problem, counted once: the decode pass does not count it again as unreadable.
    std::fs::remove_file(&frame).unwrap();
    let missing = check(&root, "24");
    let msg = text(&missing);
    assert_eq!(missing.status.code(), Some(1), "{msg}");
    assert!(
        msg.contains("1  missing frame") && msg.contains("error: 1 problem in"),
        "{msg}"
    );
    assert!(!msg.contains("unreadable frame"), "{msg}");
    std::fs::write(&frame, &bytes).unwrap();

    // A NaN row is a counted skip, and a problem for the exit status.
    let gt = root.join("train/GOT-10k_Train_000002/groundtruth.txt");
    let rows = std::fs::read_to_string(&gt).unwrap();
    let mut lines: Vec<&str> = rows.lines().collect();
    lines[3] = "NaN,NaN,NaN,NaN";
    std::fs::write(&gt, lines.join("\n")).unwrap();
    let nan = check(&root, "2");
    let msg = text(&nan);
    assert_eq!(nan.status.code(), Some(1), "{msg}");
    assert!(
        msg.contains("NaN or negative box") && msg.contains("groundtruth.txt:4"),
        "{msg}"
    );
}

/// Boxes no loader can fault without the image: wholly off the frame, or normalised to 0..1. `data check`
/// compares them with the frames it decodes and fails, naming the frame.
#[test]
fn data_check_flags_boxes_off_their_frames_or_normalised() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("got");
    synth_got10k(&root, "2", "20");
    let seq = root.join("train/GOT-10k_Train_000001");
    let gt = seq.join("groundtruth.txt");
    let rows = std::fs::read_to_string(&gt).unwrap();
    let normalised: Vec<String> = rows
        .lines()
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
            format!(
                "{},{},{},{}",
                v[0] / 1e3,
                v[1] / 1e3,
                v[2] / 1e3,
                v[3] / 1e3
            )
        })
        .collect();
    std::fs::write(&gt, normalised.join("\n")).unwrap();
    let gt2 = root.join("train/GOT-10k_Train_000002/groundtruth.txt");
    let far: Vec<&str> = rows.lines().map(|_| "100000,100000,40,40").collect();
    std::fs::write(&gt2, far.join("\n")).unwrap();
    let o = check(&root, "2");
    let msg = text(&o);
    assert_eq!(o.status.code(), Some(1), "{msg}");
    assert!(
        msg.contains("suspect      4 boxes of the decoded frames")
            && msg.contains("2  box outside its frame")
            && msg.contains("2  box under a pixel on a side (coordinates normalised to 0..1?)")
            && msg.contains(
                "GOT-10k_Train_000002/00000001.jpg: box [100000.0, 100000.0, 40.0, 40.0]"
            )
            && msg.contains("error: 4 problems in"),
        "{msg}"
    );
}

/// A few sub-pixel boxes among normal ones are in real releases (COCO train2017 has some): a note, no failure.
#[test]
fn data_check_notes_a_few_sub_pixel_boxes_without_failing() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("got");
    synth_got10k(&root, "1", "20");
    let gt = root.join("train/GOT-10k_Train_000001/groundtruth.txt");
    let rows: Vec<String> = std::fs::read_to_string(&gt)
        .unwrap()
        .lines()
        .enumerate()
        .map(|(i, l)| {
            let v: Vec<&str> = l.split(',').collect();
            if i % 2 == 0 {
                format!("{},{},0.5,{}", v[0], v[1], v[3])
            } else {
                l.to_string()
            }
        })
        .collect();
    std::fs::write(&gt, rows.join("\n")).unwrap();
    let o = check(&root, "4");
    let msg = text(&o);
    assert_eq!(o.status.code(), Some(0), "{msg}");
    assert!(
        msg.contains("note ")
            && msg.contains("under a pixel on a side")
            && !msg.contains("suspect"),
        "{msg}"
    );
}

fn train(out: &Path, data: &str, extra: &[&str]) -> Command {
    let mut cmd = dcpt();
    cmd.args(["train", "--stage", "foundation", "--config"])
        .arg(repo_root().join("configs/tiny.toml"))
        .arg("--data")
        .arg(data)
        .args(["--from-scratch", "--out"])
        .arg(out)
        .args(["--samples-per-epoch", "32", "--batch-size", "8", "--quiet"])
        .args(extra);
    cmd
}

#[test]
fn failed_starts_leave_nothing_or_a_restartable_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let day = tmp.path().join("day");
    synth_got10k(&day, "3", "30");
    let data = format!("got10k={}:1", day.display());
    let out = tmp.path().join("runs/f");

    // Bad --data: refused before the folder exists.
    for bad in [
        format!("got10k={}:1", tmp.path().join("absent").display()),
        format!("got10k={}:0", day.display()),
    ] {
        let o = train(&out, &bad, &["--epochs", "1"]).output().unwrap();
        assert_eq!(o.status.code(), Some(1), "{}", text(&o));
        assert!(!out.exists(), "{bad}: {} was created", out.display());
    }
    // Data whose every row the reader refuses: the error says what it left out, and why.
    let broken = tmp.path().join("broken");
    synth_got10k(&broken, "2", "25");
    for seq in ["GOT-10k_Train_000001", "GOT-10k_Train_000002"] {
        let gt = broken.join("train").join(seq).join("groundtruth.txt");
        // Decimal commas, as a spreadsheet in some locales writes them: "103,3156;43,5975;...".
        let rows = std::fs::read_to_string(&gt)
            .unwrap()
            .replace(',', ";")
            .replace('.', ",");
        std::fs::write(&gt, rows).unwrap();
    }
    let o = train(
        &out,
        &format!("got10k={}:1", broken.display()),
        &["--epochs", "1"],
    )
    .output()
    .unwrap();
    let msg = text(&o);
    assert_eq!(o.status.code(), Some(1), "{msg}");
    assert!(
        msg.contains("no sequence to sample from")
            && msg.contains("malformed box row")
            && msg.contains("groundtruth.txt:1"),
        "{msg}"
    );
    assert!(!out.exists(), "{} was created", out.display());

    // A start killed before (or during) its first checkpoint: run.json, no checkpoint, a partial one.
    let o = train(&out, &data, &["--epochs", "1"]).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
    assert!(
        info["skipped"]["sampler"]["unreadable_frames_redrawn"].is_number(),
        "{info}"
    );
    assert!(
        info["skipped"]["sources"][0]["data"]
            .as_str()
            .unwrap()
            .contains("got10k"),
        "{info}"
    );
    let checkpoints = out.join("checkpoints");
    std::fs::remove_dir_all(&checkpoints).unwrap();
    std::fs::remove_file(out.join("weights.safetensors")).unwrap();
    std::fs::create_dir_all(checkpoints.join(".step-00000002.999.tmp")).unwrap();
    let again = train(&out, &data, &["--epochs", "1"]).output().unwrap();
    assert!(again.status.success(), "{}", text(&again));
    assert!(!checkpoints.join(".step-00000002.999.tmp").exists());
    assert!(out.join("weights.safetensors").is_file());

    // With checkpoints, starting again is refused; resuming is the way.
    let o = train(&out, &data, &["--epochs", "1"]).output().unwrap();
    assert!(text(&o).contains("--resume"), "{}", text(&o));
}

#[cfg(unix)]
#[test]
fn a_locked_run_folder_is_refused() {
    use std::os::unix::io::AsRawFd;
    let tmp = tempfile::tempdir().unwrap();
    let day = tmp.path().join("day");
    synth_got10k(&day, "3", "30");
    let data = format!("got10k={}:1", day.display());
    let out = tmp.path().join("runs/locked");
    std::fs::create_dir_all(&out).unwrap();
    let lock = std::fs::File::create(out.join("lock")).unwrap();
    // SAFETY: flock on a descriptor this test owns.
    assert_eq!(
        unsafe { libc::flock(lock.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) },
        0
    );
    let o = train(&out, &data, &["--epochs", "1"]).output().unwrap();
    let msg = text(&o);
    assert_eq!(o.status.code(), Some(1), "{msg}");
    assert!(msg.contains("in use by another `dcpt train`"), "{msg}");
    assert!(!out.join("run.json").exists());
    drop(lock);
    let o = train(&out, &data, &["--epochs", "1"]).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
}

#[cfg(unix)]
#[test]
fn ctrl_c_checkpoints_and_exits_130() {
    let tmp = tempfile::tempdir().unwrap();
    let day = tmp.path().join("day");
    synth_got10k(&day, "3", "30");
    let data = format!("got10k={}:1", day.display());
    let out = tmp.path().join("runs/int");
    let child = train(&out, &data, &["--epochs", "1000"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Wait for the first logged step, then interrupt as a terminal would.
    let log = out.join("train.jsonl");
    let start = std::time::Instant::now();
    while std::fs::read_to_string(&log).map_or(true, |s| s.is_empty()) {
        assert!(
            start.elapsed().as_secs() < 60,
            "no training step within 60 s"
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    // SAFETY: signalling the child this test started.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    let o = child.wait_with_output().unwrap();
    let msg = text(&o);
    assert_eq!(o.status.code(), Some(130), "{msg}");
    assert!(msg.contains("--resume"), "{msg}");
    assert!(out.join("checkpoints/latest").is_file(), "{msg}");
}

fn check_bench(root: &Path) -> Output {
    dcpt()
        .args(["data", "check", "--format", "uavdark135", "--root"])
        .arg(root)
        .args(["--decode", "100"])
        .output()
        .unwrap()
}

#[test]
fn data_check_reports_mixed_frame_sizes_in_a_benchmark() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("night");
    let o = dcpt()
        .args([
            "data",
            "synth",
            "--format",
            "uavdark135",
            "--night",
            "--out",
        ])
        .arg(&root)
        .args([
            "--sequences",
            "3",
            "--frames",
            "20",
            "--seed",
            "2",
            "--quiet",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let clean = check_bench(&root);
    assert!(
        clean.status.success() && text(&clean).contains("skipped      nothing"),
        "{}",
        text(&clean)
    );

    // One frame of another size: the sequence cannot be tracked (boxes are pixel positions), so it is counted.
    let frame = root.join("data_seq/synth002/00005.jpg");
    image::RgbImage::from_pixel(200, 100, image::Rgb([30, 30, 30]))
        .save_with_format(&frame, image::ImageFormat::Jpeg)
        .unwrap();
    let mixed = check_bench(&root);
    let msg = text(&mixed);
    assert_eq!(mixed.status.code(), Some(1), "{msg}");
    assert!(
        msg.contains("1 problem in")
            && msg.contains("sequence with frames of mixed sizes")
            && msg.contains("synth002/00005.jpg: 200x100")
            && msg.contains("sequences    2"),
        "{msg}"
    );
}

#[test]
fn bad_training_flags_and_data_keys_are_named_before_anything_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let day = tmp.path().join("day");
    synth_got10k(&day, "2", "20");
    let out = tmp.path().join("run");
    let run = |config: &Path, flags: &[&str]| {
        let o = dcpt()
            .args(["train", "--stage", "foundation", "--config"])
            .arg(config)
            .arg("--data")
            .arg(format!("got10k={}", day.display()))
            .args(["--from-scratch", "--quiet", "--out"])
            .arg(&out)
            .args(flags)
            .output()
            .unwrap();
        assert_eq!(
            o.status.code().map(|c| c != 0),
            Some(true),
            "{flags:?}: {}",
            text(&o)
        );
        assert!(!out.exists(), "{flags:?}: {} was created", out.display());
        text(&o)
    };
    let tiny = repo_root().join("configs/tiny.toml");
    for (flags, expect) in [
        (&["--grad-accum", "0"][..], "'0' for '--grad-accum"),
        (&["--batch-size", "0"][..], "'0' for '--batch-size"),
        (&["--epochs", "0"][..], "'0' for '--epochs"),
        (&["--lr", "nan"][..], "'nan' for '--lr"),
        (
            &["--samples-per-epoch", "4", "--batch-size", "8"][..],
            "--samples-per-epoch 4: fewer pairs than one optimiser step takes (8 = 8 × 1, from --batch-size 8 and \
             `grad_accum_steps`",
        ),
    ] {
        let msg = run(&tiny, flags);
        assert!(msg.contains(expect), "{flags:?}: {msg}");
    }
    // A misspelt [data] key stops the run before its folder (and its config.toml) exists.
    let config = tmp.path().join("misspelt.toml");
    let text = std::fs::read_to_string(&tiny).unwrap();
    std::fs::write(
        &config,
        text.replace("search_center_jitter", "search_centre_jitter"),
    )
    .unwrap();
    let line = text
        .lines()
        .position(|l| l.starts_with("search_center_jitter"))
        .unwrap()
        + 1;
    let msg = run(&config, &["--epochs", "1"]);
    assert!(
        msg.contains(&format!(
            "misspelt.toml: line {line}: [data] unknown key `search_centre_jitter`"
        )),
        "{msg}"
    );
}

#[cfg(unix)]
#[test]
fn data_check_counts_a_sequence_named_in_non_utf8() {
    use std::ffi::OsStr;
    use std::os::unix::ffi::OsStrExt;
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("night");
    let o = dcpt()
        .args([
            "data",
            "synth",
            "--format",
            "uavdark135",
            "--night",
            "--out",
        ])
        .arg(&root)
        .args([
            "--sequences",
            "3",
            "--frames",
            "20",
            "--seed",
            "2",
            "--quiet",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    std::fs::rename(
        root.join("data_seq/synth003"),
        root.join("data_seq")
            .join(OsStr::from_bytes(b"synth\xff03")),
    )
    .unwrap();
    std::fs::rename(
        root.join("anno/synth003.txt"),
        root.join("anno")
            .join(OsStr::from_bytes(b"synth\xff03.txt")),
    )
    .unwrap();
    let out = check_bench(&root);
    let msg = text(&out);
    assert_eq!(out.status.code(), Some(1), "{msg}");
    assert!(
        msg.contains("1 problem in")
            && msg.contains("sequences    2")
            && msg.contains("name not UTF-8 (sequence left out)")
            && msg.contains("synth\u{FFFD}03.txt"),
        "{msg}"
    );
}

#[test]
fn a_resume_keeps_the_kernels_the_run_recorded() {
    let tmp = tempfile::tempdir().unwrap();
    let day = tmp.path().join("day");
    synth_got10k(&day, "2", "20");
    let data = format!("got10k={}:1", day.display());
    let out = tmp.path().join("run");
    let o = train(&out, &data, &["--epochs", "1", "--kernels", "fused"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
    assert_eq!(info["kernels"], "fused", "{info}");
    let weights = std::fs::read(out.join("weights.safetensors")).unwrap();
    let o = dcpt()
        .args([
            "train",
            "--quiet",
            "--epochs",
            "2",
            "--kernels",
            "candle",
            "--resume",
        ])
        .arg(&out)
        .output()
        .unwrap();
    let msg = text(&o);
    assert_eq!(o.status.code(), Some(1), "{msg}");
    assert!(
        msg.contains("trains on the fused kernels (run.json)") && msg.contains("candle"),
        "{msg}"
    );
    assert_eq!(
        std::fs::read(out.join("weights.safetensors")).unwrap(),
        weights
    );
}

/// `--scenes` and `--night-model` choose the generator; the summary says which; an unknown name is refused
/// naming the flag and the known names, and writes nothing.
#[test]
fn data_synth_takes_scene_style_and_night_model() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("photo-camera");
    let o = dcpt()
        .args(["data", "synth", "--format", "uavdark135", "--out"])
        .arg(&out)
        .args(["--sequences", "1", "--frames", "3", "--width", "64"])
        .args(["--height", "64", "--night", "--scenes", "photo-like"])
        .args(["--night-model", "camera"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("photo-like scenes, camera night"),
        "{}",
        text(&o)
    );
    let bad = tmp.path().join("bad");
    let o = dcpt()
        .args(["data", "synth", "--format", "uavdark135", "--out"])
        .arg(&bad)
        .args(["--scenes", "photographs"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    for needle in [
        "--scenes",
        "\"photographs\"",
        "patterns, photo-like, photos, mixed",
    ] {
        assert!(text(&o).contains(needle), "{needle}: {}", text(&o));
    }
    assert!(!bad.exists());
}

/// `--data` given relative to where a run starts is recorded as an absolute folder, so `--resume` works from
/// any folder, and a resume's `--data` naming the same folder another way is the same data. `--max-steps 0` is
/// refused, not one step.
#[test]
fn a_run_started_with_relative_data_resumes_from_anywhere() {
    let tmp = tempfile::tempdir().unwrap();
    let start = tmp.path().join("start");
    synth_got10k(&start.join("day"), "2", "20");
    let out = tmp.path().join("run");
    let o = train(&out, "got10k=day", &["--epochs", "2"])
        .current_dir(&start)
        .args(["--max-steps", "1"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
    let day = std::fs::canonicalize(start.join("day")).unwrap();
    assert_eq!(
        info["data"][0],
        format!("got10k={}:1", day.display()),
        "{info}"
    );

    let resume = |data: Option<&str>| {
        let mut cmd = dcpt();
        cmd.current_dir(tmp.path())
            .args(["train", "--quiet", "--max-steps", "1", "--resume"])
            .arg(&out);
        if let Some(d) = data {
            cmd.args(["--data", d]);
        }
        cmd.output().unwrap()
    };
    let o = resume(None);
    assert!(o.status.success(), "{}", text(&o));
    let o = resume(Some("got10k=start/./day:1"));
    assert!(o.status.success(), "{}", text(&o));
    let o = resume(Some("got10k=start/day:2"));
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        text(&o).contains("--data differs from the run's"),
        "{}",
        text(&o)
    );

    let o = train(
        &tmp.path().join("zero"),
        "got10k=start/day",
        &["--max-steps", "0"],
    )
    .current_dir(tmp.path())
    .output()
    .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("--max-steps") && text(&o).contains("at least 1"),
        "{}",
        text(&o)
    );
    assert!(!tmp.path().join("zero").exists());
}

/// `data synth` fills a hidden sibling and renames it into place when whole: killed part way, it leaves no folder
/// that looks like a dataset (the quickstart skips a data step whose folder is there), and the next run clears
/// the dead run's leftovers.
#[cfg(unix)]
#[test]
fn a_killed_synth_leaves_no_partial_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("day");
    let mut child = dcpt()
        .args(["data", "synth", "--format", "got10k", "--out"])
        .arg(&out)
        .args(["--sequences", "400", "--frames", "30", "--quiet"])
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(1500));
    child.kill().unwrap();
    child.wait().unwrap();
    let finished = out.exists();
    if finished {
        // It finished before the kill: then it is whole.
        let list = std::fs::read_to_string(out.join("train/list.txt")).unwrap();
        assert_eq!(list.lines().count(), 400);
    }
    let leftovers = || {
        std::fs::read_dir(tmp.path())
            .unwrap()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with(".day."))
            .count()
    };
    let o = dcpt()
        .args(["data", "synth", "--format", "got10k", "--out"])
        .arg(tmp.path().join("day"))
        .args(["--sequences", "2", "--frames", "20", "--quiet"])
        .output()
        .unwrap();
    // Into the folder a killed run left free; refused where the first run finished.
    assert_eq!(o.status.success(), !finished, "{}", text(&o));
    assert_eq!(leftovers(), 0);
}
