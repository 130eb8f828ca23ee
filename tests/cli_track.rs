//! `dcpt track` on the user's own video, as the README's "Your own video" gives it: the committed H.264 clip
//! (High profile, B-frames) against the same clip decoded to PNGs by ffmpeg, rendering, live input from stdin,
//! ground truth, and bad input. Tiny model with seeded weights; no ffmpeg is run.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use dcpt_video::open_video;

fn dcpt() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dcpt"));
    // No ffmpeg fallback in these tests, whatever the machine has.
    c.env(dcpt_video::ffmpeg::FFMPEG_ENV, "/nonexistent/ffmpeg");
    c
}

fn repo() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}

fn data() -> PathBuf {
    repo().join("tests/data/video")
}

const INIT: &str = "40,50,48,40";

fn run(cmd: &mut Command) -> (bool, String, String) {
    let out = cmd.output().expect("run dcpt");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!stderr.contains("panicked"), "{stderr}");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr,
    )
}

fn run_ok(cmd: &mut Command) -> String {
    let (ok, stdout, stderr) = run(cmd);
    assert!(ok, "dcpt failed\nstdout: {stdout}\nstderr: {stderr}");
    stdout + &stderr
}

fn run_err(cmd: &mut Command) -> String {
    let (ok, stdout, stderr) = run(cmd);
    assert!(
        !ok,
        "dcpt should have failed\nstdout: {stdout}\nstderr: {stderr}"
    );
    stderr
}

/// Tiny-config weights, seeded, written once per test into `dir`.
fn tiny_weights(dir: &Path) -> PathBuf {
    let cfg = dcpt_model::DcptConfig::from_toml_file(&repo().join("configs/tiny.toml")).unwrap();
    let (varmap, _) = dcpt_model::checkpoint::fresh_varmap_model_seeded(
        &cfg.model,
        &candle_core::Device::Cpu,
        11,
    )
    .unwrap();
    let path = dir.join("tiny.safetensors");
    varmap.save(&path).unwrap();
    path
}

fn track(weights: &Path) -> Command {
    track_from(weights, INIT)
}

fn track_from(weights: &Path, init: &str) -> Command {
    let mut c = track_saying_how(weights, init);
    c.arg("--quiet");
    c
}

/// `dcpt track` without `--quiet`: its status lines and measures on stderr.
fn track_saying_how(weights: &Path, init: &str) -> Command {
    let mut c = dcpt();
    c.arg("track")
        .args(["--init", init, "--weights"])
        .arg(weights)
        .arg("--config")
        .arg(repo().join("configs/tiny.toml"));
    c
}

fn boxes(text: &str) -> Vec<[f64; 4]> {
    text.lines()
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
            [v[0], v[1], v[2], v[3]]
        })
        .collect()
}

/// `got` equals `want` frame by frame within the parity tolerance for boxes (1e-4 of the search crop, whose
/// side is 4·√(w·h) of the target), as two kernel forms of the same f32 arithmetic give them: the AVX2 tier's
/// own GEMM and the `gemm` crate round their sums in another order.
fn assert_boxes_close(got: &[[f64; 4]], want: &[[f64; 4]], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: frame count");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let tol = 1e-4 * 4.0 * (w[2] * w[3]).abs().sqrt();
        let off = g
            .iter()
            .zip(w)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(
            off <= tol,
            "{what}: frame {i} {g:?} vs {w:?} (off {off:.2e}, tolerance {tol:.2e})"
        );
    }
}

fn read_boxes(p: &Path) -> Vec<[f64; 4]> {
    boxes(&std::fs::read_to_string(p).unwrap())
}

