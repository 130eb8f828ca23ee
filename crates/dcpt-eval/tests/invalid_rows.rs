//! Invalid annotation rows (NaN, or w or h ≤ 0) are scored as pytracking scores them in both dataset kinds, and
//! results of the wrong length are padded or cut with a note (docs/SPEC.md §7).

mod common;

use common::*;
use dcpt_eval::measures::{sequence_errors, Curves, DatasetKind, MeasureError};
use dcpt_eval::results::ResultDir;
use dcpt_eval::{score_trackers, Benchmark, BenchmarkKind};

const NAN: f64 = f64::NAN;

/// Four frames, the prediction equal to the annotation except where the annotation is invalid.
fn annotation() -> Vec<[f64; 4]> {
    vec![
        [10.0, 10.0, 20.0, 20.0],
        [12.0, 10.0, 20.0, 20.0],
        [NAN, NAN, NAN, NAN],
        [14.0, 10.0, 0.0, 20.0],
    ]
}

fn prediction() -> Vec<[f64; 4]> {
    vec![
        [10.0, 10.0, 20.0, 20.0],
        [12.0, 10.0, 20.0, 20.0],
        [50.0, 50.0, 20.0, 20.0],
        [14.0, 10.0, 20.0, 20.0],
    ]
}

#[test]
fn uav_kind_counts_invalid_frames_as_misses_in_success_and_hits_in_precision_over_all_frames() {
    let errors = sequence_errors(&prediction(), &annotation(), DatasetKind::Uav).unwrap();
    assert_eq!(errors.valid, vec![true, true, false, false]);
    assert_eq!(errors.frames_scored(), 4);
    let c = Curves::from_errors(&errors);
    assert_eq!(c.success[0], 0.5, "2 of 4 frames overlap");
    assert_eq!(
        c.precision[0], 1.0,
        "invalid frames are hits (centre error −1)"
    );
    assert_eq!(c.norm_precision[0], 1.0);
}

#[test]
fn other_kind_scores_nan_rows_as_invalid_misses_over_every_frame() {
    let errors = sequence_errors(&prediction(), &annotation(), DatasetKind::Other).unwrap();
    assert_eq!(errors.frames_scored(), 4);
    assert_eq!(errors.invalid_frames(), 2);
    assert!(errors.center[2].is_infinite() && errors.overlap[2] == -1.0);
    let c = Curves::from_errors(&errors);
    // pytracking: the numerators count the two valid, perfect frames; the denominator is every frame.
    assert_eq!(c.success[0], 0.5);
    assert_eq!(
        c.precision[0], 0.5,
        "invalid frames are misses outside the uav rule"
    );
    assert_eq!(c.success[20], 0.0, "IoU > 1 never holds");
}

#[test]
fn a_sequence_without_valid_rows_is_an_error_not_a_division_by_zero() {
    let anno = vec![[1.0, 1.0, 0.0, 0.0], [NAN; 4]];
    let pred = vec![[1.0, 1.0, 5.0, 5.0]; 2];
    assert_eq!(
        sequence_errors(&pred, &anno, DatasetKind::Other).unwrap_err(),
        MeasureError::NoValidFrames
    );
}

/// An OTB-kind benchmark whose annotation has a NaN row and a zero-width row is scored, with notes for the
/// invalid rows and for results that are shorter (padded) or longer (cut) than the annotation.
#[test]
fn score_notes_invalid_rows_and_padded_or_cut_results() {
    let dir = tempdir();
    let root = path_of(&dir);
    std::fs::create_dir_all(root.join("anno")).unwrap();
    std::fs::write(
        root.join("anno/a.txt"),
        "10,10,20,20\n12,10,20,20\nNaN,NaN,NaN,NaN\n14,10,0,20\n",
    )
    .unwrap();
    std::fs::write(root.join("anno/b.txt"), "10,10,20,20\n10,10,20,20\n").unwrap();
    let out = ResultDir::new(root.join("results/t"));
    out.write_sequence(
        "a",
        &[[10.0, 10.0, 20.0, 20.0], [12.0, 10.0, 20.0, 20.0]],
        &[0.1, 0.1],
    )
    .unwrap();
    std::fs::write(out.boxes_path("b"), "10,10,20,20\n10,10,20,20\n1,1,1,1\n").unwrap();
    let bench = Benchmark::open(BenchmarkKind::Otb, &root, false).expect("open");
    let report = score_trackers(&bench, std::slice::from_ref(&out)).expect("score NaN rows");
    let t = &report.trackers[0];
    let notes: Vec<String> = t
        .notes
        .iter()
        .map(|n| format!("{}: {}", n.sequence, n.message))
        .collect();
    let all = notes.join("\n");
    assert!(
        all.contains("a: 2 result rows for 4 annotation rows: padded with 2 zero boxes"),
        "{all}"
    );
    assert!(
        all.contains("a: 2 of 4 annotation rows are invalid"),
        "{all}"
    );
    assert!(
        all.contains("b: 3 result rows for 2 annotation rows: cut to 2"),
        "{all}"
    );
    // a: frames 0 and 1 are perfect, the padded frames are invalid in the annotation: 2 of 4 frames.
    assert_eq!(t.sequence_curves["a"].success[0], 0.5);
    assert_eq!(t.missing_times, vec!["b".to_string()]);
    let table = report.markdown_table();
    assert!(
        table.contains("FPS over 1 of 2 sequences; no _time.txt for b"),
        "{table}"
    );
    assert!(table.contains("t / a: 2 result rows"), "{table}");
}

/// An annotation row with a NaN coordinate but a positive size is a valid frame whose overlap is NaN:
/// pytracking stops there ("Nans in calculated overlap"), and so do we, instead of scoring the frame as if
/// the coordinate were not there (which the NaN-dropping `f64::max` once did: a hit in success, a miss in
/// precision).
#[test]
fn a_nan_coordinate_with_a_positive_size_is_an_error_in_either_kind() {
    let mut anno = annotation();
    anno[1] = [NAN, 10.0, 20.0, 20.0];
    for kind in [DatasetKind::Uav, DatasetKind::Other] {
        assert_eq!(
            sequence_errors(&prediction(), &anno, kind).unwrap_err(),
            MeasureError::NanOverlap { row: 1 }
        );
    }
    assert!(dcpt_eval::measures::iou(&[NAN, 10.0, 20.0, 20.0], &[10.0, 10.0, 20.0, 20.0]).is_nan());
    assert!(dcpt_eval::measures::iou(&[10.0, 10.0, 20.0, 20.0], &[10.0, NAN, 20.0, 20.0]).is_nan());
}

#[test]
fn score_names_the_annotation_line_of_a_nan_coordinate() {
    let dir = tempdir();
    let root = path_of(&dir);
    std::fs::create_dir_all(root.join("anno")).unwrap();
    std::fs::write(
        root.join("anno/a.txt"),
        "10,10,20,20\n10,NaN,20,20\n10,10,20,20\n",
    )
    .unwrap();
    let out = ResultDir::new(root.join("results/t"));
    out.write_sequence("a", &[[10.0, 10.0, 20.0, 20.0]; 3], &[0.1; 3])
        .unwrap();
    let bench = Benchmark::open(BenchmarkKind::UavDark135, &root, false).expect("open");
    let err = score_trackers(&bench, std::slice::from_ref(&out))
        .unwrap_err()
        .to_string();
    assert!(err.contains("anno/a.txt") && err.contains(":2"), "{err}");
    assert!(err.contains("NaN"), "{err}");
}
