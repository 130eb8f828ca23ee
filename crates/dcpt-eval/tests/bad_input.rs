//! Bad input gives an error naming the file and line (or the folders looked for), never a panic.

mod common;

use common::*;
use dcpt_eval::results::{read_boxes, ResultDir};
use dcpt_eval::tracker::run_benchmark;
use dcpt_eval::{score_trackers, Benchmark, BenchmarkKind, TrackPlan, Tracker, TrackerParams};

#[test]
fn annotation_line_with_three_fields_names_file_and_line() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root, 2, 4);
    let anno = root.join("anno/seq02.txt");
    std::fs::write(&anno, "1,2,30,40\n2,3,30,40\n3,4,30\n").unwrap();
    let bench = Benchmark::open(BenchmarkKind::UavDark135, &root, false).expect("open");
    let out = ResultDir::new(root.join("results/t"));
    out.write_sequence("seq01", &[[1.0, 2.0, 3.0, 4.0]], &[0.1])
        .unwrap();
    out.write_sequence("seq02", &[[1.0, 2.0, 3.0, 4.0]], &[0.1])
        .unwrap();
    let msg = score_trackers(&bench, &[out])
        .expect_err("bad annotation")
        .to_string();
    assert!(msg.contains(&format!("{}:3:", anno.display())), "{msg}");
    assert!(msg.contains("expected 4 numbers"), "{msg}");
}

#[test]
fn non_numeric_field_names_line() {
    let dir = tempdir();
    let p = dir.path().join("r.txt");
    std::fs::write(&p, "1\t2\t3\t4\n\n5,6,seven,8\n").unwrap();
    let msg = read_boxes(&p).expect_err("bad number").to_string();
    assert!(
        msg.contains("r.txt:3:") && msg.contains("\"seven\""),
        "{msg}"
    );
}

#[test]
fn empty_results_file_is_an_error_naming_it() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root, 1, 3);
    let bench = Benchmark::open(BenchmarkKind::UavDark135, &root, false).expect("open");
    let out = ResultDir::new(root.join("results/t"));
    std::fs::create_dir_all(&out.dir).unwrap();
    std::fs::write(out.boxes_path("seq01"), "\n").unwrap();
    let msg = score_trackers(&bench, std::slice::from_ref(&out))
        .expect_err("empty")
        .to_string();
    assert!(
        msg.contains(&out.boxes_path("seq01").display().to_string()) && msg.contains("empty"),
        "{msg}"
    );
}

#[test]
fn missing_result_file_names_it() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root, 2, 3);
    let bench = Benchmark::open(BenchmarkKind::UavDark135, &root, false).expect("open");
    let out = ResultDir::new(root.join("results/t"));
    out.write_sequence("seq01", &[[1.0, 2.0, 3.0, 4.0]], &[0.1])
        .unwrap();
    let msg = score_trackers(&bench, std::slice::from_ref(&out))
        .expect_err("missing")
        .to_string();
    assert!(
        msg.contains("seq02.txt") && msg.contains("no result"),
        "{msg}"
    );
}

#[test]
fn negative_size_prediction_names_line() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root, 1, 3);
    let bench = Benchmark::open(BenchmarkKind::UavDark135, &root, false).expect("open");
    let out = ResultDir::new(root.join("results/t"));
    std::fs::create_dir_all(&out.dir).unwrap();
    std::fs::write(out.boxes_path("seq01"), "1,2,3,4\n1,2,-3,4\n1,2,3,4\n").unwrap();
    let msg = score_trackers(&bench, std::slice::from_ref(&out))
        .expect_err("negative")
        .to_string();
    assert!(
        msg.contains("seq01.txt:2:") && msg.contains("negative"),
        "{msg}"
    );
}

#[test]
fn missing_frames_are_reported_with_the_folder() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root, 1, 4);
    std::fs::remove_file(root.join("data_seq/seq01/00004.png")).unwrap();
    let msg = tracking_error(&root, BrightBoxPredictor::new());
    assert!(
        msg.contains("data_seq/seq01") && msg.contains("3 frames for 4 annotation rows"),
        "{msg}"
    );
}

/// The manifest of a fresh results folder for `root`'s benchmark.
fn fresh_manifest(root: &std::path::Path) -> dcpt_eval::EvalManifest {
    let weights = root.join("weights.bin");
    std::fs::write(&weights, b"w").unwrap();
    dcpt_eval::EvalManifest::new(
        "uavdark135",
        &weights,
        serde_json::Value::Null,
        "fp32",
        "cpu",
        root,
    )
    .unwrap()
}

/// Tracks `root`'s benchmark with `predictor` into `results/t` and returns the error it ends with.
fn tracking_error(root: &std::path::Path, predictor: impl dcpt_eval::BoxPredictor) -> String {
    let bench = Benchmark::open(BenchmarkKind::UavDark135, root, true).expect("open");
    let mut tracker = Tracker::new(predictor, TrackerParams::default());
    let out = ResultDir::new(root.join("results/t"));
    let mut manifest = fresh_manifest(root);
    let err = TrackPlan::read(&bench)
        .and_then(|plan| run_benchmark(&mut tracker, &bench, plan, &out, &mut manifest, |_| {}))
        .expect_err("tracking should fail")
        .to_string();
    assert!(
        !out.is_done("seq01"),
        "no result written for a failed sequence"
    );
    err
}

