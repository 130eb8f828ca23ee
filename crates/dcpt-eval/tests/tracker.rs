//! SPEC §5 box mapping and clipping on hand cases, and the tracker end to end with a predictor that sees the
//! target perfectly.

mod common;

use common::*;
use dcpt_eval::measures::iou;
use dcpt_eval::results::ResultDir;
use dcpt_eval::tracker::{clip_box, map_box_back, run_benchmark, track_frames, CLIP_MARGIN};
use dcpt_eval::{Benchmark, BenchmarkKind, TrackPlan, Tracker, TrackerParams};

fn close(a: [f64; 4], b: [f64; 4]) {
    for i in 0..4 {
        assert!((a[i] - b[i]).abs() < 1e-9, "{a:?} vs {b:?}");
    }
}

#[test]
fn map_back_centre_of_crop_keeps_previous_centre() {
    // Previous state centred at (100, 80); a prediction at the crop centre keeps the centre, sizes scale by
    // search_size / resize_factor = 256 / 2 = 128.
    let prev = [90.0, 70.0, 20.0, 20.0];
    let got = map_box_back([0.5, 0.5, 0.25, 0.125], prev, 2.0, 256);
    close(got, [100.0 - 16.0, 80.0 - 8.0, 32.0, 16.0]);
}

#[test]
fn map_back_offsets_by_crop_position() {
    // resize_factor 4: the crop spans 64 image pixels; crop x = 0.75 is 48 px right of the crop's left edge,
    // which sits at cx_prev − 32 = 18.
    let prev = [40.0, 10.0, 20.0, 40.0];
    let got = map_box_back([0.75, 0.25, 0.125, 0.1875], prev, 4.0, 256);
    let (w, h) = (0.125 * 64.0, 0.1875 * 64.0);
    close(
        got,
        [18.0 + 48.0 - w / 2.0, (30.0 - 32.0) + 16.0 - h / 2.0, w, h],
    );
}

#[test]
fn clip_keeps_inside_boxes_unchanged() {
    close(
        clip_box([10.0, 20.0, 30.0, 40.0], 100.0, 200.0, CLIP_MARGIN),
        [10.0, 20.0, 30.0, 40.0],
    );
}

#[test]
fn clip_hand_cases() {
    // Left/top overflow: x1 → 0, x2 stays; width = x2.
    close(
        clip_box([-15.0, -5.0, 30.0, 20.0], 100.0, 200.0, 10.0),
        [0.0, 0.0, 15.0, 15.0],
    );
    // Right/bottom overflow: x1 capped at W − 10, x2 at W.
    close(
        clip_box([195.0, 98.0, 30.0, 20.0], 100.0, 200.0, 10.0),
        [190.0, 90.0, 10.0, 10.0],
    );
    // Entirely left of the image: x2 = max(10, x2) = 10 with x1 = 0.
    close(
        clip_box([-50.0, 10.0, 20.0, 20.0], 100.0, 200.0, 10.0),
        [0.0, 10.0, 10.0, 20.0],
    );
    // A tiny box grows to the margin.
    close(
        clip_box([50.0, 50.0, 2.0, 3.0], 100.0, 200.0, 10.0),
        [50.0, 50.0, 10.0, 10.0],
    );
    // Entirely right of the image: x1 = W − 10, x2 = W.
    close(
        clip_box([300.0, 10.0, 20.0, 20.0], 100.0, 200.0, 10.0),
        [190.0, 10.0, 10.0, 20.0],
    );
}

#[test]
fn perfect_predictor_reproduces_ground_truth() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root, 1, 12);
    let bench = Benchmark::open(BenchmarkKind::UavDark135, &root, true).expect("open");
    let seq = &bench.sequences[0];
    let gt = bench.annotation(seq).expect("anno");
    let frames = bench.frames(seq, gt.len()).expect("frames");
    let mut tracker = Tracker::new(BrightBoxPredictor::new(), TrackerParams::default());
    let mut seen = Vec::new();
    let run = track_frames(&mut tracker, &frames, gt[0], |i| seen.push(i)).expect("track");
    assert_eq!(seen, (0..12).collect::<Vec<_>>());
    assert_eq!(run.boxes.len(), 12);
    assert_eq!(run.times.len(), 12);
    assert_eq!(run.boxes[0], gt[0], "frame 0 is the init box");
    for (t, (p, g)) in run.boxes.iter().zip(&gt).enumerate().skip(1) {
        let o = iou(p, g);
        assert!(o > 0.85, "frame {t}: IoU {o} of {p:?} vs {g:?}");
        assert!(
            (p[0] - g[0]).abs() < 1.5 && (p[1] - g[1]).abs() < 1.5,
            "frame {t}: {p:?} vs {g:?}"
        );
    }
    assert_eq!(tracker.predictor().templates_set, 1);
    assert_eq!(tracker.predictor().predictions, 11);
}

