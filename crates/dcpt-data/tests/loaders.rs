//! Every loader on generated data in its real format, including awkward rows.

mod common;

use std::fs;

use dcpt_data::datasets::{load_bdd100k_night, load_got10k, load_lasot, load_otb_benchmark};
use dcpt_data::{dataset_from_spec, dataset_stats, DataError, SequenceDataset};

#[test]
fn got10k_reads_labels_and_counts_awkward_rows() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("got");
    common::synth("got10k", &root, 4, 40, false, 3);
    let ds = load_got10k(&root, None).unwrap();
    assert_eq!(ds.sequences.len(), 4);
    assert!(ds.report.skips.is_empty(), "{:?}", ds.report.skips);
    // Visibility equals "not absent and cover > 0" from the label files.
    let seq_dir = root.join("train/GOT-10k_Train_000001");
    let absence = fs::read_to_string(seq_dir.join("absence.label")).unwrap();
    let cover = fs::read_to_string(seq_dir.join("cover.label")).unwrap();
    let expect: Vec<bool> = absence
        .lines()
        .zip(cover.lines())
        .map(|(a, c)| a.trim() == "0" && c.trim() != "0")
        .collect();
    assert_eq!(ds.sequences[0].visible, expect);
    assert_eq!(ds.sequences[0].num_frames(), 40);

    // Awkward rows in sequence 2: malformed line, negative box, missing frame.
    let s2 = root.join("train/GOT-10k_Train_000002");
    let gt = fs::read_to_string(s2.join("groundtruth.txt")).unwrap();
    let mut lines: Vec<String> = gt.lines().map(str::to_string).collect();
    lines[4] = "12,13,not-a-number,4".into();
    lines[5] = "10,10,-5,20".into();
    lines[6] = "NaN,NaN,NaN,NaN".into();
    fs::write(s2.join("groundtruth.txt"), lines.join("\n")).unwrap();
    fs::remove_file(s2.join("00000010.jpg")).unwrap();
    let ds = load_got10k(&root, None).unwrap();
    let r = &ds.report;
    assert_eq!(r.skips.get("malformed box row"), Some(&1), "{:?}", r.skips);
    assert_eq!(
        r.skips.get("NaN or negative box"),
        Some(&2),
        "a NaN row counts like a negative width"
    );
    assert!(
        r.examples.iter().any(|e| e.contains("groundtruth.txt:5")),
        "{:?}",
        r.examples
    );
    let seq = &ds.sequences[1];
    assert!(!seq.visible[4] && !seq.visible[5] && !seq.visible[6] && !seq.visible[9]);
    let missing = r.skips.get("missing frame").copied().unwrap_or(0);
    assert_eq!(missing, usize::from(expect_visible_raw(&s2, 9)));

    // A split naming a missing sequence is a counted skip; a malformed split line is an error with its line.
    let split = dir.path().join("split.txt");
    fs::write(&split, "0\n2\n99\n").unwrap();
    let ds = load_got10k(&root, Some(split.to_str().unwrap())).unwrap();
    assert_eq!(ds.sequences.len(), 2);
    assert_eq!(
        ds.report.skips.get("split names a missing sequence"),
        Some(&1)
    );
    fs::write(&split, "0\nfour\n").unwrap();
    match load_got10k(&root, Some(split.to_str().unwrap())) {
        Err(DataError::Parse { line, .. }) => assert_eq!(line, 2),
        other => panic!(
            "expected a parse error, got {:?}",
            other.map(|d| d.sequences.len())
        ),
    }
    // Official split shipped in the crate: indices beyond 4 sequences are all counted.
    let ds = load_got10k(&root, Some("vottrain")).unwrap();
    let listed = include_str!("../data_specs/got10k_vot_train_split.txt")
        .lines()
        .count();
    let found = ds.sequences.len()
        + ds.report
            .skips
            .get("sequence without visible frames")
            .unwrap_or(&0);
    assert_eq!(
        found + ds.report.skips["split names a missing sequence"],
        listed
    );
    assert!(load_got10k(&root, Some("nonsense")).is_err());
}