/// Frames are matched to annotation rows in order: a renamed (or missing) frame in the middle would shift every
/// later frame onto the next row's box, so it is refused before anything is tracked, naming the gap.
#[test]
fn a_gap_in_the_frame_numbers_is_refused_before_tracking() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root, 1, 5);
    let frames = root.join("data_seq/seq01");
    std::fs::rename(frames.join("00003.png"), frames.join("00006.png")).unwrap();
    let bench = Benchmark::open(BenchmarkKind::UavDark135, &root, true).expect("open");
    let msg = TrackPlan::read(&bench).err().expect("a gap").to_string();
    assert!(
        msg.contains("data_seq/seq01")
            && msg.contains("00004.png follows 00002.png: frame number 3 is missing"),
        "{msg}"
    );
}

/// An error part way through a sequence (here the crop of an initial box too large to cut) names the
/// sequence and its annotation.
#[test]
fn an_error_while_tracking_names_the_sequence() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root, 1, 3);
    let anno = root.join("anno/seq01.txt");
    std::fs::write(&anno, "10,10,1e30,1e30\n10,10,20,20\n10,10,20,20\n").unwrap();
    let msg = tracking_error(&root, BrightBoxPredictor::new());
    assert!(
        msg.starts_with(&format!("sequence seq01 (annotation {})", anno.display()))
            && msg.contains("crop"),
        "{msg}"
    );
}

#[test]
fn unknown_layout_lists_what_was_looked_for() {
    let dir = tempdir();
    let root = path_of(&dir);
    std::fs::create_dir_all(root.join("frames/seqA")).unwrap();
    let msg = Benchmark::open(BenchmarkKind::Nat2021, &root, true)
        .expect_err("no layout")
        .to_string();
    assert!(msg.contains("no NAT2021 layout found"), "{msg}");
    assert!(
        msg.contains("anno/<seq>.txt") && msg.contains("anno_revise/<seq>.txt"),
        "{msg}"
    );
}

#[test]
fn frames_without_annotation_folder_is_a_layout_error_listing_frame_dirs() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root, 1, 2);
    std::fs::rename(root.join("data_seq"), root.join("elsewhere")).unwrap();
    let msg = Benchmark::open(BenchmarkKind::DarkTrack2021, &root, true)
        .expect_err("no frames")
        .to_string();
    assert!(msg.contains("data_seq/<seq>/ (frames)"), "{msg}");
}

#[test]
fn unknown_sequence_in_subset_is_an_error_listing_known_ones() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root, 2, 2);
    let mut bench = Benchmark::open(BenchmarkKind::UavDark135, &root, false).expect("open");
    let msg = bench
        .select(&["seq09".into()])
        .expect_err("unknown")
        .to_string();
    assert!(
        msg.contains("seq09") && msg.contains("seq01, seq02"),
        "{msg}"
    );
    // Spaces around a name and an empty name (`a, b,` as typed) are not names.
    bench
        .select(&["seq02".into(), " seq01".into(), "".into()])
        .expect("subset");
    let names: Vec<&str> = bench.sequences.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["seq02", "seq01"]);
    bench.select(&["seq02".into()]).expect("subset");
    assert_eq!(bench.sequences.len(), 1);
}

#[test]
fn unknown_benchmark_name_lists_known_ones() {
    let msg = "vot2020"
        .parse::<BenchmarkKind>()
        .expect_err("unknown")
        .to_string();
    assert!(
        msg.contains("uavdark135") && msg.contains("nat2021l"),
        "{msg}"
    );
    assert_eq!(
        "NAT2021-L".parse::<BenchmarkKind>().unwrap(),
        BenchmarkKind::Nat2021L
    );
}

/// A predictor whose network has gone NaN.
struct NanPredictor(candle_core::Device);

impl dcpt_eval::BoxPredictor for NanPredictor {
    fn set_template(&mut self, _: &candle_core::Tensor) -> dcpt_eval::Result<()> {
        Ok(())
    }

    fn predict(&mut self, _: &candle_core::Tensor) -> dcpt_eval::Result<[f32; 4]> {
        Ok([f32::NAN, 0.5, 0.1, 0.1])
    }

    fn device(&self) -> &candle_core::Device {
        &self.0
    }
}

/// A non-finite box from the network is an error, not a box clipped to the frame's edge that reads as a result.
#[test]
fn a_non_finite_prediction_is_an_error() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root, 1, 3);
    let msg = tracking_error(&root, NanPredictor(candle_core::Device::Cpu));
    assert!(
        msg.starts_with("sequence seq01") && msg.contains("not finite"),
        "{msg}"
    );
}