#[test]
fn video_tracks_like_its_frames_renders_and_scores() {
    let t = tempfile::tempdir().unwrap();
    let w = tiny_weights(t.path());

    // The video, with an MP4 rendering and ground truth.
    let video_boxes = t.path().join("video.txt");
    let out = run_ok(
        track(&w)
            .arg("--video")
            .arg(data().join("clip.mp4"))
            .arg("--out")
            .arg(&video_boxes)
            .arg("--render")
            .arg(t.path().join("annotated.mp4"))
            .arg("--gt")
            .arg(data().join("groundtruth.txt"))
            .arg("--plots")
            .arg(t.path().join("plots")),
    );
    let from_video = read_boxes(&video_boxes);
    assert_eq!(from_video.len(), 30);
    assert!(
        out.contains("success") && out.contains("precision"),
        "{out}"
    );
    for f in ["cle.png", "cle.svg", "scores.json"] {
        assert!(t.path().join("plots").join(f).exists(), "{f}");
    }
    let scores: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(t.path().join("plots/scores.json")).unwrap())
            .unwrap();
    assert_eq!(scores["frames_scored"], 30);
    assert!(scores["success_auc"].as_f64().unwrap().is_finite());
    assert!(std::fs::read_to_string(t.path().join("plots/cle.svg"))
        .unwrap()
        .contains("20 px"));
    assert!(!out.contains("rows past its end"), "{out}");
    // Ground truth with rows beyond the video's last frame (another video's?) gets a note; the frames are
    // scored as before.
    let long_gt = t.path().join("long_gt.txt");
    let mut rows = std::fs::read_to_string(data().join("groundtruth.txt")).unwrap();
    rows.push_str("1,1,10,10\n1,1,10,10\n");
    std::fs::write(&long_gt, rows).unwrap();
    let out = run_ok(
        track(&w)
            .arg("--video")
            .arg(data().join("clip.mp4"))
            .arg("--out")
            .arg(t.path().join("long.txt"))
            .arg("--gt")
            .arg(&long_gt)
            .arg("--plots")
            .arg(t.path().join("plots-long")),
    );
    assert!(
        out.contains("has 32 rows but")
            && out.contains("has 30 frames; the rows past its end are not scored"),
        "{out}"
    );

    // The rendered video decodes back to the same number of frames, at the clip's size.
    let mut rendered = open_video(&t.path().join("annotated.mp4")).unwrap();
    assert_eq!((rendered.info().width, rendered.info().height), (320, 180));
    let mut n = 0;
    while rendered.next_frame().unwrap().is_some() {
        n += 1;
    }
    assert_eq!(n, 30);

    // Our own decoded frames as PNGs, tracked as a folder: exactly the video's boxes (same pixels, same order).
    let ours = t.path().join("ours");
    std::fs::create_dir(&ours).unwrap();
    let mut v = open_video(&data().join("clip.mp4")).unwrap();
    let mut i = 0;
    while let Some(f) = v.next_frame().unwrap() {
        f.save(ours.join(format!("{i:06}.png"))).unwrap();
        i += 1;
    }
    let folder_boxes = t.path().join("ours.txt");
    run_ok(
        track(&w)
            .arg("--frames")
            .arg(&ours)
            .arg("--out")
            .arg(&folder_boxes),
    );
    assert_eq!(read_boxes(&folder_boxes), from_video);

    // ffmpeg's PNGs of the same clip (its RGB conversion differs by up to 3 levels): the same track.
    let ffmpeg_boxes = t.path().join("ffmpeg.txt");
    run_ok(
        track(&w)
            .arg("--frames")
            .arg(data().join("clip_ffmpeg"))
            .arg("--out")
            .arg(&ffmpeg_boxes),
    );
    let from_ffmpeg = read_boxes(&ffmpeg_boxes);
    let worst = from_video
        .iter()
        .zip(&from_ffmpeg)
        .flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs()))
        .fold(0.0, f64::max);
    eprintln!("video vs ffmpeg PNG boxes: max |diff| {worst:.3} px");
    assert!(
        worst < 2.0,
        "boxes from the video and from ffmpeg's frames differ by {worst} px"
    );

    // Live: the PNGs concatenated on stdin, boxes printed as they come: the folder's boxes.
    let mut stream = Vec::new();
    for i in 0..30 {
        stream.extend(std::fs::read(data().join(format!("clip_ffmpeg/{i:06}.png"))).unwrap());
    }
    let live = |quiet: bool| {
        let mut cmd = if quiet {
            track(&w)
        } else {
            track_saying_how(&w, INIT)
        };
        let mut child = cmd
            .args(["--frames", "-", "--out", "-"])
            .arg("--times")
            .arg(t.path().join("latency.txt"))
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        child.stdin.take().unwrap().write_all(&stream).unwrap();
        child.wait_with_output().unwrap()
    };
    let out = live(false);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert_eq!(boxes(&String::from_utf8_lossy(&out.stdout)), from_ffmpeg);
    assert!(
        stderr.contains("latency") && stderr.contains("model on"),
        "{stderr}"
    );
    // --quiet: the boxes and nothing else.
    let out = live(true);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && stderr.is_empty(), "{stderr}");
    assert_eq!(boxes(&String::from_utf8_lossy(&out.stdout)), from_ffmpeg);
    assert_eq!(
        std::fs::read_to_string(t.path().join("latency.txt"))
            .unwrap()
            .lines()
            .count(),
        30
    );

    // GIF and PNG renderings; --start/--every/--max-frames.
    let gif = t.path().join("look.gif");
    let pngs = t.path().join("pngs/");
    for (i, render) in [&gif, &pngs].into_iter().enumerate() {
        let out = t.path().join(format!("sub{i}.txt"));
        run_ok(
            track(&w)
                .arg("--video")
                .arg(data().join("clip.mp4"))
                .args(["--start", "3", "--every", "2", "--max-frames", "5", "--out"])
                .arg(&out)
                .arg("--render")
                .arg(render),
        );
        assert_eq!(read_boxes(&out).len(), 5);
    }
    let mut decoder = gif::DecodeOptions::new()
        .read_info(std::fs::File::open(&gif).unwrap())
        .unwrap();
    let mut frames = 0;
    while decoder.read_next_frame().unwrap().is_some() {
        frames += 1;
    }
    assert_eq!(frames, 5);
    let mut names: Vec<String> = std::fs::read_dir(&pngs)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "000003.png",
            "000005.png",
            "000007.png",
            "000009.png",
            "000011.png"
        ]
    );
}

