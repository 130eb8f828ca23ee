//! Layout discovery, frame order, UAV123 frame ranges and attribute files.

mod common;

use common::*;
use dcpt_eval::benchmarks::{list_frames, parse_uav123_config};
use dcpt_eval::{Benchmark, BenchmarkKind};

#[test]
fn frames_sort_numerically() {
    let dir = tempdir();
    for name in ["10.jpg", "2.jpg", "1.jpg", "notes.txt", "3.png"] {
        std::fs::write(dir.path().join(name), b"x").unwrap();
    }
    let names: Vec<String> = list_frames(dir.path())
        .unwrap()
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["1.jpg", "2.jpg", "3.png", "10.jpg"]);
}

#[test]
fn nat2021_release_folder_below_root_is_found() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root.join("NAT2021/test"), 2, 3);
    let bench = Benchmark::open(BenchmarkKind::Nat2021, &root, true).expect("open");
    assert_eq!(bench.base, root.join("NAT2021/test"));
    assert_eq!(bench.sequences.len(), 2);
    assert_eq!(
        bench.sequences[0].frames_dir.as_deref(),
        Some(root.join("NAT2021/test/data_seq/seq01").as_path())
    );
}

#[test]
fn uavdark135_as_released_reads_the_revised_annotations() {
    let dir = tempdir();
    let root = path_of(&dir);
    // `UAVDark135_TSP_out/{Sequences, anno, anno_revise}`, as the release unpacks.
    let base = root.join("UAVDark135_TSP_out");
    write_benchmark(&base, 2, 3);
    std::fs::rename(base.join("data_seq"), base.join("Sequences")).unwrap();
    std::fs::create_dir_all(base.join("anno_revise")).unwrap();
    let revised = "9,9,20,20\n9,9,20,20\n9,9,20,20\n";
    for seq in ["seq01", "seq02"] {
        std::fs::write(base.join("anno_revise").join(format!("{seq}.txt")), revised).unwrap();
    }
    for need_frames in [true, false] {
        let bench = Benchmark::open(BenchmarkKind::UavDark135, &root, need_frames).expect("open");
        assert_eq!(bench.base, base);
        assert_eq!(bench.anno_dir, base.join("anno_revise"), "{need_frames}");
        let seq = &bench.sequences[0];
        assert_eq!(bench.annotation(seq).unwrap()[0], [9.0, 9.0, 20.0, 20.0]);
        if need_frames {
            assert_eq!(
                seq.frames_dir.as_deref(),
                Some(base.join("Sequences/seq01").as_path())
            );
        }
    }
    // Other benchmarks keep `anno/` first (DarkTrack2021's evaluation reads it).
    std::fs::rename(&base, root.join("DarkTrack2021")).unwrap();
    std::fs::rename(
        root.join("DarkTrack2021/Sequences"),
        root.join("DarkTrack2021/data_seq"),
    )
    .unwrap();
    let bench = Benchmark::open(BenchmarkKind::DarkTrack2021, &root, true).expect("open");
    assert_eq!(bench.anno_dir, root.join("DarkTrack2021/anno"));
}

#[test]
fn nat2021_n04035_starts_at_frame_27_as_its_toolkit_says() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root, 1, 4);
    let frames = root.join("data_seq/N04035");
    std::fs::rename(root.join("data_seq/seq01"), &frames).unwrap();
    std::fs::rename(root.join("anno/seq01.txt"), root.join("anno/N04035.txt")).unwrap();
    // The release folder holds frames 1..=30; the annotation's 4 rows are frames 27..=30.
    let stored: Vec<_> = list_frames(&frames).unwrap();
    for (i, f) in stored.iter().enumerate() {
        std::fs::rename(f, frames.join(format!("{:06}.png", 27 + i))).unwrap();
    }
    for n in 1..27 {
        std::fs::copy(
            frames.join("000027.png"),
            frames.join(format!("{n:06}.png")),
        )
        .unwrap();
    }
    let bench = Benchmark::open(BenchmarkKind::Nat2021, &root, true).expect("open");
    let seq = &bench.sequences[0];
    let (tracked, note) = bench.frames_with_note(seq, 4).unwrap();
    let names: Vec<String> = tracked
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        ["000027.png", "000028.png", "000029.png", "000030.png"]
    );
    let note = note.expect("the frames before 27 are said");
    assert!(
        note.contains("first 26 frames") && note.contains("000001.png to 000026.png"),
        "{note}"
    );
    // A folder that starts at the annotation's first frame is read as it is.
    for n in 1..27 {
        std::fs::remove_file(frames.join(format!("{n:06}.png"))).unwrap();
    }
    let (tracked, note) = bench.frames_with_note(seq, 4).unwrap();
    assert_eq!(tracked.len(), 4);
    assert!(note.is_none(), "{note:?}");
}