/// A label value outside GOT-10k's range (absence 0/1, cover 0–8) skips its sequence with the file named,
/// instead of reading as "absent" or "visible".
#[test]
fn got10k_label_values_out_of_range_skip_the_sequence() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("got10k");
    common::synth("got10k", &root, 2, 30, false, 4);
    let seq = root.join("train/GOT-10k_Train_000001");
    let absence = fs::read_to_string(seq.join("absence.label")).unwrap();
    let mut rows: Vec<&str> = absence.lines().collect();
    rows[2] = "2";
    fs::write(seq.join("absence.label"), rows.join("\n") + "\n").unwrap();
    let ds = load_got10k(&root, None).unwrap();
    assert_eq!(ds.sequences.len(), 1);
    assert!(
        ds.report
            .examples
            .iter()
            .any(|e| e.contains("absence.label")
                && e.contains("label 3 is 2, but these labels run from 0 to 1")),
        "{:?}",
        ds.report.examples
    );
}

/// Whether frame `i` of a GOT-10k folder is marked visible by its labels (before the frame went missing).
fn expect_visible_raw(dir: &std::path::Path, i: usize) -> bool {
    let a = fs::read_to_string(dir.join("absence.label")).unwrap();
    let c = fs::read_to_string(dir.join("cover.label")).unwrap();
    a.lines().nth(i).unwrap().trim() == "0" && c.lines().nth(i).unwrap().trim() != "0"
}

#[test]
fn lasot_uses_occlusion_files_and_train_split() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("lasot");
    common::synth("lasot", &root, 3, 40, true, 5);
    let all = load_lasot(&root, None).unwrap();
    let train = load_lasot(&root, Some("train")).unwrap();
    assert_eq!(all.sequences.len(), 3);
    assert_eq!(train.sequences.len(), 3);
    assert_eq!(
        train.report.skips["split names a missing sequence"],
        1120 - 3
    );
    for seq in &all.sequences {
        let class = seq.name.rsplit_once('-').unwrap().0;
        let occ = fs::read_to_string(root.join(class).join(&seq.name).join("full_occlusion.txt"))
            .unwrap();
        let flags: Vec<bool> = occ.trim().split(',').map(|f| f == "0").collect();
        assert_eq!(seq.visible, flags);
    }
    // An occlusion file of the wrong length makes the sequence unreadable (counted, named).
    let first = &all.sequences[0].name;
    let class = first.rsplit_once('-').unwrap().0;
    fs::write(
        root.join(class).join(first).join("full_occlusion.txt"),
        "0,0,1",
    )
    .unwrap();
    let ds = load_lasot(&root, None).unwrap();
    assert_eq!(ds.sequences.len(), 2);
    assert!(
        ds.report
            .examples
            .iter()
            .any(|e| e.contains("full_occlusion.txt")),
        "{:?}",
        ds.report.examples
    );
}

