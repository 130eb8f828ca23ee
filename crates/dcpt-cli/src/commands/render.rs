//! `dcpt render`: several trackers' results on one benchmark sequence, side by side with the ground truth, as an
//! MP4, a GIF or PNG frames, and optionally one still frame, so a comparison can be looked at rather than only
//! scored.

use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::Args;
use dcpt_data::image_io::write_png;
use dcpt_eval::measures::{iou, BoxXywh};
use dcpt_eval::render::{side_by_side, Panel, TRACKER_COLORS};
use dcpt_eval::results::ResultDir;
use dcpt_eval::tracker::load_frame;
use dcpt_eval::{tracker_names, Benchmark, BenchmarkKind};

use dcpt_video::{check_writable_file, RenderTarget, Renderer, RENDER_FPS};

use super::common::{refuse_output_in_benchmark, refuse_output_in_input_folder};

#[derive(Args, Debug)]
pub struct RenderArgs {
    /// Benchmark: uavdark135, darktrack2021, nat2021, nat2021l, uav123 or otb.
    #[arg(long)]
    pub bench: String,
    /// Folder the benchmark is unpacked in.
    #[arg(long)]
    pub data_root: PathBuf,
    /// Folder of tracker result folders: <results>/<tracker>/<seq>.txt.
    #[arg(long)]
    pub results: PathBuf,
    /// Trackers to draw, one panel each, left to right (comma separated, a repeat counts once; at most 6).
    #[arg(long, value_delimiter = ',', required = true)]
    pub trackers: Vec<String>,
    /// The sequence to draw (default: the one where the trackers' mean IoUs differ most; printed).
    #[arg(long)]
    pub sequence: Option<String>,
    /// OUT.mp4 (H.264), OUT.gif or a folder DIR/ of PNG frames.
    #[arg(long)]
    pub out: PathBuf,
    /// Also write one frame as a PNG at full size.
    #[arg(long)]
    pub still: Option<PathBuf>,
    /// The 0-based frame of --still (default: the annotated frame where the trackers' IoUs differ most; printed).
    #[arg(long)]
    pub still_frame: Option<usize>,
    /// Frame rate of the MP4 or GIF.
    #[arg(long, default_value_t = 10.0)]
    pub fps: f64,
}

/// Per-frame IoU of each tracker on the annotated frames (`None` where the target is not annotated).
fn frame_ious(anno: &[BoxXywh], tracks: &[Vec<BoxXywh>]) -> Vec<Option<Vec<f64>>> {
    anno.iter()
        .enumerate()
        .map(|(f, gt)| {
            dcpt_data::bbox::is_valid(gt).then(|| tracks.iter().map(|t| iou(&t[f], gt)).collect())
        })
        .collect()
}

/// Largest minus smallest of the trackers' values.
fn spread(v: &[f64]) -> f64 {
    let max = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let min = v.iter().copied().fold(f64::INFINITY, f64::min);
    max - min
}

/// Mean IoU of each tracker over the annotated frames.
fn mean_ious(ious: &[Option<Vec<f64>>], trackers: usize) -> Vec<f64> {
    let rows: Vec<&Vec<f64>> = ious.iter().flatten().collect();
    (0..trackers)
        .map(|t| rows.iter().map(|r| r[t]).sum::<f64>() / rows.len().max(1) as f64)
        .collect()
}

struct SequenceRun {
    name: String,
    anno: Vec<BoxXywh>,
    tracks: Vec<Vec<BoxXywh>>,
}

fn read_sequence(
    bench: &Benchmark,
    seq: &dcpt_eval::SequenceInfo,
    dirs: &[ResultDir],
) -> anyhow::Result<SequenceRun> {
    let anno = bench.annotation(seq)?;
    let mut tracks = Vec::with_capacity(dirs.len());
    for d in dirs {
        let boxes = d.read_boxes(&seq.name)?;
        // As `score` refuses them: a NaN box has no place to draw and no overlap to compare.
        if let Some(row) = boxes.iter().position(|b| b.iter().any(|v| v.is_nan())) {
            bail!(
                "{}:{}: the result box is NaN ({:?}); results are boxes of tracked frames",
                d.boxes_path(&seq.name).display(),
                row + 1,
                boxes[row]
            );
        }
        if boxes.len() != anno.len() {
            bail!(
                "{}: {} boxes, but the annotation {} has {} rows; track the sequence again",
                d.boxes_path(&seq.name).display(),
                boxes.len(),
                seq.anno_path.display(),
                anno.len()
            );
        }
        tracks.push(boxes);
    }
    Ok(SequenceRun {
        name: seq.name.clone(),
        anno,
        tracks,
    })
}