#[test]
fn bad_input_is_a_clear_error() {
    let t = tempfile::tempdir().unwrap();
    let w = tiny_weights(t.path());
    let clip = std::fs::read(data().join("clip.mp4")).unwrap();
    let out = t.path().join("boxes.txt");

    // Truncated and non-video files.
    let cut = t.path().join("cut.mp4");
    std::fs::write(&cut, &clip[..clip.len() / 2]).unwrap();
    let err = run_err(track(&w).arg("--video").arg(&cut).arg("--out").arg(&out));
    assert!(
        err.contains("truncated") && err.contains("cut.mp4"),
        "{err}"
    );
    let junk = t.path().join("junk.mp4");
    std::fs::write(&junk, b"definitely not a video").unwrap();
    let err = run_err(track(&w).arg("--video").arg(&junk).arg("--out").arg(&out));
    assert!(err.contains("not a video file"), "{err}");
    let mkv = t.path().join("clip.mkv");
    std::fs::write(&mkv, [0x1a, 0x45, 0xdf, 0xa3, 0x93, 0x42, 0x82, 0x88]).unwrap();
    let err = run_err(track(&w).arg("--video").arg(&mkv).arg("--out").arg(&out));
    assert!(err.contains("install ffmpeg"), "{err}");

    // Init box outside the frame; --start past the end.
    let err = run_err(
        dcpt()
            .arg("track")
            .arg("--video")
            .arg(data().join("clip.mp4"))
            .args(["--init", "300,150,48,40", "--weights"])
            .arg(&w)
            .arg("--config")
            .arg(repo().join("configs/tiny.toml"))
            .arg("--out")
            .arg(&out),
    );
    assert!(err.contains("outside the first frame (320x180)"), "{err}");
    let err = run_err(
        track(&w)
            .arg("--video")
            .arg(data().join("clip.mp4"))
            .args(["--start", "40", "--out"])
            .arg(&out),
    );
    assert!(
        err.contains("past the end") && err.contains("has 30 frames"),
        "{err}"
    );
    // A start equal to the frame count is past the end too (it said "no frames").
    let err = run_err(
        track(&w)
            .arg("--video")
            .arg(data().join("clip.mp4"))
            .args(["--start", "30", "--out"])
            .arg(&out),
    );
    assert!(
        err.contains("--start 30 is past the end")
            && err.contains("has 30 frames (--start 0 to 29)"),
        "{err}"
    );
    // A render rate out of range is refused with the range, before the model loads.
    let err = run_err(
        dcpt()
            .arg("track")
            .arg("--video")
            .arg(data().join("clip.mp4"))
            .args([
                "--init",
                INIT,
                "--weights",
                "/nonexistent/w.safetensors",
                "--fps",
                "1e9",
            ]),
    );
    assert!(
        err.contains("--fps 1000000000: must be a number from 0.1 to 240"),
        "{err}"
    );

    // Truncated and garbage stdin.
    let png = std::fs::read(data().join("clip_ffmpeg/000000.png")).unwrap();
    for (name, bytes) in [
        ("truncated", [&png[..], &png[..png.len() / 2]].concat()),
        ("garbage", b"hello world".to_vec()),
    ] {
        let mut child = track(&w)
            .args(["--frames", "-", "--out"])
            .arg(t.path().join(format!("{name}.txt")))
            .stdin(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        child.stdin.take().unwrap().write_all(&bytes).unwrap();
        let o = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && !err.contains("panicked"),
            "{name}: {err}"
        );
        assert!(err.contains("stdin: image"), "{name}: {err}");
        if name == "truncated" {
            // The first image was tracked and written before the error.
            assert!(err.contains("truncated"), "{err}");
            assert_eq!(read_boxes(&t.path().join("truncated.txt")).len(), 1);
        }
    }

    // A folder whose frames change size: the stated rule, with what came before written out; x.JPG and x.jpg
    // render to two files.
    let mixed = t.path().join("mixed");
    std::fs::create_dir(&mixed).unwrap();
    for i in 0..3 {
        std::fs::copy(
            data().join(format!("clip_ffmpeg/{i:06}.png")),
            mixed.join(format!("{i}.png")),
        )
        .unwrap();
    }
    image::RgbImage::new(200, 100)
        .save(mixed.join("3.png"))
        .unwrap();
    let err = run_err(track(&w).arg("--frames").arg(&mixed).arg("--out").arg(&out));
    assert!(
        err.contains("200x100") && err.contains("320x180") && err.contains("one size"),
        "{err}"
    );
    assert_eq!(read_boxes(&out).len(), 3);
    let cases = t.path().join("cases");
    std::fs::create_dir(&cases).unwrap();
    let frame = image::open(data().join("clip_ffmpeg/000000.png"))
        .unwrap()
        .to_rgb8();
    frame
        .save_with_format(cases.join("x.JPG"), image::ImageFormat::Jpeg)
        .unwrap();
    frame
        .save_with_format(cases.join("x.jpg"), image::ImageFormat::Jpeg)
        .unwrap();
    let render = t.path().join("cases_render");
    run_ok(
        track(&w)
            .arg("--frames")
            .arg(&cases)
            .arg("--out")
            .arg(&out)
            .arg("--render")
            .arg(&render),
    );
    assert_eq!(std::fs::read_dir(&render).unwrap().count(), 2);

    // Outputs are checked before any work: a --out inside a file, an unknown render format.
    let blocker = t.path().join("file");
    std::fs::write(&blocker, b"x").unwrap();
    let err = run_err(
        track(&w)
            .arg("--video")
            .arg(data().join("clip.mp4"))
            .arg("--out")
            .arg(blocker.join("boxes.txt")),
    );
    assert!(err.contains("boxes.txt"), "{err}");
    let err = run_err(
        track(&w)
            .arg("--video")
            .arg(data().join("clip.mp4"))
            .arg("--out")
            .arg(&out)
            .arg("--render")
            .arg(t.path().join("x.avi")),
    );
    assert!(err.contains(".avi is not written"), "{err}");
}