#[test]
fn bdd100k_keeps_night_boxes_over_50px() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("bdd");
    // BDD's 50 px rule needs full-size frames.
    let mut cfg = dcpt_data::synth::SynthConfig::new("bdd100k-night", &root);
    cfg.sequences = 3;
    cfg.frames = 30;
    cfg.seed = 2;
    dcpt_data::synth::write_dataset(&cfg).unwrap();
    let ds = load_bdd100k_night(&root, None).unwrap();
    let labels: serde_json::Value = serde_json::from_str(
        &fs::read_to_string(root.join("labels/bdd100k_labels_images_train.json")).unwrap(),
    )
    .unwrap();
    let mut expect = 0;
    for img in labels.as_array().unwrap() {
        if img["attributes"]["timeofday"] != "night" {
            continue;
        }
        for l in img["labels"].as_array().unwrap() {
            if let Some(b) = l.get("box2d") {
                let w = b["x2"].as_f64().unwrap() - b["x1"].as_f64().unwrap();
                let h = b["y2"].as_f64().unwrap() - b["y1"].as_f64().unwrap();
                if w > 50.0 && h > 50.0 {
                    expect += 1;
                }
            }
        }
    }
    assert!(expect > 0);
    assert_eq!(ds.sequences.len(), expect);
    assert!(!ds.is_video());
    for s in &ds.sequences {
        assert!(s.boxes[0][2] > 50.0 && s.boxes[0][3] > 50.0);
    }
    // The 2020 labels (`labels/det_20/det_train.json`, the same list) give the same samples.
    let det_20 = dir.path().join("bdd_det_20");
    fs::create_dir_all(det_20.join("labels/det_20")).unwrap();
    fs::create_dir_all(det_20.join("images")).unwrap();
    fs::rename(root.join("images/100k"), det_20.join("images/100k")).unwrap();
    fs::copy(
        root.join("labels/bdd100k_labels_images_train.json"),
        det_20.join("labels/det_20/det_train.json"),
    )
    .unwrap();
    let ds_20 = load_bdd100k_night(&det_20, None).unwrap();
    assert_eq!(ds_20.sequences.len(), expect);
    fs::rename(det_20.join("images/100k"), root.join("images/100k")).unwrap();
    // The authors' layout gives the same samples from a pre-filtered file.
    let alt = dir.path().join("bdd_authors");
    fs::create_dir_all(alt.join("annotations")).unwrap();
    fs::rename(root.join("images/100k/train"), alt.join("images")).unwrap();
    let night: Vec<&serde_json::Value> = labels
        .as_array()
        .unwrap()
        .iter()
        .filter(|i| i["attributes"]["timeofday"] == "night")
        .collect();
    fs::write(
        alt.join("annotations/bdd100k_night.json"),
        serde_json::to_string(&night).unwrap(),
    )
    .unwrap();
    let ds2 = load_bdd100k_night(&alt, None).unwrap();
    assert_eq!(ds2.sequences.len(), expect);
    // Images without a box (`labels` null, or lanes only) are counted, not dropped silently.
    let mut with_empty: Vec<serde_json::Value> = night.iter().map(|v| (*v).clone()).collect();
    let mut no_labels = with_empty[0].clone();
    no_labels["labels"] = serde_json::Value::Null;
    let mut lanes = with_empty[0].clone();
    lanes["labels"] = serde_json::json!([{"category": "lane", "poly2d": []}]);
    with_empty.extend([no_labels, lanes]);
    fs::write(
        alt.join("annotations/bdd100k_night.json"),
        serde_json::to_string(&with_empty).unwrap(),
    )
    .unwrap();
    let ds3 = load_bdd100k_night(&alt, None).unwrap();
    assert_eq!(ds3.sequences.len(), expect);
    assert_eq!(ds3.report.skips["night image without box labels"], 2);
    // Broken JSON is an error naming the file and line.
    fs::write(
        alt.join("annotations/bdd100k_night.json"),
        "[\n{\"name\": 3}\n]",
    )
    .unwrap();
    let err = load_bdd100k_night(&alt, None).unwrap_err().to_string();
    assert!(err.contains("bdd100k_night.json:2"), "{err}");
    // Neither layout: the error says what it looked for.
    let err = load_bdd100k_night(dir.path(), None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("official layout") && err.contains("authors' layout"),
        "{err}"
    );
}

#[test]
fn uavdark135_layout_nan_rows_are_invisible() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("uavdark");
    common::synth("uavdark135", &root, 2, 40, true, 9);
    let ds = load_otb_benchmark(&root, dcpt_data::benchmarks::BenchmarkKind::UavDark135).unwrap();
    assert_eq!(ds.sequences.len(), 2);
    for s in &ds.sequences {
        let anno = fs::read_to_string(root.join("anno").join(format!("{}.txt", s.name))).unwrap();
        let vis: Vec<bool> = anno.lines().map(|l| !l.contains("NaN")).collect();
        assert_eq!(s.visible, vis);
        assert_eq!(s.frames.len(), 40);
    }
    let stats = dataset_stats(&ds);
    assert_eq!(stats.frames, 80);
}