#[test]
fn nat2021l_is_found_below_the_nat2021_folder() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root.join("NAT2021/test_L"), 1, 3);
    let bench = Benchmark::open(BenchmarkKind::Nat2021L, &root, true).expect("open");
    assert_eq!(bench.base, root.join("NAT2021/test_L"));
}

#[test]
fn the_otb100_release_layout_is_refused_saying_why() {
    let dir = tempdir();
    let root = path_of(&dir);
    std::fs::create_dir_all(root.join("David/img")).unwrap();
    std::fs::write(root.join("David/groundtruth_rect.txt"), "1,2,3,4\n").unwrap();
    let msg = Benchmark::open(BenchmarkKind::Otb, &root, true)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("OTB100 release")
            && msg.contains("start frames")
            && msg.contains("anno/<seq>.txt"),
        "{msg}"
    );
}

#[test]
fn otb_layout_with_img_folders() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root, 1, 3);
    std::fs::create_dir_all(root.join("Car")).unwrap();
    std::fs::rename(root.join("data_seq/seq01"), root.join("Car/img")).unwrap();
    std::fs::remove_dir_all(root.join("data_seq")).unwrap();
    std::fs::rename(root.join("anno/seq01.txt"), root.join("anno/Car.txt")).unwrap();
    let bench = Benchmark::open(BenchmarkKind::Otb, &root, true).expect("open");
    let seq = &bench.sequences[0];
    assert_eq!(seq.name, "Car");
    assert_eq!(bench.frames(seq, 3).unwrap().len(), 3);
}

#[test]
fn uav123_ranges_come_from_its_own_list_not_uav20l() {
    // The toolkit's file declares UAV20L's full-length sequences before UAV123's, over the same folders.
    let text = "function seqs=configSeqs\n\n\
                seqUAV20L = {struct('name','bike1','path','D:\\data_seq\\UAV123\\bike1\\','startFrame',2,'endFrame',9,'nz',6,'ext','jpg'),...\n\
                struct('name','car1','path','D:\\data_seq\\UAV123\\car1\\','startFrame',1,'endFrame',9,'nz',6,'ext','jpg')};\n\n\
                seqUAV123={struct('name','bike1','path','D:\\data_seq\\UAV123\\bike1\\','startFrame',1,'endFrame',8,'nz',6,'ext','jpg'),...\n\
                struct('name','car1_1','path','D:\\data_seq\\UAV123\\car1\\','startFrame',1,'endFrame',4,'nz',6,'ext','jpg')};\n\n\
                seqs = seqUAV123;\n";
    let ranges = parse_uav123_config(text, std::path::Path::new("configSeqs.m")).expect("parse");
    assert_eq!(ranges.len(), 2, "{ranges:?}");
    assert_eq!(ranges["bike1"], ("bike1".to_string(), 1, 8));
    assert_eq!(ranges["car1_1"], ("car1".to_string(), 1, 4));
}