/// `DCPT_CPU` caps the tier: every tier this CPU has tracks the clip to the same boxes in fp32 within the
/// parity tolerance (the fallback is exact up to the order of the GEMMs' sums), the AMX tiles are off below
/// `amx` (bf16 then runs on the AVX-512 BF16 dot products where the CPU has them, and not at all below
/// `avx512`), and a value that is not a tier is refused by name.
#[test]
fn every_cpu_tier_tracks_the_same_boxes() {
    use dcpt_kernels::cpu::detect::{cpu_isa, Isa, CPU_CAP_ENV};
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("cli_track_tiers");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let weights = tiny_weights(&dir);
    let run_tier = |tier: Option<Isa>| {
        let mut c = track(&weights);
        c.args(["--precision", "fp32", "--out", "-", "--video"])
            .arg(data().join("clip.mp4"));
        if let Some(t) = tier {
            c.env(CPU_CAP_ENV, t.name());
        }
        let (ok, stdout, stderr) = run(&mut c);
        assert!(ok, "{CPU_CAP_ENV}={tier:?}: {stderr}");
        boxes(&stdout)
    };
    let uncapped = run_tier(None);
    assert!(uncapped.len() > 1);
    for tier in Isa::ALL.into_iter().filter(|&t| t <= cpu_isa()) {
        assert_boxes_close(
            &run_tier(Some(tier)),
            &uncapped,
            &format!("{CPU_CAP_ENV}={tier}"),
        );
    }
    // bf16 below the amx tier: on the AVX-512 BF16 dot products under `avx512` where the CPU has them (a
    // finite box every frame), and refused under `avx2` with the cap named.
    let bf16_at = |tier: &str| {
        let mut c = track(&weights);
        c.args(["--precision", "bf16", "--out", "-", "--video"])
            .arg(data().join("clip.mp4"))
            .env(CPU_CAP_ENV, tier);
        c
    };
    if cpu_isa() >= Isa::Avx512 && dcpt_kernels::cpu::detect::cpu_has_avx512_bf16() {
        let (ok, stdout, stderr) = run(&mut bf16_at("avx512"));
        assert!(ok, "bf16 at {CPU_CAP_ENV}=avx512: {stderr}");
        let tracked = boxes(&stdout);
        assert_eq!(tracked.len(), uncapped.len(), "bf16: frame count");
        assert!(tracked.iter().flatten().all(|v| v.is_finite()), "{stdout}");
    }
    let err = run_err(&mut bf16_at("avx2"));
    assert!(err.contains("DCPT_CPU=avx2"), "{err}");
    let mut c = track(&weights);
    c.args(["--out", "-", "--video"])
        .arg(data().join("clip.mp4"))
        .env(CPU_CAP_ENV, "sse9");
    let err = run_err(&mut c);
    assert!(err.contains("DCPT_CPU=`sse9` is not a tier"), "{err}");
}

