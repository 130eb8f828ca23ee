//! The committed clip (x264 defaults: High profile, B-frames, 320x180, 30 frames; see scripts/make_test_video.sh)
//! against the PNGs ffmpeg decoded from it, the MP4 writer round trip, and bad files. No ffmpeg is run.

use std::path::{Path, PathBuf};

use dcpt_video::{open_video, ColorSpace, Matrix, Mp4Writer, VideoFrames};
use image::RgbImage;

fn data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/data/video")
}

fn all_frames(v: &mut dyn VideoFrames) -> Vec<RgbImage> {
    let mut frames = Vec::new();
    while let Some(f) = v.next_frame().unwrap() {
        frames.push(f);
    }
    frames
}

fn ffmpeg_frames(dir: &str) -> Vec<RgbImage> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(data().join(dir))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    paths.sort();
    paths
        .iter()
        .map(|p| image::open(p).unwrap().to_rgb8())
        .collect()
}

/// (max, mean) absolute difference over all channels.
fn diff(a: &RgbImage, b: &RgbImage) -> (u8, f64) {
    assert_eq!(a.dimensions(), b.dimensions());
    let mut max = 0u8;
    let mut sum = 0u64;
    for (x, y) in a.as_raw().iter().zip(b.as_raw()) {
        let d = x.abs_diff(*y);
        max = max.max(d);
        sum += d as u64;
    }
    (max, sum as f64 / a.as_raw().len() as f64)
}

#[test]
fn h264_high_profile_with_b_frames_decodes_like_ffmpeg() {
    let mut video = open_video(&data().join("clip.mp4")).unwrap();
    let info = video.info().clone();
    assert_eq!((info.width, info.height), (320, 180));
    assert_eq!(info.frames, Some(30));
    assert!((info.fps.unwrap() - 25.0).abs() < 1e-6, "{:?}", info.fps);
    assert_eq!(info.color, Some(ColorSpace::default()));
    let ours = all_frames(video.as_mut());
    let theirs = ffmpeg_frames("clip_ffmpeg");
    assert_eq!(ours.len(), theirs.len());
    let mut worst = (0u8, 0.0f64);
    for (i, (a, b)) in ours.iter().zip(&theirs).enumerate() {
        let (max, mean) = diff(a, b);
        eprintln!("frame {i}: max {max} mean {mean:.4}");
        worst = (worst.0.max(max), worst.1.max(mean));
        // Display order: each frame is closer to ffmpeg's frame at the same index than to its neighbours.
        for j in [i.wrapping_sub(1), i + 1] {
            if let Some(other) = theirs.get(j) {
                assert!(
                    diff(a, other).1 > mean,
                    "frame {i} looks like ffmpeg's frame {j}"
                );
            }
        }
    }
    eprintln!("worst: max {} mean {:.4}", worst.0, worst.1);
    // The decoded YUV is ffmpeg's exactly; the RGB differs by at most 3 levels because ffmpeg's swscale
    // converts with fixed-point tables that land about one level lower (a wrong matrix or frame order would
    // differ by 7 to 100+ levels).
    assert!(
        worst.0 <= 3 && worst.1 <= 1.2,
        "max {} mean {}",
        worst.0,
        worst.1
    );
}

#[test]
fn declared_bt709_matrix_is_applied() {
    let mut video = open_video(&data().join("clip_bt709.mp4")).unwrap();
    let cs = video.info().color.unwrap();
    assert_eq!(
        cs,
        ColorSpace {
            matrix: Matrix::Bt709,
            full_range: false
        }
    );
    let ours = all_frames(video.as_mut());
    let theirs = ffmpeg_frames("clip_bt709_ffmpeg");
    assert_eq!(ours.len(), 6);
    for (a, b) in ours.iter().zip(&theirs) {
        let (max, mean) = diff(a, b);
        eprintln!("bt709: max {max} mean {mean:.4}");
        // Read as BT.601 these frames differ from ffmpeg's by up to 17 levels.
        assert!(max <= 3 && mean <= 1.2, "max {max} mean {mean}");
    }
}

