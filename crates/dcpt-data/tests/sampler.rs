//! Pair sampler: determinism per seed, visibility and gap rules, augmentation consistency.

mod common;

use std::path::PathBuf;
use std::sync::Arc;

use candle_core::Device;
use dcpt_data::processing::flip_horizontal;
use dcpt_data::{
    dataset_from_spec, Dataset, Frames, Loader, PairSampler, ProcessingConfig, Sequence,
    SequenceDataset,
};

fn small_cfg() -> ProcessingConfig {
    ProcessingConfig {
        template_size: 32,
        search_size: 64,
        ..Default::default()
    }
}

fn to_vec(t: &candle_core::Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn same_seed_same_batches_regardless_of_workers() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("got");
    common::synth("got10k", &root, 3, 30, false, 4);
    let ds = dataset_from_spec("got10k", &root, None).unwrap();
    let make = |seed, workers| {
        Loader::new(
            vec![(ds.clone(), 1.0)],
            small_cfg(),
            4,
            8,
            seed,
            workers,
            Device::Cpu,
        )
        .unwrap()
    };
    let a: Vec<_> = make(7, 1).epoch(0).map(|b| b.unwrap()).collect();
    let b: Vec<_> = make(7, 2).epoch(0).map(|b| b.unwrap()).collect();
    assert_eq!(a.len(), 2);
    assert_eq!(a[0].template.dims(), &[4, 3, 32, 32]);
    assert_eq!(a[0].search.dims(), &[4, 3, 64, 64]);
    assert_eq!(a[0].search_boxes.dims(), &[4, 2 + 2]);
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(to_vec(&x.search), to_vec(&y.search));
        assert_eq!(to_vec(&x.search_boxes), to_vec(&y.search_boxes));
        assert_eq!(to_vec(&x.template), to_vec(&y.template));
    }
    // A resumed run: batch 1 of epoch 0 built alone equals the second batch of the iterator.
    let alone = make(7, 2).batch(0, 1).unwrap();
    assert_eq!(to_vec(&alone.search), to_vec(&a[1].search));
    // Another seed or epoch gives other batches.
    let c = make(8, 2).batch(0, 0).unwrap();
    assert_ne!(to_vec(&c.search_boxes), to_vec(&a[0].search_boxes));
    let e1 = make(7, 2).batch(1, 0).unwrap();
    assert_ne!(to_vec(&e1.search_boxes), to_vec(&a[0].search_boxes));
    // Boxes are near the crop centre: the search crop is 4x the target around a jittered centre.
    for v in to_vec(&a[0].search_boxes).chunks(4) {
        let (cx, cy) = (v[0] + v[2] / 2.0, v[1] + v[3] / 2.0);
        assert!(
            (0.0..=1.0).contains(&cx) && (0.0..=1.0).contains(&cy),
            "{v:?}"
        );
        assert!(v[2] > 0.05 && v[2] < 0.8, "{v:?}");
    }
}

fn synthetic_sequence(name: &str, visible: Vec<bool>) -> Sequence {
    let n = visible.len();
    Sequence {
        name: name.into(),
        frames: Frames::Listed(vec![PathBuf::from("unused.jpg"); n]),
        boxes: vec![[10.0, 10.0, 20.0, 20.0]; n],
        visible,
    }
}

#[test]
fn frames_follow_visibility_and_gap_rules() {
    let mut vis: Vec<bool> = (0..300).map(|i| i % 3 != 0).collect();
    vis[299] = true;
    let good = synthetic_sequence("good", vis.clone());
    let short = synthetic_sequence("short", vec![true; 19]);
    let few_visible = synthetic_sequence("few", (0..50).map(|i| i < 4).collect());
    let ds: Arc<dyn SequenceDataset> = Arc::new(Dataset {
        name: "toy".into(),
        is_video: true,
        sequences: vec![short, good, few_visible],
        report: Default::default(),
    });
    let cfg = ProcessingConfig {
        max_gap: 10,
        ..Default::default()
    };
    let sampler = PairSampler::new(vec![(ds.clone(), 1.0)], cfg, 0).unwrap();
    let mut rng = sampler.rng_for(0, 0);
    for _ in 0..2000 {
        let d = sampler.draw_frames(&mut rng);
        assert_eq!(d.sequence, 1, "only the qualifying sequence is drawn");
        assert!(vis[d.template_frame] && vis[d.search_frame]);
        assert!(d.search_frame > d.template_frame);
        // Every visible frame has a visible successor within the gap, so δ stays 0.
        assert!(d.search_frame <= d.template_frame + 10);
    }
    // A visible stretch separated by a long invisible gap: δ must grow to reach it.
    let mut sparse = vec![false; 100];
    sparse[0] = true;
    sparse[95] = true;
    let ds2: Arc<dyn SequenceDataset> = Arc::new(Dataset {
        name: "sparse".into(),
        is_video: true,
        sequences: vec![synthetic_sequence("s", sparse.clone())],
        report: Default::default(),
    });
    let cfg = ProcessingConfig {
        max_gap: 5,
        min_visible_frames_exclusive: 1,
        ..Default::default()
    };
    let sampler = PairSampler::new(vec![(ds2, 1.0)], cfg, 1).unwrap();
    let mut rng = sampler.rng_for(0, 0);
    for _ in 0..200 {
        let d = sampler.draw_frames(&mut rng);
        assert_eq!((d.template_frame, d.search_frame), (0, 95));
    }
    // No qualifying sequence at all is an error naming the dataset.
    let bad: Arc<dyn SequenceDataset> = Arc::new(Dataset {
        name: "empty-ish".into(),
        is_video: true,
        sequences: vec![synthetic_sequence("short", vec![true; 19])],
        report: Default::default(),
    });
    let err = PairSampler::new(vec![(bad, 1.0)], ProcessingConfig::default(), 0)
        .err()
        .unwrap();
    assert!(err.to_string().contains("empty-ish"));
}