/// `--precision int8` tracks the clip where AVX2 runs (a finite box every frame, not fp32's bits: the int8
/// GEMMs ran), to the same boxes on every tier from AVX2 up, and, under `DCPT_CPU=portable`, is refused with
/// the reason before anything runs.
#[test]
fn int8_tracks_where_avx2_runs_and_is_refused_below_it() {
    use dcpt_kernels::cpu::detect::{cpu_isa, isa, Isa, CPU_CAP_ENV};
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("cli_track_int8");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let weights = tiny_weights(&dir);
    let run_at = |precision: &str, tier: Option<&str>| {
        let mut c = track(&weights);
        c.args(["--precision", precision, "--out", "-", "--video"])
            .arg(data().join("clip.mp4"));
        if let Some(t) = tier {
            c.env(CPU_CAP_ENV, t);
        }
        c
    };
    let mut c = run_at("int8", Some("portable"));
    let err = run_err(&mut c);
    assert!(
        err.contains("--precision int8 needs AVX2")
            && err.contains("DCPT_CPU caps this process at the portable tier"),
        "{err}"
    );
    // Below AVX2 (the CPU's, or this process's under a `DCPT_CPU` cap, which the commands inherit) int8 runs
    // nowhere.
    if isa() < Isa::Avx2 {
        assert!(err.contains("cannot run here"), "{err}");
        return;
    }
    let (ok, fp32, stderr) = run(&mut run_at("fp32", None));
    assert!(ok, "{stderr}");
    let (ok, int8, stderr) = run(&mut run_at("int8", None));
    assert!(ok, "{stderr}");
    let (fp32, int8) = (boxes(&fp32), boxes(&int8));
    assert_eq!(fp32.len(), int8.len());
    assert!(fp32.len() > 1);
    assert!(int8.iter().flatten().all(|v| v.is_finite()), "{int8:?}");
    assert_ne!(
        int8, fp32,
        "int8 gave fp32's boxes: the int8 GEMMs did not run"
    );
    // Every tier from AVX2 up picks its own int8 micro-kernel (AVX2, AVX-VNNI, AVX512-VNNI where the CPU has
    // them); all give the same integer sums, so the same boxes up to the f32 layers' GEMMs (the AVX2 tier's
    // own, the `gemm` crate's above it).
    for tier in Isa::ALL
        .into_iter()
        .filter(|&t| t >= Isa::Avx2 && t <= cpu_isa())
    {
        let (ok, capped, stderr) = run(&mut run_at("int8", Some(tier.name())));
        assert!(ok, "{CPU_CAP_ENV}={tier}: {stderr}");
        assert_boxes_close(&boxes(&capped), &int8, &format!("{CPU_CAP_ENV}={tier}"));
    }
}