pub fn render(mut args: RenderArgs) -> anyhow::Result<()> {
    args.trackers = tracker_names(&args.trackers).context("--trackers")?;
    if args.trackers.len() > TRACKER_COLORS.len() {
        bail!(
            "--trackers: {} given, at most {} panels are drawn",
            args.trackers.len(),
            TRACKER_COLORS.len()
        );
    }
    let (low, high) = RENDER_FPS;
    if !(args.fps.is_finite() && (low..=high).contains(&args.fps)) {
        bail!("--fps {}: must be a number from {low} to {high}", args.fps);
    }
    let target = RenderTarget::parse(&args.out).map_err(|e| anyhow::anyhow!("--out {e}"))?;
    let kind: BenchmarkKind = args.bench.parse()?;
    let mut bench = Benchmark::open(kind, &args.data_root, true)?;
    // Before anything is written: the benchmark and the result files are inputs only.
    refuse_output_in_benchmark("--out", &args.out, &bench)?;
    if let RenderTarget::PngDir(dir) = &target {
        refuse_output_in_input_folder("--out", dir, "--results", &args.results)?;
    }
    if let Some(still) = &args.still {
        refuse_output_in_benchmark("--still", still, &bench)?;
    }
    target.check_writable()?;
    if let Some(still) = &args.still {
        if still.extension().and_then(|e| e.to_str()) != Some("png") {
            bail!("--still {}: a .png file name is expected", still.display());
        }
        check_writable_file(still)?;
    }
    if let Some(name) = &args.sequence {
        bench.select(std::slice::from_ref(name))?;
    }
    let dirs: Vec<ResultDir> = args
        .trackers
        .iter()
        .map(|n| {
            let dir = args.results.join(n);
            if dir.is_dir() {
                Ok(ResultDir::new(dir))
            } else {
                bail!("tracker {n}: no result folder {}", dir.display())
            }
        })
        .collect::<anyhow::Result<_>>()?;

    // The sequence: the one asked for, or the one where the trackers differ most.
    let mut chosen: Option<(SequenceRun, f64, Vec<f64>)> = None;
    for seq in &bench.sequences {
        let run = read_sequence(&bench, seq, &dirs)?;
        let means = mean_ious(&frame_ious(&run.anno, &run.tracks), dirs.len());
        let s = spread(&means);
        if chosen.as_ref().is_none_or(|(_, best, _)| s > *best) {
            chosen = Some((run, s, means));
        }
    }
    let Some((run, _, means)) = chosen else {
        bail!("{} has no sequences", args.data_root.display());
    };
    let seq = bench
        .sequences
        .iter()
        .find(|s| s.name == run.name)
        .expect("the chosen sequence comes from the benchmark");
    let frames = bench.frames(seq, run.anno.len())?;
    let ious = frame_ious(&run.anno, &run.tracks);
    let means_text: Vec<String> = args
        .trackers
        .iter()
        .zip(&means)
        .map(|(n, m)| format!("{n} {m:.3}"))
        .collect();
    eprintln!(
        "sequence {}{}: {} frames, mean IoU {}",
        run.name,
        if args.sequence.is_some() {
            ""
        } else {
            " (where the trackers differ most)"
        },
        frames.len(),
        means_text.join(", ")
    );
    let still_frame = match args.still_frame {
        Some(f) if f >= frames.len() => bail!(
            "--still-frame {f}: sequence {} has frames 0..{}",
            run.name,
            frames.len() - 1
        ),
        Some(f) => f,
        None => {
            ious.iter()
                .enumerate()
                .filter_map(|(f, v)| v.as_ref().map(|v| (f, spread(v))))
                .fold((0, f64::NEG_INFINITY), |best, (f, s)| {
                    if s > best.1 {
                        (f, s)
                    } else {
                        best
                    }
                })
                .0
        }
    };

    let mut renderer: Option<Renderer> = None;
    for (f, path) in frames.iter().enumerate() {
        let frame = load_frame(path)?;
        let panels: Vec<Panel<'_>> = args
            .trackers
            .iter()
            .zip(&run.tracks)
            .zip(TRACKER_COLORS)
            .map(|((name, track), color)| Panel {
                name,
                color,
                bbox: track[f],
            })
            .collect();
        let gt = dcpt_data::bbox::is_valid(&run.anno[f]).then_some(run.anno[f]);
        let image = side_by_side(&frame, f, gt, &panels);
        if f == still_frame {
            if let Some(still) = &args.still {
                write_png(&image, still)?;
            }
        }
        let r = match renderer.as_mut() {
            Some(r) => r,
            None => renderer.insert(Renderer::open(
                target.clone(),
                image.width(),
                image.height(),
                args.fps,
            )?),
        };
        r.write_image(image, f)
            .with_context(|| format!("rendering frame {f} of {}", run.name))?;
    }
    let renderer = renderer.context("no frames to render")?;
    let written = renderer.frames;
    let target = renderer.finish()?;
    eprintln!(
        "rendered {written} frames of {}: {}",
        run.name,
        target.path().display()
    );
    if let Some(still) = &args.still {
        eprintln!("still frame {still_frame}: {}", still.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hidden_frames_have_no_iou_and_do_not_count_in_the_mean() {
        let anno = vec![
            [0.0, 0.0, 10.0, 10.0],
            [f64::NAN; 4],
            [0.0, 0.0, 10.0, 10.0],
        ];
        let a = vec![[0.0, 0.0, 10.0, 10.0]; 3];
        let b = vec![[100.0, 100.0, 10.0, 10.0]; 3];
        let ious = frame_ious(&anno, &[a, b]);
        assert!(ious[1].is_none());
        assert_eq!(mean_ious(&ious, 2), vec![1.0, 0.0]);
        assert_eq!(spread(&[0.2, 0.9, 0.5]), 0.9 - 0.2);
    }
}
