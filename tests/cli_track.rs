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
    let mut c = dcpt();
    c.arg("track")
        .args(["--init", INIT, "--weights"])
        .arg(weights)
        .arg("--config")
        .arg(repo().join("configs/tiny.toml"))
        .arg("--quiet");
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
    let mut child = track(&w)
        .args(["--frames", "-", "--out", "-"])
        .arg("--times")
        .arg(t.path().join("latency.txt"))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child.stdin.take().unwrap().write_all(&stream).unwrap();
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert_eq!(boxes(&String::from_utf8_lossy(&out.stdout)), from_ffmpeg);
    assert!(stderr.contains("latency"), "{stderr}");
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
    assert!(err.contains("has only 30 frames"), "{err}");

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

/// `DCPT_CPU` caps the tier: every tier this CPU has tracks the clip to the same boxes in fp32 (the
/// fallback is exact), the AMX tiles are off below `amx`, and a value that is not a tier is refused by name.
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
        assert_eq!(run_tier(Some(tier)), uncapped, "{CPU_CAP_ENV}={tier}");
    }
    let mut c = track(&weights);
    c.args(["--precision", "bf16", "--out", "-", "--video"])
        .arg(data().join("clip.mp4"))
        .env(CPU_CAP_ENV, "avx512");
    let err = run_err(&mut c);
    assert!(err.contains("DCPT_CPU=avx512"), "{err}");
    let mut c = track(&weights);
    c.args(["--out", "-", "--video"])
        .arg(data().join("clip.mp4"))
        .env(CPU_CAP_ENV, "sse9");
    let err = run_err(&mut c);
    assert!(err.contains("DCPT_CPU=`sse9` is not a tier"), "{err}");
}
