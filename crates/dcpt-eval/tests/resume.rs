//! A results folder is resumed only with the data, weights and files it records: other data under the same
//! sequence names is refused, a cut-short result is tracked again, a run that tracked nothing blocks nobody,
//! `replace` deletes only what a manifest lists, a second writer is refused by the folder's lock, tracker
//! names are one folder name, and a time file that does not fit its results gives no FPS.

mod common;

use std::path::Path;

use common::*;
use dcpt_eval::results::ResultDir;
use dcpt_eval::tracker::{run_benchmark, Progress};
use dcpt_eval::{
    check_tracker_name, plan_result_dir, prepare_result_dir, score_trackers, tracker_names,
    Benchmark, BenchmarkKind, EvalError, EvalManifest, Preparation, TrackPlan, Tracker,
    TrackerParams,
};

fn open(root: &Path) -> Benchmark {
    Benchmark::open(BenchmarkKind::UavDark135, root, true).expect("open")
}

/// Tracks every sequence of `bench` into `out` with the fake predictor; returns the tracked sequence names
/// and the notes.
fn track_all(root: &Path, bench: &Benchmark, out: &ResultDir) -> (Vec<String>, Vec<String>) {
    let mut manifest = prepared_manifest(root, bench, out, b"w");
    let mut tracker = Tracker::new(BrightBoxPredictor::new(), TrackerParams::default());
    let mut notes = Vec::new();
    let summary = run_benchmark(
        &mut tracker,
        bench,
        TrackPlan::read(bench).unwrap(),
        out,
        &mut manifest,
        |e| {
            if let Progress::Note { message, .. } = e {
                notes.push(message.to_string());
            }
        },
    )
    .expect("run");
    (summary.tracked, notes)
}

/// The manifest a run of the fake predictor on `bench` would record (not written).
fn manifest_for(root: &Path, bench: &Benchmark, weights_bytes: &[u8]) -> EvalManifest {
    let weights = root.join(format!("weights-{}.bin", weights_bytes.len()));
    std::fs::write(&weights, weights_bytes).unwrap();
    EvalManifest::new(
        bench.kind.id(),
        &weights,
        serde_json::Value::Null,
        "fp32",
        "cpu",
        &bench.root,
    )
    .unwrap()
}

fn plan(root: &Path, bench: &Benchmark, out: &ResultDir, replace: bool) -> Preparation {
    let manifest = manifest_for(root, bench, b"w");
    plan_result_dir(
        out,
        &manifest,
        bench,
        TrackPlan::read(bench).unwrap().data(),
        replace,
    )
    .unwrap()
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let target = to.join(e.file_name());
        if e.path().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), &target).unwrap();
        }
    }
}

#[test]
fn a_resume_on_other_data_under_the_same_names_is_refused_and_a_moved_copy_resumes() {
    let dir = tempdir();
    let root = path_of(&dir);
    let night = root.join("night");
    write_benchmark(&night, 2, 5);
    let out = ResultDir::new(root.join("results/t"));
    assert_eq!(track_all(&root, &open(&night), &out).0.len(), 2);

    // The same files elsewhere (copied: new modification times): resumed.
    let moved = root.join("moved");
    copy_dir(&night, &moved);
    assert_eq!(
        plan(&root, &open(&moved), &out, false),
        Preparation::Resumed
    );

    // Another benchmark with the same sequence names: seq01's ground truth and seq02's frames differ.
    let day = root.join("day");
    copy_dir(&night, &day);
    write_boxes(&day.join("anno/seq01.txt"), &moving_box(5, 5));
    draw_frame(&[5.0, 5.0, 60.0, 40.0])
        .save(day.join("data_seq/seq02/00003.png"))
        .unwrap();
    let bench = open(&day);
    match plan(&root, &bench, &out, false) {
        Preparation::Refused { holds, replaceable } => {
            assert!(replaceable);
            assert!(
                holds.contains("sequence seq01: the annotation")
                    && holds.contains(&day.join("anno/seq01.txt").display().to_string()),
                "{holds}"
            );
            assert!(
                holds.contains("sequence seq02: the frames in")
                    && holds.contains(&day.join("data_seq/seq02").display().to_string()),
                "{holds}"
            );
        }
        other => panic!("expected a refusal, got {other:?}"),
    }
    // Replacing clears the old results; the run then tracks both sequences on the new data.
    let mut manifest = manifest_for(&root, &bench, b"w");
    let track_plan = TrackPlan::read(&bench).unwrap();
    let cleared = prepare_result_dir(&out, &mut manifest, &bench, track_plan.data(), true).unwrap();
    // Two result and two time files, and the manifest.
    assert_eq!(cleared, Preparation::Cleared { removed: 5 });
    let mut tracker = Tracker::new(BrightBoxPredictor::new(), TrackerParams::default());
    let summary = run_benchmark(
        &mut tracker,
        &bench,
        TrackPlan::read(&bench).unwrap(),
        &out,
        &mut manifest,
        |_| {},
    )
    .unwrap();
    assert_eq!(summary.tracked.len(), 2);
    assert_eq!(plan(&root, &bench, &out, false), Preparation::Resumed);
}

#[test]
fn a_manifest_of_an_older_version_is_not_trusted_with_the_data() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root.join("b"), 1, 4);
    let bench = open(&root.join("b"));
    let out = ResultDir::new(root.join("results/t"));
    track_all(&root, &bench, &out);
    let mut old: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.manifest_path()).unwrap()).unwrap();
    old["format"] = "dcpt-eval-manifest-1".into();
    old.as_object_mut().unwrap().remove("sequences");
    std::fs::write(out.manifest_path(), old.to_string()).unwrap();
    match plan(&root, &bench, &out, false) {
        Preparation::Refused { holds, replaceable } => {
            assert!(replaceable && holds.contains("older dcpt"), "{holds}")
        }
        other => panic!("expected a refusal, got {other:?}"),
    }
}