#[test]
fn factory_knows_formats_and_rejects_unknown() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("got");
    common::synth("got10k", &root, 2, 30, false, 1);
    let ds = dataset_from_spec("got10k", &root, None).unwrap();
    assert_eq!(ds.num_sequences(), 2);
    let img = ds.load_frame(0, 0).unwrap();
    assert_eq!(img.dimensions(), (160, 120));
    assert!(dataset_from_spec("imagenet", &root, None).is_err());
    assert!(dataset_from_spec("lasot", &dir.path().join("absent"), None).is_err());
}

#[test]
fn coco_trackingnet_exdark_shift_read_their_formats() {
    let dir = tempfile::tempdir().unwrap();
    let base = dir.path();
    let img = image::RgbImage::from_pixel(64, 48, image::Rgb([90, 120, 30]));
    // COCO: one good box, one crowd box, one negative box, one pointing at a missing image id.
    fs::create_dir_all(base.join("coco/annotations")).unwrap();
    fs::create_dir_all(base.join("coco/train2017")).unwrap();
    img.save(base.join("coco/train2017/000001.jpg")).unwrap();
    fs::write(
        base.join("coco/annotations/instances_train2017.json"),
        r#"{"images":[{"id":1,"file_name":"000001.jpg"}],"annotations":[
            {"id":10,"image_id":1,"bbox":[1,2,20,10],"iscrowd":0,"segmentation":[[1,2,3]]},
            {"id":11,"image_id":1,"bbox":[1,2,20,10],"iscrowd":1},
            {"id":12,"image_id":1,"bbox":[1,2,-3,10],"iscrowd":0},
            {"id":13,"image_id":7,"bbox":[1,2,3,10],"iscrowd":0},
            {"id":918,"image_id":1,"bbox":[29.65,38.33,1.03,0.0],"iscrowd":0}]}"#,
    )
    .unwrap();
    let coco = dataset_from_spec("coco", &base.join("coco"), None).unwrap();
    assert_eq!(coco.num_sequences(), 1);
    assert_eq!(coco.sequence(0).boxes[0], [1.0, 2.0, 20.0, 10.0]);
    assert_eq!(coco.report().total_skipped(), 3);
    // A zero-height box is in the release itself (train2017's annotation 918): left out, no damage.
    assert_eq!(coco.report().skips["box of zero width or height"], 1);
    assert_eq!(coco.report().problems(), 2);

    // TrackingNet: frames 0.jpg.. and an anno with one malformed row.
    let tn = base.join("tn/TRAIN_0");
    fs::create_dir_all(tn.join("anno")).unwrap();
    fs::create_dir_all(tn.join("frames/seqA")).unwrap();
    let mut rows = Vec::new();
    for i in 0..25 {
        img.save(tn.join(format!("frames/seqA/{i}.jpg"))).unwrap();
        rows.push(if i == 3 {
            "1,2,3".to_string()
        } else {
            format!("{i},4,10,12")
        });
    }
    fs::write(tn.join("anno/seqA.txt"), rows.join("\n")).unwrap();
    let t = dataset_from_spec("trackingnet", &base.join("tn"), None).unwrap();
    assert_eq!(t.sequence(0).num_frames(), 25);
    assert_eq!(t.sequence(0).num_visible(), 24);
    assert_eq!(t.report().skips["malformed box row"], 1);
    assert!(t.load_frame(0, 24).is_ok());

    // ExDark: bbGt annotation next to the image folder; like the authors' loader, only boxes over 50 px on both
    // sides are used (a rule, not damage).
    let large = image::RgbImage::from_pixel(200, 150, image::Rgb([90, 120, 30]));
    fs::create_dir_all(base.join("exdark/ExDark/Car")).unwrap();
    fs::create_dir_all(base.join("exdark/ExDark_Annno/Car")).unwrap();
    large
        .save(base.join("exdark/ExDark/Car/2015_0001.jpg"))
        .unwrap();
    fs::write(
        base.join("exdark/ExDark_Annno/Car/2015_0001.jpg.txt"),
        "% bbGt version=3\nCar 5 6 60 51 0 0 0 0 0 0 0\nCar 5 x 30 20 0 0 0 0 0 0 0\nCar 5 6 30 70 0 0 0 0 0 0 0\n",
    )
    .unwrap();
    let ex = dataset_from_spec("exdark", &base.join("exdark"), None).unwrap();
    assert_eq!(ex.num_sequences(), 1);
    assert_eq!(ex.sequence(0).boxes[0], [5.0, 6.0, 60.0, 51.0]);
    assert!(ex.report().examples[0].contains("2015_0001.jpg.txt:3"));
    assert_eq!(ex.report().skips["box 50 px or less on a side"], 1);
    assert_eq!(ex.report().problems(), 1);

    // SHIFT: Scalabel det_2d.json, night frames only.
    fs::create_dir_all(base.join("shift/img/0001-abc")).unwrap();
    large
        .save(base.join("shift/img/0001-abc/00000000_img_front.jpg"))
        .unwrap();
    img.save(base.join("shift/img/0001-abc/00000010_img_front.jpg"))
        .unwrap();
    fs::write(
        base.join("shift/det_2d.json"),
        r#"{"frames":[
          {"name":"00000000_img_front.jpg","videoName":"0001-abc","attributes":{"timeofday_coarse":"night"},
           "labels":[{"id":"1","category":"car","box2d":{"x1":1,"y1":2,"x2":81,"y2":62}},
                     {"id":"2","category":"truck","box2d":{"x1":10,"y1":20,"x2":45,"y2":34}}]},
          {"name":"00000010_img_front.jpg","videoName":"0001-abc","attributes":{"timeofday_coarse":"daytime"},
           "labels":[{"id":"1","category":"car","box2d":{"x1":1,"y1":2,"x2":21,"y2":12}}]}],
          "config":{}}"#,
    )
    .unwrap();
    let sh = dataset_from_spec("shift-night", &base.join("shift"), None).unwrap();
    assert_eq!(sh.num_sequences(), 1);
    assert_eq!(sh.sequence(0).boxes[0], [1.0, 2.0, 80.0, 60.0]);
    // The daytime frame and the 35×14 truck are counted as left out by the format's rules, not as damage.
    let not_night = "not tagged night (this loader keeps night images only)";
    assert_eq!(sh.report().skips[not_night], 1);
    assert_eq!(sh.report().skips["box 50 px or less on a side"], 1);
    assert!(dcpt_data::datasets::BY_DESIGN_SKIPS.contains(&not_night));
    assert_eq!(sh.report().problems(), 0);
}