#[test]
fn uav123_ranges_split_a_shared_folder() {
    let text = "seqs={struct('name','bird1_1','path',[seqUAV123 'bird1\\'],'startFrame',2,'endFrame',3,'nz',6,'ext','jpg','init_rect',[0,0,0,0]),...\n\
                struct('name','car1','path','data_seq/UAV123/car1/','startFrame',1,'endFrame',2,'nz',6,'ext','jpg'),...\n";
    let ranges = parse_uav123_config(text, std::path::Path::new("configSeqs.m")).expect("parse");
    assert_eq!(ranges["bird1_1"], ("bird1".to_string(), 2, 3));
    assert_eq!(ranges["car1"], ("car1".to_string(), 1, 2));

    let dir = tempdir();
    let root = path_of(&dir);
    let frames = root.join("data_seq/UAV123/bird1");
    std::fs::create_dir_all(&frames).unwrap();
    let gt = moving_box(0, 4);
    for (t, b) in gt.iter().enumerate() {
        draw_frame(b)
            .save(frames.join(format!("{:06}.png", t + 1)))
            .unwrap();
    }
    write_boxes(&root.join("anno/UAV123/bird1_1.txt"), &gt[1..3]);
    std::fs::write(root.join("configSeqs.m"), text).unwrap();
    let bench = Benchmark::open(BenchmarkKind::Uav123, &root, true).expect("open");
    let seq = &bench.sequences[0];
    let f = bench.frames(seq, 2).expect("frames");
    let names: Vec<_> = f
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["000002.png", "000003.png"]);
}

#[test]
fn attribute_files_are_read_with_names() {
    let dir = tempdir();
    let root = path_of(&dir);
    write_benchmark(&root, 2, 2);
    std::fs::create_dir_all(root.join("att")).unwrap();
    std::fs::write(
        root.join("att/names.txt"),
        "Illumination Variation\nLow Ambient Intensity\n",
    )
    .unwrap();
    std::fs::write(root.join("att/seq01.txt"), "1,0\n").unwrap();
    std::fs::write(root.join("att/seq02.txt"), "1,1\n").unwrap();
    let bench = Benchmark::open(BenchmarkKind::Nat2021, &root, false).expect("open");
    let attrs = bench.attributes.as_ref().expect("attributes");
    assert_eq!(
        attrs.names,
        ["Illumination Variation", "Low Ambient Intensity"]
    );
    assert_eq!(attrs.flags["seq01"], [true, false]);
    assert!(attrs.problems.is_empty(), "{:?}", attrs.problems);

    // A flag that is not 0/1 leaves its file out, and names that do not fit the flags are numbered: both said.
    std::fs::write(root.join("att/seq02.txt"), "1,2\n").unwrap();
    std::fs::write(root.join("att/names.txt"), "A\nB\nC\n").unwrap();
    let bench = Benchmark::open(BenchmarkKind::Nat2021, &root, false).expect("open");
    let attrs = bench.attributes.as_ref().expect("attributes");
    assert!(!attrs.flags.contains_key("seq02"));
    assert_eq!(attrs.names, ["attribute 1", "attribute 2"]);
    assert_eq!(attrs.problems.len(), 2, "{:?}", attrs.problems);
    assert!(
        attrs.problems[0].contains("seq02.txt: \"2\" is not a 0/1 flag")
            && attrs.problems[1].contains("names 3 attributes but the flag files hold 2"),
        "{:?}",
        attrs.problems
    );
}

#[cfg(unix)]
#[test]
fn a_result_folder_named_in_non_utf8_is_named_not_dropped() {
    use std::ffi::OsStr;
    use std::os::unix::ffi::OsStrExt;
    let dir = tempdir();
    let results = path_of(&dir);
    for name in [OsStr::new("alpha"), OsStr::from_bytes(b"be\xfft")] {
        std::fs::create_dir_all(results.join(name)).unwrap();
        std::fs::write(results.join(name).join("seq01.txt"), "1,1,1,1\n").unwrap();
    }
    let msg = dcpt_eval::discover_trackers(&results)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("not UTF-8") && msg.contains("be\u{FFFD}t"),
        "{msg}"
    );
    std::fs::remove_dir_all(results.join(OsStr::from_bytes(b"be\xfft"))).unwrap();
    assert_eq!(dcpt_eval::discover_trackers(&results).unwrap(), ["alpha"]);
}