#[test]
fn resumes_only_missing_sequences() {
    let dir = tempdir();
    let root = path_of(&dir);
    let names = write_benchmark(&root.join("bench"), 3, 5);
    let bench =
        Benchmark::open(BenchmarkKind::UavDark135, &root.join("bench"), true).expect("open");
    let out = ResultDir::new(root.join("results/fake"));

    let mut tracker = Tracker::new(BrightBoxPredictor::new(), TrackerParams::default());
    let mut manifest = prepared_manifest(&root, &bench, &out, b"w");
    let first = run_benchmark(
        &mut tracker,
        &bench,
        TrackPlan::read(&bench).unwrap(),
        &out,
        &mut manifest,
        |_| {},
    )
    .expect("run");
    assert_eq!(first.tracked, names);
    assert!(first.skipped.is_empty());
    for n in &names {
        assert_eq!(out.read_boxes(n).expect("boxes").len(), 5);
        assert_eq!(out.read_times(n).expect("times").map(|t| t.len()), Some(5));
    }

    let second = run_benchmark(
        &mut tracker,
        &bench,
        TrackPlan::read(&bench).unwrap(),
        &out,
        &mut manifest,
        |_| {},
    )
    .expect("rerun");
    assert!(second.tracked.is_empty());
    assert_eq!(second.skipped, names);

    std::fs::remove_file(out.boxes_path(&names[1])).unwrap();
    let mut fresh = Tracker::new(BrightBoxPredictor::new(), TrackerParams::default());
    let mut manifest = prepared_manifest(&root, &bench, &out, b"w");
    let third = run_benchmark(
        &mut fresh,
        &bench,
        TrackPlan::read(&bench).unwrap(),
        &out,
        &mut manifest,
        |_| {},
    )
    .expect("resume");
    assert_eq!(third.tracked, vec![names[1].clone()]);
    assert_eq!(third.skipped, vec![names[0].clone(), names[2].clone()]);
    assert_eq!(fresh.predictor().templates_set, 1);
    assert!(out.is_done(&names[1]));
    // No temporary files are left beside the results.
    let leftovers: Vec<_> = std::fs::read_dir(&out.dir)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

#[test]
fn draw_box_outlines_and_clips() {
    use dcpt_eval::render::draw_box;
    let mut img = image::RgbImage::new(20, 10);
    let green = image::Rgb([0, 255, 0]);
    draw_box(&mut img, [2.0, 3.0, 5.0, 4.0], green, 1);
    assert_eq!(*img.get_pixel(2, 3), green);
    assert_eq!(*img.get_pixel(6, 6), green);
    assert_eq!(
        *img.get_pixel(4, 4),
        image::Rgb([0, 0, 0]),
        "inside stays untouched"
    );
    draw_box(&mut img, [15.0, -5.0, 30.0, 30.0], green, 2);
    assert_eq!(*img.get_pixel(19, 9), green, "clipped at the image border");
}

#[test]
fn a_plan_read_from_other_sequences_is_refused() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root.join("three"), 3, 4);
    write_benchmark(&root.join("two"), 2, 4);
    let three =
        Benchmark::open(BenchmarkKind::UavDark135, &root.join("three"), true).expect("open");
    let two = Benchmark::open(BenchmarkKind::UavDark135, &root.join("two"), true).expect("open");
    let out = ResultDir::new(root.join("results/fake"));
    let mut tracker = Tracker::new(BrightBoxPredictor::new(), TrackerParams::default());
    let mut manifest = prepared_manifest(&root, &two, &out, b"w");
    let plan = TrackPlan::read(&three).unwrap();
    let msg = run_benchmark(&mut tracker, &two, plan, &out, &mut manifest, |_| {})
        .expect_err("plan of another benchmark")
        .to_string();
    assert!(msg.contains("other sequences"), "{msg}");
    assert_eq!(tracker.predictor().templates_set, 0, "nothing was tracked");
}