/// A generated UAVDark135 benchmark with `seqs` sequences of `frames` frames (`synth001`, ...).
fn uavdark(dir: &std::path::Path, seqs: usize, frames: usize) -> std::path::PathBuf {
    let root = dir.join("uavdark");
    common::synth("uavdark135", &root, seqs, frames, true, 3);
    root
}

fn file_names(paths: &[std::path::PathBuf]) -> Vec<String> {
    paths
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect()
}

#[test]
fn unpadded_frame_names_are_in_frame_order_in_folders_and_benchmarks() {
    use dcpt_data::benchmarks::{list_frames, Benchmark, BenchmarkKind};
    let dir = tempfile::tempdir().unwrap();
    let root = uavdark(dir.path(), 1, 12);
    // What `ffmpeg -i v.mp4 frame_%d.jpg` writes: frame_1 … frame_12, unpadded.
    let seq = root.join("data_seq/synth001");
    for t in 1..=12 {
        fs::rename(
            seq.join(format!("{t:05}.jpg")),
            seq.join(format!("frame_{t}.jpg")),
        )
        .unwrap();
    }
    let want: Vec<String> = (1..=12).map(|t| format!("frame_{t}.jpg")).collect();
    assert_eq!(file_names(&list_frames(&seq).unwrap()), want);

    let bench = Benchmark::open(BenchmarkKind::UavDark135, &root, true).unwrap();
    assert_eq!(
        file_names(&bench.frames(&bench.sequences[0], 12).unwrap()),
        want
    );
    let ds = load_otb_benchmark(&root, BenchmarkKind::UavDark135).unwrap();
    let listed: Vec<_> = (0..12).map(|i| ds.frame_path(0, i)).collect();
    assert_eq!(file_names(&listed), want);

    // `img1 … img20`.
    let imgs = dir.path().join("imgs");
    fs::create_dir_all(&imgs).unwrap();
    for t in (1..=20).rev() {
        fs::write(imgs.join(format!("img{t}.png")), b"x").unwrap();
    }
    let want: Vec<String> = (1..=20).map(|t| format!("img{t}.png")).collect();
    assert_eq!(file_names(&list_frames(&imgs).unwrap()), want);
}