#[test]
fn written_mp4_decodes_back_frame_for_frame() {
    let frames = ffmpeg_frames("clip_ffmpeg");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("out.mp4");
    let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
    let mut w = Mp4Writer::new(file, &path, 320, 180, 25.0).unwrap();
    for f in &frames {
        w.write_frame(f).unwrap();
    }
    let (file, n) = w.finish().unwrap();
    drop(file);
    assert_eq!(n, 30);
    let mut back = open_video(&path).unwrap();
    assert_eq!(back.info().frames, Some(30));
    assert!((back.info().fps.unwrap() - 25.0).abs() < 1e-3);
    let decoded = all_frames(back.as_mut());
    assert_eq!(decoded.len(), 30);
    for (a, b) in decoded.iter().zip(&frames) {
        let (_, mean) = diff(a, b);
        assert!(mean < 3.0, "re-encoded frame differs by {mean} on average");
    }
    // A frame of another size is refused.
    let file = std::io::Cursor::new(Vec::new());
    let mut w = Mp4Writer::new(file, &path, 320, 180, 25.0).unwrap();
    let err = w
        .write_frame(&RgbImage::new(64, 64))
        .unwrap_err()
        .to_string();
    assert!(err.contains("64x64"), "{err}");
    assert!(w.finish().unwrap_err().to_string().contains("no frames"));
}

#[test]
fn truncated_empty_and_foreign_files_are_clear_errors() {
    // Make the ffmpeg fallback deterministic: none.
    std::env::set_var(dcpt_video::ffmpeg::FFMPEG_ENV, "/nonexistent/ffmpeg");
    let dir = tempfile::tempdir().unwrap();
    let clip = std::fs::read(data().join("clip.mp4")).unwrap();
    for cut in [clip.len() / 2, clip.len() - 7, 20] {
        let p = dir.path().join(format!("cut{cut}.mp4"));
        std::fs::write(&p, &clip[..cut]).unwrap();
        let err = open_video(&p).err().expect("truncated file").to_string();
        assert!(
            err.contains("truncated") && err.contains(&format!("cut{cut}.mp4")),
            "{err}"
        );
    }
    let p = dir.path().join("empty.mp4");
    std::fs::write(&p, b"").unwrap();
    assert!(open_video(&p).err().unwrap().to_string().contains("empty"));
    let p = dir.path().join("notes.mp4");
    std::fs::write(&p, b"this is a text file, not a video").unwrap();
    let err = open_video(&p).err().unwrap().to_string();
    assert!(err.contains("not a video file"), "{err}");
    let p = dir.path().join("clip.mkv");
    std::fs::write(&p, [0x1a, 0x45, 0xdf, 0xa3, 0x93, 0x42, 0x82, 0x88]).unwrap();
    let err = open_video(&p).err().unwrap().to_string();
    assert!(
        err.contains("Matroska") && err.contains("install ffmpeg"),
        "{err}"
    );
    // An H.265 track in an MP4: the sample entry code tells, and the message says what to install.
    let mut hevc = clip.clone();
    let at = hevc.windows(4).position(|w| w == b"avc1").unwrap();
    // The first "avc1" is the ftyp's compatible brand; the sample entry follows the stsd header.
    let at = at
        + 4
        + hevc[at + 4..]
            .windows(4)
            .position(|w| w == b"avc1")
            .unwrap();
    hevc[at..at + 4].copy_from_slice(b"hvc1");
    let p = dir.path().join("hevc.mp4");
    std::fs::write(&p, &hevc).unwrap();
    let err = open_video(&p).err().unwrap().to_string();
    assert!(err.contains("H.265") && err.contains("ffmpeg"), "{err}");
    assert!(open_video(&dir.path().join("missing.mp4")).is_err());
    // A zero media timescale (the mp4 crate divides by it): an error, not a panic.
    let mut zero = clip.clone();
    let mdhd = zero.windows(4).position(|w| w == b"mdhd").unwrap() - 4;
    zero[mdhd + 20..mdhd + 24].copy_from_slice(&[0; 4]);
    let p = dir.path().join("zero_timescale.mp4");
    std::fs::write(&p, &zero).unwrap();
    let err = open_video(&p).err().unwrap().to_string();
    assert!(err.contains("corrupt MP4 tables"), "{err}");
}