#[test]
fn dataset_ratios_are_respected() {
    let mk = |name: &str| -> Arc<dyn SequenceDataset> {
        Arc::new(Dataset {
            name: name.into(),
            is_video: false,
            sequences: vec![synthetic_sequence("img", vec![true])],
            report: Default::default(),
        })
    };
    let sampler = PairSampler::new(
        vec![(mk("a"), 3.0), (mk("b"), 1.0)],
        ProcessingConfig::default(),
        5,
    )
    .unwrap();
    let mut rng = sampler.rng_for(0, 0);
    let mut counts = [0usize; 2];
    for _ in 0..8000 {
        let d = sampler.draw_frames(&mut rng);
        assert_eq!(
            (d.template_frame, d.search_frame),
            (0, 0),
            "image datasets reuse the image"
        );
        counts[d.dataset] += 1;
    }
    let frac = counts[0] as f64 / 8000.0;
    assert!((frac - 0.75).abs() < 0.03, "{frac}");
}

#[test]
fn flip_keeps_box_on_the_object() {
    let mut img = image::RgbImage::new(64, 64);
    // Object occupies columns 5..25, rows 10..30: normalised box (5/64, 10/64, 20/64, 20/64).
    for y in 10..30 {
        for x in 5..25 {
            img.put_pixel(x, y, image::Rgb([255, 0, 0]));
        }
    }
    let mut b = [5.0 / 64.0, 10.0 / 64.0, 20.0 / 64.0, 20.0 / 64.0];
    flip_horizontal(&mut img, &mut b);
    let (x0, x1) = (
        (b[0] * 64.0).round() as u32,
        ((b[0] + b[2]) * 64.0).round() as u32,
    );
    assert_eq!((x0, x1), (39, 59));
    for y in 0..64 {
        for x in 0..64 {
            let inside = (x0..x1).contains(&x) && (10..30).contains(&y);
            assert_eq!(img.get_pixel(x, y)[0] == 255, inside, "pixel {x},{y}");
        }
    }
}

#[test]
fn unreadable_frames_are_counted_not_fatal() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("got");
    common::synth("got10k", &root, 2, 30, false, 6);
    // Corrupt half the frames of sequence 1: garbage, and JPEGs cut short (which the image crate alone would
    // decode as partly grey frames without an error).
    for i in (1..=30).step_by(2) {
        let path = root.join(format!("train/GOT-10k_Train_000001/{i:08}.jpg"));
        if i % 4 == 1 {
            std::fs::write(&path, b"not a jpeg").unwrap();
        } else {
            let bytes = std::fs::read(&path).unwrap();
            std::fs::write(&path, &bytes[..bytes.len() * 3 / 4]).unwrap();
        }
    }
    let ds = dataset_from_spec("got10k", &root, None).unwrap();
    let sampler = PairSampler::new(vec![(ds, 1.0)], small_cfg(), 3).unwrap();
    for i in 0..20 {
        sampler.sample(0, i).unwrap();
    }
    let bad = sampler
        .stats()
        .unreadable_frames
        .load(std::sync::atomic::Ordering::Relaxed);
    assert!(bad > 0);
}

/// Boxes that lie outside their frames (another video's annotation, coordinates in another frame size) leave
/// every crop without image: the error says so and names a sequence, frame and box, not only "no valid pair".
#[test]
fn boxes_outside_their_frames_are_named_when_no_pair_can_be_cut() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("got");
    common::synth("got10k", &root, 1, 30, false, 6);
    let seq = std::fs::read_dir(root.join("train"))
        .unwrap()
        .flatten()
        .find(|e| e.path().is_dir())
        .unwrap()
        .path();
    let rows: Vec<String> = (0..30)
        .map(|_| "1000000,1000000,50,50".to_string())
        .collect();
    std::fs::write(seq.join("groundtruth.txt"), rows.join("\n")).unwrap();
    let ds = dataset_from_spec("got10k", &root, None).unwrap();
    let sampler = PairSampler::new(vec![(ds, 1.0)], small_cfg(), 3).unwrap();
    let msg = sampler.sample(0, 0).unwrap_err().to_string();
    let name = seq.file_name().unwrap().to_string_lossy().into_owned();
    assert!(
        msg.contains("crops held no image around the box")
            && msg.contains(&format!("got10k sequence {name} frame"))
            && msg.contains("[1000000.0, 1000000.0, 50.0, 50.0]"),
        "{msg}"
    );
    assert!(!msg.contains("unreadable"), "{msg}");
}