/// Bytes of every file under `dir`, by name.
fn snapshot(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();
    files.sort();
    files
}

#[test]
fn outputs_that_are_inputs_are_refused_before_anything_is_written() {
    let t = tempfile::tempdir().unwrap();
    let w = tiny_weights(t.path());
    let inputs = t.path().join("in");
    std::fs::create_dir(&inputs).unwrap();
    let video = inputs.join("v.mp4");
    std::fs::copy(data().join("clip.mp4"), &video).unwrap();
    let gt = inputs.join("gt.txt");
    std::fs::copy(data().join("groundtruth.txt"), &gt).unwrap();
    #[cfg(unix)]
    std::os::unix::fs::symlink(&video, inputs.join("link.mp4")).unwrap();
    let frames = inputs.join("frames");
    std::fs::create_dir(&frames).unwrap();
    for i in 0..3 {
        std::fs::copy(
            data().join(format!("clip_ffmpeg/{i:06}.png")),
            frames.join(format!("{i:06}.png")),
        )
        .unwrap();
    }
    let before = (snapshot(&inputs), snapshot(&frames));
    let boxes = t.path().join("boxes.txt");
    let cases: Vec<(Vec<std::ffi::OsString>, &str)> = vec![
        (
            vec![
                "--video".into(),
                video.clone().into(),
                "--out".into(),
                video.clone().into(),
            ],
            "is the --video input",
        ),
        (
            vec![
                "--video".into(),
                video.clone().into(),
                "--out".into(),
                boxes.clone().into(),
                "--render".into(),
                video.clone().into(),
            ],
            "is the --video input",
        ),
        #[cfg(unix)]
        (
            vec![
                "--video".into(),
                video.clone().into(),
                "--out".into(),
                inputs.join("link.mp4").into(),
            ],
            "is the --video input",
        ),
        (
            vec![
                "--video".into(),
                video.clone().into(),
                "--out".into(),
                gt.clone().into(),
                "--gt".into(),
                gt.clone().into(),
            ],
            "is the --gt input",
        ),
        (
            vec![
                "--video".into(),
                video.clone().into(),
                "--out".into(),
                boxes.clone().into(),
                "--times".into(),
                boxes.clone().into(),
            ],
            "are the same file",
        ),
        (
            vec![
                "--frames".into(),
                frames.clone().into(),
                "--out".into(),
                boxes.clone().into(),
                "--render".into(),
                format!("{}/", frames.display()).into(),
            ],
            "is or holds the --frames folder",
        ),
        (
            vec![
                "--frames".into(),
                frames.clone().into(),
                "--out".into(),
                boxes.clone().into(),
                "--render".into(),
                inputs.clone().into(),
            ],
            "is or holds the --frames folder",
        ),
        (
            vec![
                "--frames".into(),
                frames.clone().into(),
                "--out".into(),
                frames.join("boxes.txt").into(),
                "--gt".into(),
                gt.clone().into(),
            ],
            "would be read as a frame",
        ),
        (
            vec![
                "--frames".into(),
                frames.clone().into(),
                "--out".into(),
                boxes.clone().into(),
                "--times".into(),
                frames.join("t.png").into(),
            ],
            "would be read as a frame",
        ),
    ];
    for (args, expected) in cases {
        let err = run_err(track(&w).args(&args));
        assert!(err.contains(expected), "{args:?}: {err}");
        assert_eq!(
            (snapshot(&inputs), snapshot(&frames)),
            before,
            "{args:?} changed an input"
        );
        assert!(!boxes.exists(), "{args:?} wrote --out");
    }
    // The weights and config are inputs too.
    let err = run_err(track(&w).arg("--video").arg(&video).arg("--out").arg(&w));
    assert!(err.contains("is the --weights input"), "{err}");
}