#[test]
fn zero_padded_frame_names_keep_their_order() {
    use dcpt_data::benchmarks::list_frames;
    let dir = tempfile::tempdir().unwrap();
    let widths: [fn(u32) -> String; 3] = [
        |t| format!("{t:05}.jpg"),
        |t| format!("{t:08}.png"),
        |t| format!("img{t:04}.jpg"),
    ];
    for (k, name) in widths.into_iter().enumerate() {
        let folder = dir.path().join(k.to_string());
        fs::create_dir_all(&folder).unwrap();
        let mut names: Vec<String> = (1..=150).map(name).collect();
        for n in &names {
            fs::write(folder.join(n), b"x").unwrap();
        }
        names.sort();
        assert_eq!(file_names(&list_frames(&folder).unwrap()), names);
    }
}

#[test]
fn hidden_files_are_not_frames() {
    use dcpt_data::benchmarks::list_frames;
    let dir = tempfile::tempdir().unwrap();
    // What macOS leaves beside every file it copies to an exFAT or network drive, and other hidden files.
    for name in [
        "00001.jpg",
        "00002.jpg",
        "._00001.jpg",
        "._00002.jpg",
        ".hidden.png",
        ".jpg",
    ] {
        fs::write(dir.path().join(name), b"x").unwrap();
    }
    assert_eq!(
        file_names(&list_frames(dir.path()).unwrap()),
        ["00001.jpg", "00002.jpg"]
    );
}