#[test]
fn a_cut_short_result_is_tracked_again() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root.join("b"), 2, 5);
    let bench = open(&root.join("b"));
    let out = ResultDir::new(root.join("results/t"));
    track_all(&root, &bench, &out);
    let boxes = out.read_boxes("seq01").unwrap();
    out.write_sequence("seq01", &boxes[..2], &[0.1, 0.1])
        .unwrap();
    let (tracked, notes) = track_all(&root, &bench, &out);
    assert_eq!(tracked, vec!["seq01".to_string()]);
    assert!(
        notes
            .iter()
            .any(|n| n.contains("holds 2 of the 5 rows") && n.contains("tracked again")),
        "{notes:?}"
    );
    assert_eq!(out.read_boxes("seq01").unwrap().len(), 5);
}

#[test]
fn a_run_that_tracked_nothing_blocks_no_other_run() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root.join("b"), 1, 3);
    let bench = open(&root.join("b"));
    let out = ResultDir::new(root.join("results/t"));
    // A run with other weights prepared the folder and stopped before its first sequence.
    prepared_manifest(&root, &bench, &out, b"other weights");
    assert!(out.manifest_path().is_file());
    assert_eq!(plan(&root, &bench, &out, false), Preparation::Started);
}

#[test]
fn replace_deletes_only_the_files_a_manifest_lists() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root.join("b"), 1, 3);
    let bench = open(&root.join("b"));
    let out = ResultDir::new(root.join("results/t"));
    track_all(&root, &bench, &out);
    std::fs::write(out.dir.join("notes.txt"), "mine\n").unwrap();
    let mut other = manifest_for(&root, &bench, b"other weights");
    let track_plan = TrackPlan::read(&bench).unwrap();
    let cleared = prepare_result_dir(&out, &mut other, &bench, track_plan.data(), true).unwrap();
    // seq01.txt, seq01_time.txt and the manifest.
    assert_eq!(cleared, Preparation::Cleared { removed: 3 });
    assert!(!out.boxes_path("seq01").exists() && !out.times_path("seq01").exists());
    assert_eq!(
        std::fs::read_to_string(out.dir.join("notes.txt")).unwrap(),
        "mine\n"
    );

    // A folder of .txt files that no manifest describes (a benchmark's annotations): never deleted.
    let anno = ResultDir::new(root.join("b/anno"));
    match plan(&root, &bench, &anno, true) {
        Preparation::Refused { holds, replaceable } => {
            assert!(
                !replaceable && holds.contains("neither used nor deleted"),
                "{holds}"
            )
        }
        other => panic!("expected a refusal, got {other:?}"),
    }
    assert!(root.join("b/anno/seq01.txt").is_file());
}

#[test]
fn a_second_writer_is_refused_by_the_folder_lock() {
    let dir = tempdir();
    let out = ResultDir::new(path_of(&dir).join("results/t"));
    let held = out.lock().unwrap();
    match out.lock() {
        Err(EvalError::Locked { lock, pid }) => {
            assert_eq!(lock, out.lock_path());
            assert_eq!(pid, Some(std::process::id()));
        }
        other => panic!("expected Locked, got {other:?}"),
    }
    drop(held);
    out.lock().expect("free again");
}

#[test]
fn tracker_names_are_one_folder_name_listed_once() {
    for bad in ["", ".", "..", "a/b", "../x", "a\\b"] {
        let msg = check_tracker_name(bad).unwrap_err().to_string();
        assert!(msg.contains("tracker name"), "{bad}: {msg}");
    }
    check_tracker_name("dcpt-step-00000468").unwrap();
    let names = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    assert_eq!(
        tracker_names(&names(&["a", "b", "a"])).unwrap(),
        names(&["a", "b"])
    );
    let msg = tracker_names(&names(&[""])).unwrap_err().to_string();
    assert!(msg.contains("list of trackers is empty"), "{msg}");
    assert!(tracker_names(&names(&["a", ".."])).is_err());
}

#[test]
fn a_time_file_that_does_not_fit_its_results_gives_no_fps() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root, 2, 4);
    let bench = Benchmark::open(BenchmarkKind::UavDark135, &root, false).expect("open");
    let out = ResultDir::new(root.join("results/t"));
    let gt = moving_box(0, 4);
    out.write_sequence("seq01", &gt, &[0.5, 0.5, 0.5, 0.5])
        .unwrap();
    // Cut short: 2 times for 4 rows. Its frames per second would be 2 / 0.2 = 10, not the 2 of seq01.
    out.write_sequence("seq02", &moving_box(1, 4), &[0.1, 0.1])
        .unwrap();
    let report = score_trackers(&bench, std::slice::from_ref(&out)).unwrap();
    let t = &report.trackers[0];
    assert_eq!(t.unmatched_times, vec!["seq02".to_string()]);
    assert_eq!(t.fps, Some(2.0));
    assert!(
        t.notes
            .iter()
            .any(|n| n.sequence == "seq02" && n.message.contains("left out of FPS")),
        "{:?}",
        t.notes
    );
    let table = report.markdown_table();
    assert!(
        table.contains("2.0*") && table.contains("FPS over 1 of 2 sequences"),
        "{table}"
    );
}