#[test]
fn a_video_without_frames_yields_none() {
    // The clip's own track header with no samples: the muxer writes the index only.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("noframes.mp4");
    let src = open_video(&data().join("clip.mp4")).unwrap();
    drop(src);
    let file = std::fs::File::open(data().join("clip.mp4")).unwrap();
    let size = file.metadata().unwrap().len();
    let reader = mp4::Mp4Reader::read_header(std::io::BufReader::new(file), size).unwrap();
    let track = reader.tracks().values().next().unwrap();
    let config = mp4::Mp4Config {
        major_brand: "isom".parse().unwrap(),
        minor_version: 512,
        compatible_brands: vec!["isom".parse().unwrap()],
        timescale: 1000,
    };
    let out = std::fs::File::create(&path).unwrap();
    let mut w = mp4::Mp4Writer::write_start(out, &config).unwrap();
    w.add_track(&mp4::TrackConfig {
        track_type: mp4::TrackType::Video,
        timescale: 12800,
        language: "und".into(),
        media_conf: mp4::MediaConfig::AvcConfig(mp4::AvcConfig {
            width: 320,
            height: 180,
            seq_param_set: track.sequence_parameter_set().unwrap().to_vec(),
            pic_param_set: track.picture_parameter_set().unwrap().to_vec(),
        }),
    })
    .unwrap();
    w.write_end().unwrap();
    drop(w);
    let mut video = open_video(&path).unwrap();
    assert_eq!(video.info().frames, Some(0));
    assert!(video.next_frame().unwrap().is_none());
}

#[test]
fn monochrome_h264_decodes_grey_like_ffmpeg() {
    // OpenH264 leaves a 4:0:0 stream's chroma planes unset (green frames after the first); ffmpeg fills them
    // with 128, so its frames are grey.
    let mut video = open_video(&data().join("gray.mp4")).unwrap();
    let ours = all_frames(video.as_mut());
    let theirs = ffmpeg_frames("gray_ffmpeg");
    assert_eq!(ours.len(), theirs.len());
    for (i, (a, b)) in ours.iter().zip(&theirs).enumerate() {
        assert!(
            a.pixels().all(|p| p[0] == p[1] && p[1] == p[2]),
            "frame {i} is not grey"
        );
        let (max, mean) = diff(a, b);
        eprintln!("gray frame {i}: max {max} mean {mean:.4}");
        assert!(max <= 1, "frame {i}: max {max} mean {mean}");
    }
}

#[test]
fn display_matrix_turns_frames_as_ffmpeg_does() {
    for (deg, clockwise, size) in [
        (90, 270, (64, 96)),
        (180, 180, (96, 64)),
        (270, 90, (64, 96)),
    ] {
        let mut video = open_video(&data().join(format!("rot{deg}.mp4"))).unwrap();
        let info = video.info().clone();
        assert_eq!(info.rotation, clockwise, "rot{deg}");
        assert_eq!((info.width, info.height), size, "rot{deg}");
        let ours = all_frames(video.as_mut());
        let theirs = ffmpeg_frames(&format!("rot{deg}_ffmpeg"));
        for (i, theirs) in [0, 7].into_iter().zip(&theirs) {
            let (max, mean) = diff(&ours[i], theirs);
            eprintln!("rot{deg} frame {i}: max {max} mean {mean:.4}");
            // ffmpeg's swscale lands about a level lower (see the clip's test); a wrong turn is tens of levels off.
            assert!(
                max <= 3 && mean <= 1.5,
                "rot{deg} frame {i}: max {max} mean {mean}"
            );
            let opposite = image::imageops::rotate180(&ours[i]);
            assert!(
                diff(&opposite, theirs).1 > 10.0,
                "rot{deg} frame {i} is symmetric"
            );
        }
    }
}

#[test]
fn h264_openh264_cannot_decode_is_handed_on_with_what_to_do() {
    // No ffmpeg here (the same value as the other test that sets it): the message says what the stream is
    // and how to get it decoded, with no OpenH264 dump.
    std::env::set_var(dcpt_video::ffmpeg::FFMPEG_ENV, "/nonexistent/ffmpeg");
    for (file, what) in [
        ("high10.mp4", "H.264 High 10 with 10-bit samples"),
        ("yuv422.mp4", "4:2:2 chroma"),
        ("yuv444.mp4", "4:4:4 chroma"),
        ("interlaced.mp4", "interlaced"),
    ] {
        let err = open_video(&data().join(file))
            .err()
            .expect(file)
            .to_string();
        assert!(err.contains(what), "{file}: {err}");
        assert!(
            err.contains("DCPT_FFMPEG") && err.contains("-pix_fmt yuv420p"),
            "{file}: {err}"
        );
        assert!(
            !err.contains("Backtraces") && !err.contains("Native:"),
            "{file}: {err}"
        );
    }
}
