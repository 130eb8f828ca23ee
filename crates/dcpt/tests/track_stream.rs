//! `track_stream` over the test clip gives the boxes that frame-by-frame `Tracker` calls give, on the frames its
//! selection picks, and stops after the current frame when asked.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use dcpt::{
    track_stream, BoxXywh, Compute, FrameSource, Selection, SinkError, StreamOptions, TrackSink,
    TrackedFrame, Tracker,
};

const INIT: BoxXywh = [40.0, 50.0, 48.0, 40.0];

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn tracker(dir: &Path) -> Tracker {
    let config = repo().join("configs/tiny.toml");
    let cfg = dcpt::DcptConfig::from_toml_file(&config).unwrap();
    let (varmap, _) = dcpt_model::checkpoint::fresh_varmap_model_seeded(
        &cfg.model,
        &candle_core::Device::Cpu,
        11,
    )
    .unwrap();
    let weights = dir.join("tiny.safetensors");
    varmap.save(&weights).unwrap();
    Tracker::from_files(&config, &weights, &Compute::cpu_fp32()).unwrap()
}

fn clip() -> PathBuf {
    repo().join("tests/data/video/clip.mp4")
}

#[derive(Default)]
struct Collect(Vec<(usize, BoxXywh)>);

impl TrackSink for Collect {
    fn frame(&mut self, frame: TrackedFrame) -> Result<(), SinkError> {
        self.0.push((frame.index, frame.bbox));
        Ok(())
    }
}

#[test]
fn stream_matches_frame_by_frame_tracking() {
    let dir = tempfile::tempdir().unwrap();
    let mut t = tracker(dir.path());
    let selection = Selection::new(2, 3, Some(4)).unwrap();
    let mut source = FrameSource::video(&clip()).unwrap().select(selection);
    let mut sink = Collect::default();
    let options = StreamOptions {
        init: INIT,
        stop: None,
    };
    let run = track_stream(&mut t, &mut source, &mut sink, &options);
    run.outcome.unwrap();
    assert_eq!(run.indices, vec![2, 5, 8, 11]);
    assert_eq!(run.times.len(), 4);

    let mut all = FrameSource::video(&clip()).unwrap();
    let mut frames = Vec::new();
    while let Some(f) = all.next_frame().unwrap() {
        frames.push(f.image);
    }
    let mut expected = vec![(2, INIT)];
    t.initialize(&frames[2], INIT).unwrap();
    for i in [5, 8, 11] {
        expected.push((i, t.track(&frames[i]).unwrap()));
    }
    assert_eq!(sink.0, expected);
    assert_eq!(
        run.boxes,
        expected.iter().map(|(_, b)| *b).collect::<Vec<_>>()
    );
}

#[test]
fn stop_flag_and_bad_init_end_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let mut t = tracker(dir.path());
    let stop = Arc::new(AtomicBool::new(true));
    let mut source = FrameSource::video(&clip()).unwrap();
    let options = StreamOptions {
        init: INIT,
        stop: Some(stop),
    };
    let run = track_stream(&mut t, &mut source, &mut Collect::default(), &options);
    run.outcome.unwrap();
    assert_eq!(run.boxes, vec![INIT]);

    let mut source = FrameSource::video(&clip()).unwrap();
    let options = StreamOptions {
        init: [300.0, 10.0, 40.0, 20.0],
        stop: None,
    };
    let run = track_stream(&mut t, &mut source, &mut Collect::default(), &options);
    let err = run.outcome.unwrap_err().to_string();
    assert!(err.contains("outside the first frame (320x180)"), "{err}");
    assert!(run.boxes.is_empty());
}

/// The library's `Tracker` refuses, as `track_stream` does, what would give boxes that mean nothing: an initial
/// box outside the first frame, a frame of another size than the first, and frames under the clip margin
/// (no box of its size fits in them).
#[test]
fn tracker_refuses_boxes_outside_other_sizes_and_tiny_frames() {
    let dir = tempfile::tempdir().unwrap();
    let mut t = tracker(dir.path());
    let frame = |w: u32, h: u32| dcpt::RgbImage::from_pixel(w, h, dcpt::Rgb([90, 60, 30]));
    let msg = t
        .initialize(&frame(160, 120), [500.0, 500.0, 20.0, 20.0])
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("lies outside the first frame (160x120) and does not overlap it"),
        "{msg}"
    );
    let msg = t
        .initialize(&frame(5, 5), [1.0, 1.0, 3.0, 3.0])
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("a 5x5 frame") && msg.contains("at least 10 px"),
        "{msg}"
    );
    assert!(t.state().is_none());

    t.initialize(&frame(160, 120), [40.0, 40.0, 30.0, 30.0])
        .unwrap();
    let msg = t.track(&frame(32, 24)).unwrap_err().to_string();
    assert!(
        msg.contains("a 32x24 frame after a first frame of 160x120"),
        "{msg}"
    );
    let [x, y, w, h] = t.track(&frame(160, 120)).unwrap();
    assert!(x >= 0.0 && y >= 0.0 && x + w <= 160.0 && y + h <= 120.0);
}

/// A config that cannot be read or parsed is named once in the error, with the line of a parse error.
#[test]
fn config_errors_name_the_file_once() {
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("none.safetensors");
    let missing = dir.path().join("missing.toml");
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[model]\ndepth = \"two\"\n").unwrap();
    for (path, expect) in [(&missing, "No such file"), (&bad, "line 2")] {
        let err = match Tracker::from_files(path, &weights, &Compute::cpu_fp32()) {
            Err(e) => e,
            Ok(_) => panic!("{} loaded", path.display()),
        };
        assert!(matches!(&err, dcpt::Error::Config { path: p, .. } if p == path));
        // The message and its sources, as `anyhow`'s `{:#}` prints them.
        let mut chain = err.to_string();
        let mut cause = std::error::Error::source(&err);
        while let Some(c) = cause {
            chain += &format!(": {c}");
            cause = c.source();
        }
        let name = path.display().to_string();
        assert_eq!(chain.matches(&name).count(), 1, "{chain}");
        assert!(chain.contains(expect), "{chain}");
    }
}
