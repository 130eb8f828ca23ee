//! Evaluation benchmarks (UAVDark135, DarkTrack2021, NAT2021(-L), UAV123, OTB-style) as a [`Dataset`], for
//! `dcpt data check` and training. The layout is read by [`crate::benchmarks::Benchmark`], the reader `dcpt eval`
//! and `dcpt score` use, so all three see the same sequences, frames and boxes.

use std::path::Path;

use super::{collect_sequences, skip_not_utf8, Dataset, Frames, LoadReport, Sequence};
use crate::benchmarks::{Benchmark, BenchmarkKind, SequenceInfo};
use crate::error::Result;

pub fn load_otb_benchmark(root: &Path, kind: BenchmarkKind) -> Result<Dataset> {
    let bench = Benchmark::open(kind, root, true)?;
    let mut report = LoadReport::default();
    for name in &bench.unannotated {
        report.skip("frame folder without annotation file", || {
            format!("{name}: no {}/{name}.txt", bench.anno_dir.display())
        });
    }
    skip_not_utf8(&mut report, &bench.not_utf8);
    let results = bench
        .sequences
        .iter()
        .map(|seq| (seq.name.clone(), load_sequence(&bench, seq)))
        .collect();
    let sequences = collect_sequences(results, &mut report);
    Ok(Dataset {
        name: kind.id().to_string(),
        is_video: true,
        sequences,
        report,
    })
}

fn load_sequence(bench: &Benchmark, seq: &SequenceInfo) -> Result<(Sequence, LoadReport)> {
    let mut report = LoadReport::default();
    let mut boxes = bench.annotation(seq)?;
    let (frames, note) = match bench.frames_with_note(seq, boxes.len()) {
        Ok(found) => found,
        Err(e @ crate::error::DataError::MixedFrameSizes { .. }) => return Err(e),
        // Fewer frames than rows: keep the frames there are, and say so.
        Err(e) => {
            let frames = seq
                .frames_dir
                .as_deref()
                .map(crate::benchmarks::list_frames)
                .transpose()?
                .unwrap_or_default();
            if frames.is_empty() || seq.frame_range.is_some() {
                return Err(e);
            }
            crate::image_io::check_one_size(&frames)?;
            report.skip("annotation rows without a frame", || e.to_string());
            boxes.truncate(frames.len());
            (frames, None)
        }
    };
    if let Some(note) = note {
        report.skip("frames beyond the annotation", || note);
    }
    let visible = boxes.iter().map(crate::bbox::is_valid).collect();
    let seq = Sequence {
        name: seq.name.clone(),
        frames: Frames::Listed(frames),
        boxes,
        visible,
    };
    Ok((seq, report))
}