#[test]
fn a_killed_run_keeps_the_boxes_it_tracked_and_its_render_temp_file_is_cleaned_up() {
    let t = tempfile::tempdir().unwrap();
    let w = tiny_weights(t.path());
    let out = t.path().join("boxes.txt");
    let render = t.path().join("r.mp4");
    // Three images on stdin, which stays open: the run waits for the fourth, and is killed there.
    let mut child = track(&w)
        .args(["--frames", "-", "--out"])
        .arg(&out)
        .arg("--times")
        .arg(t.path().join("times.txt"))
        .arg("--render")
        .arg(&render)
        .stdin(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    for i in 0..3 {
        stdin
            .write_all(&std::fs::read(data().join(format!("clip_ffmpeg/{i:06}.png"))).unwrap())
            .unwrap();
    }
    stdin.flush().unwrap();
    let started = std::time::Instant::now();
    let lines = |p: &Path| {
        std::fs::read_to_string(p)
            .map(|s| s.lines().count())
            .unwrap_or(0)
    };
    while lines(&out) < 3 {
        assert!(
            started.elapsed().as_secs() < 300 && child.try_wait().unwrap().is_none(),
            "--out did not receive the three boxes while the run went on"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    drop(stdin);
    assert_eq!(read_boxes(&out).len(), 3);
    assert_eq!(read_boxes(&out)[0], [40.0, 50.0, 48.0, 40.0]);
    assert_eq!(lines(&t.path().join("times.txt")), 3);
    let temp_files = || {
        std::fs::read_dir(t.path())
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .file_name()
                    .to_string_lossy()
                    .starts_with(".r.mp4.")
            })
            .count()
    };
    assert_eq!(temp_files(), 1, "the killed run's render temp file");
    // The next run into the same render removes it (its process is gone) and leaves none of its own.
    run_ok(
        track(&w)
            .arg("--frames")
            .arg(data().join("clip_ffmpeg"))
            .args(["--max-frames", "2", "--out"])
            .arg(&out)
            .arg("--render")
            .arg(&render),
    );
    assert_eq!(temp_files(), 0);
    assert_eq!(read_boxes(&out).len(), 2);
}

#[test]
fn h264_streams_openh264_cannot_decode_go_to_ffmpeg() {
    let t = tempfile::tempdir().unwrap();
    let w = tiny_weights(t.path());
    let out = t.path().join("boxes.txt");
    // Without ffmpeg: what the stream is and what to do, no decoder dump.
    let err = run_err(
        track_from(&w, "10,8,24,20")
            .arg("--video")
            .arg(data().join("high10.mp4"))
            .arg("--out")
            .arg(&out),
    );
    assert!(
        err.contains("H.264 High 10 with 10-bit samples") && err.contains("DCPT_FFMPEG"),
        "{err}"
    );
    assert!(
        !err.contains("Backtraces") && !err.contains("Native:"),
        "{err}"
    );
    let Some(ffmpeg) = dcpt_video::ffmpeg::find_ffmpeg() else {
        eprintln!("skipped the ffmpeg half: no ffmpeg on PATH or in DCPT_FFMPEG");
        return;
    };
    for clip in ["high10.mp4", "yuv422.mp4", "yuv444.mp4", "interlaced.mp4"] {
        let log = run_ok(
            track_from(&w, "10,8,24,20")
                .env(dcpt_video::ffmpeg::FFMPEG_ENV, &ffmpeg)
                .arg("--video")
                .arg(data().join(clip))
                .arg("--out")
                .arg(&out),
        );
        assert!(
            log.contains("is not decoded in-process: decoded by"),
            "{clip}: {log}"
        );
        assert_eq!(read_boxes(&out).len(), 8, "{clip}");
    }
}