#[test]
fn a_benchmark_sequence_of_mixed_frame_sizes_is_refused_and_counted() {
    use dcpt_data::benchmarks::{Benchmark, BenchmarkKind};
    let dir = tempfile::tempdir().unwrap();
    let root = uavdark(dir.path(), 2, 10);
    let odd = root.join("data_seq/synth002/00007.jpg");
    let img = image::RgbImage::from_pixel(120, 160, image::Rgb([20, 20, 20]));
    img.save_with_format(&odd, image::ImageFormat::Jpeg)
        .unwrap();

    let bench = Benchmark::open(BenchmarkKind::UavDark135, &root, true).unwrap();
    let err = bench.frames(&bench.sequences[1], 10).unwrap_err();
    assert!(matches!(err, DataError::MixedFrameSizes { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("00007.jpg") && msg.contains("120x160") && msg.contains("00001.jpg"),
        "{msg}"
    );
    assert!(bench.frames(&bench.sequences[0], 10).is_ok());

    let ds = load_otb_benchmark(&root, BenchmarkKind::UavDark135).unwrap();
    assert_eq!(ds.sequences.len(), 1);
    assert_eq!(ds.report.skips["sequence with frames of mixed sizes"], 1);
    assert_eq!(ds.report.problems(), 1);
}

#[cfg(unix)]
#[test]
fn sequences_named_in_non_utf8_are_counted_not_dropped() {
    use dcpt_data::benchmarks::{Benchmark, BenchmarkKind};
    use std::ffi::OsStr;
    use std::os::unix::ffi::OsStrExt;
    let dir = tempfile::tempdir().unwrap();
    let root = uavdark(dir.path(), 3, 6);
    let bad = OsStr::from_bytes(b"synth\xff02");
    fs::rename(
        root.join("data_seq/synth002"),
        root.join("data_seq").join(bad),
    )
    .unwrap();
    let mut anno = bad.to_os_string();
    anno.push(".txt");
    fs::rename(
        root.join("anno/synth002.txt"),
        root.join("anno").join(&anno),
    )
    .unwrap();
    // A frame file whose name is not UTF-8 is still a frame.
    let frame = root.join("data_seq/synth003/00006.jpg");
    let odd_frame = root
        .join("data_seq/synth003")
        .join(OsStr::from_bytes(b"00006\xfe.jpg"));
    fs::rename(&frame, &odd_frame).unwrap();

    let bench = Benchmark::open(BenchmarkKind::UavDark135, &root, true).unwrap();
    let names: Vec<&str> = bench.sequences.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["synth001", "synth003"]);
    assert_eq!(bench.not_utf8, [root.join("anno").join(&anno)]);
    assert!(bench.unannotated.is_empty());
    let frames = bench.frames(&bench.sequences[1], 6).unwrap();
    assert_eq!(frames[5], odd_frame);

    let ds = load_otb_benchmark(&root, BenchmarkKind::UavDark135).unwrap();
    assert_eq!(ds.sequences.len(), 2);
    assert_eq!(ds.report.skips[dcpt_data::datasets::NOT_UTF8], 1);
    assert_eq!(ds.report.problems(), 1);
    assert!(ds.load_frame(1, 5).is_ok());

    // Scoring reads annotations only: the same sequence is reported there.
    let scoring = Benchmark::open(BenchmarkKind::UavDark135, &root, false).unwrap();
    assert_eq!(scoring.sequences.len(), 2);
    assert_eq!(scoring.not_utf8.len(), 1);
}

#[cfg(unix)]
#[test]
fn training_folders_named_in_non_utf8_are_counted() {
    use std::ffi::OsStr;
    use std::os::unix::ffi::OsStrExt;
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("lasot");
    common::synth("lasot", &root, 2, 8, false, 4);
    let class = dcpt_data::listing::sub_dirs(&root).unwrap()[0].clone();
    let seq = dcpt_data::listing::sub_dirs(&class).unwrap()[0].clone();
    let mut odd = seq.file_name().unwrap().to_os_string();
    odd.push(OsStr::from_bytes(b"\xff"));
    fs::rename(&seq, class.join(&odd)).unwrap();
    let ds = load_lasot(&root, None).unwrap();
    assert_eq!(ds.report.skips[dcpt_data::datasets::NOT_UTF8], 1);
}

/// What a user's files get wrong beyond a bad row, counted with the file named instead of moving boxes or
/// stopping the load: a COCO image id listed twice, an ExDark annotation that is not UTF-8, LaSOT folders that are
/// no sequence, a GOT-10k name listed twice, and a byte-order mark before a training box file's first row.
#[test]
fn damaged_listings_are_counted_not_misread() {
    let dir = tempfile::tempdir().unwrap();
    let base = dir.path();
    let img = image::RgbImage::from_pixel(64, 48, image::Rgb([90, 120, 30]));

    // COCO: id 1 names two files; its annotation cannot say which, so both are left out; id 2 is kept.
    fs::create_dir_all(base.join("coco/annotations")).unwrap();
    fs::create_dir_all(base.join("coco/train2017")).unwrap();
    for f in ["a.jpg", "b.jpg", "c.jpg"] {
        img.save(base.join("coco/train2017").join(f)).unwrap();
    }
    fs::write(
        base.join("coco/annotations/instances_train2017.json"),
        r#"{"images":[{"id":1,"file_name":"a.jpg"},{"id":1,"file_name":"b.jpg"},{"id":2,"file_name":"c.jpg"}],
            "annotations":[{"id":10,"image_id":1,"bbox":[1,2,20,10]},{"id":11,"image_id":2,"bbox":[3,4,20,10]}]}"#,
    )
    .unwrap();
    let coco = dataset_from_spec("coco", &base.join("coco"), None).unwrap();
    assert_eq!(coco.num_sequences(), 1);
    assert_eq!(coco.sequence(0).boxes[0], [3.0, 4.0, 20.0, 10.0]);
    let r = coco.report();
    assert_eq!(
        r.skips["image id listed twice (its images and annotations left out)"],
        1
    );
    assert_eq!(r.skips["annotation of an image id listed twice"], 1);
    assert!(
        r.examples
            .iter()
            .any(|e| e.contains("image id 1 is") && e.contains("a.jpg") && e.contains("b.jpg")),
        "{:?}",
        r.examples
    );

    // ExDark: one annotation file not UTF-8 leaves out its image; the other loads.
    fs::create_dir_all(base.join("exdark/ExDark/Bus")).unwrap();
    fs::create_dir_all(base.join("exdark/ExDark_Annno/Bus")).unwrap();
    for f in ["c.jpg", "d.jpg"] {
        img.save(base.join("exdark/ExDark/Bus").join(f)).unwrap();
    }
    fs::write(
        base.join("exdark/ExDark_Annno/Bus/d.jpg.txt"),
        "% bbGt version=3\nBus 10 20 60 60\n",
    )
    .unwrap();
    fs::write(
        base.join("exdark/ExDark_Annno/Bus/c.jpg.txt"),
        b"% bbGt version=3\nBus 1 2 30 20 caf\xe9\n",
    )
    .unwrap();
    let ex = dataset_from_spec("exdark", &base.join("exdark"), None).unwrap();
    assert_eq!(ex.num_sequences(), 1);
    assert_eq!(ex.report().skips["unreadable annotation file"], 1);
    assert!(
        ex.report().examples[0].contains("c.jpg.txt"),
        "{:?}",
        ex.report().examples
    );

    // LaSOT: a folder not named after its class and one without groundtruth.txt are counted; a hidden one is not.
    let lasot = base.join("lasot");
    common::synth("lasot", &lasot, 2, 25, false, 6);
    let class_dir = fs::read_dir(&lasot)
        .unwrap()
        .flatten()
        .next()
        .unwrap()
        .path();
    let class = class_dir
        .file_name()
        .unwrap()
        .to_string_lossy()
        .into_owned();
    for odd in [
        "Other-99".to_string(),
        format!("{class}-98"),
        ".cache".to_string(),
    ] {
        fs::create_dir_all(class_dir.join(odd)).unwrap();
    }
    let l = load_lasot(&lasot, None).unwrap();
    assert_eq!(l.sequences.len(), 2);
    assert_eq!(l.report.skips["folder not named <class>-<n> (left out)"], 1);
    assert_eq!(l.report.skips["sequence folder without groundtruth.txt"], 1);
    assert_eq!(l.report.total_skipped(), 2, "{:?}", l.report.skips);

    // GOT-10k: a name listed twice loads once; a BOM before the first row reads as the row.
    let got = base.join("got10k");
    common::synth("got10k", &got, 2, 30, false, 4);
    let list = got.join("train/list.txt");
    let names = fs::read_to_string(&list).unwrap();
    let first = names.lines().next().unwrap().to_string();
    fs::write(&list, format!("{names}{first}\n")).unwrap();
    let gt = got.join("train").join(&first).join("groundtruth.txt");
    let rows = fs::read_to_string(&gt).unwrap();
    fs::write(&gt, format!("\u{feff}{rows}")).unwrap();
    let g = load_got10k(&got, None).unwrap();
    assert_eq!(g.sequences.len(), 2);
    assert_eq!(
        g.report.skips["sequence listed twice in list.txt (loaded once)"],
        1
    );
    assert_eq!(g.report.problems(), 1, "{:?}", g.report.skips);
    let seq = g.sequences.iter().find(|s| s.name == first).unwrap();
    let row0: Vec<f64> = rows
        .lines()
        .next()
        .unwrap()
        .split(',')
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(seq.boxes[0].to_vec(), row0);
}
