//! `dcpt track`: track one target through a frame folder, a video file or a live stream of images on stdin, from
//! an initial box; write the boxes, optionally an annotated video or frames, and with ground truth the per-frame
//! centre location error plot and the sequence's success and precision.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::Args;
use dcpt_eval::measures::{center_error, sequence_errors, BoxXywh, Curves, DatasetKind};
use dcpt_eval::plots::write_center_error_plot;
use dcpt_eval::results::{format_boxes, format_times, read_boxes, write_atomic};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use super::eval::{frame_bar, load_tracker};
use super::track_io::{
    check_writable_dir, check_writable_file, FrameSource, RenderTarget, Renderer,
};

#[derive(Args, Debug)]
pub struct TrackArgs {
    /// Folder of JPEG or PNG frames, tracked in name order (numeric names by value); `-` reads concatenated
    /// JPEG/PNG images from stdin (e.g. `ffmpeg ... -f image2pipe -`) and tracks each as it arrives.
    #[arg(long, required_unless_present = "video")]
    pub frames: Option<PathBuf>,
    /// A video file: H.264 in MP4/MOV is decoded in-process; other codecs and containers need `ffmpeg` on PATH
    /// (or DCPT_FFMPEG naming it).
    #[arg(long, conflicts_with = "frames")]
    pub video: Option<PathBuf>,
    /// Initial box in the first tracked frame (frame --start): x,y,w,h in pixels, inside the frame.
    #[arg(long, allow_hyphen_values = true)]
    pub init: String,
    #[arg(long)]
    pub weights: PathBuf,
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// One x,y,w,h line per tracked frame; `-` prints each box to stdout as soon as it is known.
    #[arg(long, default_value = "boxes.txt")]
    pub out: PathBuf,
    /// Annotated output (box, frame index, fps): OUT.mp4 (H.264), OUT.gif (at most 648 px wide) or a folder
    /// DIR/ of PNG frames named by frame index.
    #[arg(long)]
    pub render: Option<PathBuf>,
    /// Frame rate of the rendered video (default: the video's, divided by --every; 30 for folders and stdin).
    #[arg(long)]
    pub fps: Option<f64>,
    /// First frame to track (0-based index in the source); --init is a box in this frame.
    #[arg(long, default_value_t = 0)]
    pub start: usize,
    /// Track every N-th frame from --start.
    #[arg(long, default_value_t = 1)]
    pub every: usize,
    /// Stop after this many tracked frames.
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Ground truth, one x,y,w,h row per frame of the source (row i is frame i): writes the per-frame centre
    /// location error plot (cle.png, cle.svg) and scores.json with success and precision.
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Folder for the --gt plot and scores (default: the folder of --out; the current folder with --out -).
    #[arg(long)]
    pub plots: Option<PathBuf>,
    /// Per-frame seconds, one line per tracked frame: the tracker step, or with --frames - the latency from the
    /// image's arrival to its box.
    #[arg(long)]
    pub times: Option<PathBuf>,
    #[command(flatten)]
    pub compute: super::common::ComputeArgs,
    #[arg(long, short)]
    pub quiet: bool,
}

/// Precision threshold of the CLE plot and of the precision score, in pixels.
const CLE_THRESHOLD: f64 = 20.0;

pub fn parse_init(text: &str) -> anyhow::Result<BoxXywh> {
    let values: Vec<f64> = text
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--init {text:?}: expected four numbers x,y,w,h"))?;
    match values.as_slice() {
        [x, y, w, h] if values.iter().any(|v| !v.is_finite()) => {
            bail!("--init {text:?}: values must be finite, got {x},{y},{w},{h}")
        }
        [x, y, w, h] if *w > 0.0 && *h > 0.0 => Ok([*x, *y, *w, *h]),
        [_, _, _, _] => bail!("--init {text:?}: width and height must be positive"),
        _ => bail!(
            "--init {text:?}: expected four numbers x,y,w,h, got {}",
            values.len()
        ),
    }
}

/// The initial box must lie inside the first frame: the template is cut around it.
pub fn check_init_inside(init: BoxXywh, width: u32, height: u32) -> anyhow::Result<()> {
    let [x, y, w, h] = init;
    let (fw, fh) = (width as f64, height as f64);
    if x < 0.0 || y < 0.0 || x + w > fw || y + h > fh {
        let x1 = x.clamp(0.0, fw);
        let y1 = y.clamp(0.0, fh);
        let x2 = (x + w).clamp(0.0, fw);
        let y2 = (y + h).clamp(0.0, fh);
        let hint = if x2 > x1 && y2 > y1 {
            format!("; the part inside is {x1},{y1},{},{}", x2 - x1, y2 - y1)
        } else {
            " and does not overlap it".to_string()
        };
        bail!("--init {x},{y},{w},{h} lies outside the first frame ({width}x{height}){hint}");
    }
    Ok(())
}

/// Ctrl-C: the first press stops after the current frame and writes what was tracked; a second ends at once.
fn install_interrupt() -> Arc<AtomicBool> {
    let flag = Arc::new(AtomicBool::new(false));
    let seen = flag.clone();
    let installed = ctrlc::set_handler(move || {
        if seen.swap(true, Ordering::SeqCst) {
            eprintln!("\ninterrupted again: exiting without writing results");
            std::process::exit(130);
        }
        eprintln!("\ninterrupt: stopping after this frame and writing what was tracked (Ctrl-C again to quit)");
    });
    if let Err(e) = installed {
        eprintln!(
            "warning: no Ctrl-C handler ({e}); Ctrl-C will end tracking without writing results"
        );
    }
    flag
}

fn progress(quiet: bool, total: Option<usize>) -> ProgressBar {
    match total {
        Some(n) => frame_bar(quiet, n, "tracking".into()),
        None if quiet => ProgressBar::hidden(),
        None => {
            let bar = ProgressBar::new_spinner();
            bar.set_draw_target(ProgressDrawTarget::stderr());
            bar.set_style(
                ProgressStyle::with_template("{spinner} tracking {pos} frames {per_sec}")
                    .unwrap_or_else(|_| ProgressStyle::default_spinner()),
            );
            bar
        }
    }
}

/// How many frames are tracked when the source has `len` of them.
fn tracked_count(len: usize, start: usize, every: usize, max: Option<usize>) -> usize {
    let n = if len > start {
        (len - start).div_ceil(every)
    } else {
        0
    };
    max.map_or(n, |m| n.min(m))
}

/// What tracking produced, whole or up to an interruption or an error.
struct TrackRun {
    /// Source index of each tracked frame.
    indices: Vec<usize>,
    boxes: Vec<BoxXywh>,
    /// Tracker step seconds, or arrival-to-box latency for stdin.
    times: Vec<f64>,
    /// Size of the first frame.
    size: (u32, u32),
}

pub fn track(args: TrackArgs) -> anyhow::Result<()> {
    let init = parse_init(&args.init)?;
    if args.every == 0 {
        bail!("--every must be at least 1");
    }
    if args.max_frames == Some(0) {
        bail!("--max-frames must be at least 1");
    }
    if let Some(f) = args.fps {
        if !(f.is_finite() && f > 0.0) {
            bail!("--fps {f}: must be a positive number");
        }
    }
    let to_stdout = args.out.as_os_str() == "-";
    let live = args.frames.as_deref().is_some_and(|f| f.as_os_str() == "-");
    // Every output is checked before the model loads and the first frame is read.
    if !to_stdout {
        check_writable_file(&args.out)?;
    }
    let render = args
        .render
        .as_deref()
        .map(RenderTarget::parse)
        .transpose()?;
    if let Some(r) = &render {
        r.check_writable()?;
    }
    if let Some(t) = &args.times {
        check_writable_file(t)?;
    }
    let plots_dir = args.plots.clone().unwrap_or_else(|| {
        match args
            .out
            .parent()
            .filter(|p| !to_stdout && !p.as_os_str().is_empty())
        {
            Some(p) => p.to_path_buf(),
            None => PathBuf::from("."),
        }
    });
    let gt = match &args.gt {
        Some(path) => {
            check_writable_dir(&plots_dir)?;
            Some(read_boxes(path)?)
        }
        None => None,
    };

    let mut source = match (&args.frames, &args.video) {
        (_, Some(video)) => FrameSource::video(video)?,
        (Some(dir), None) => FrameSource::folder_or_stdin(dir)?,
        (None, None) => bail!("pass --frames DIR, --frames - or --video FILE"),
    };
    if let Some(d) = source.decoder() {
        eprintln!("{}: {d}", source.name);
    }
    let mut tracker = load_tracker(args.config.as_deref(), &args.weights, &args.compute)?;
    let stop = install_interrupt();

    let mut run = TrackRun {
        indices: Vec::new(),
        boxes: Vec::new(),
        times: Vec::new(),
        size: (0, 0),
    };
    let mut renderer: Option<Renderer> = None;
    let total = source
        .len()
        .map(|n| tracked_count(n, args.start, args.every, args.max_frames));
    let bar = progress(args.quiet, total);
    let started = Instant::now();
    let mut stdout = std::io::stdout().lock();
    let outcome: anyhow::Result<()> = (|| {
        for skipped in 0..args.start {
            if !source.skip()? {
                bail!(
                    "--start {}: {} has only {skipped} frames",
                    args.start,
                    source.name
                );
            }
        }
        let Some(first) = source.next_frame()? else {
            bail!(
                "{}: no frames{}",
                source.name,
                if live { " arrived on stdin" } else { "" }
            );
        };
        let (w, h) = first.image.dimensions();
        check_init_inside(init, w, h)?;
        run.size = (w, h);
        tracker.initialize(&first.image, init)?;
        let elapsed = first.arrived.elapsed().as_secs_f64();
        run.indices.push(first.index);
        run.boxes.push(init);
        run.times.push(elapsed);
        if to_stdout {
            stdout.write_all(format_boxes(&[init]).as_bytes())?;
            stdout.flush()?;
        }
        if let Some(target) = render.clone() {
            let fps = args
                .fps
                .or_else(|| source.fps().map(|f| f / args.every as f64))
                .unwrap_or(30.0);
            let mut r = Renderer::open(target, w, h, fps)?;
            r.write(first.image, first.index, init, None)?;
            renderer = Some(r);
        }
        bar.inc(1);
        loop {
            if stop.load(Ordering::SeqCst) || args.max_frames.is_some_and(|m| run.boxes.len() >= m)
            {
                return Ok(());
            }
            for _ in 1..args.every {
                if !source.skip()? {
                    return Ok(());
                }
            }
            let Some(frame) = source.next_frame()? else {
                return Ok(());
            };
            if frame.image.dimensions() != run.size {
                let (fw, fh) = frame.image.dimensions();
                bail!(
                    "{} is {fw}x{fh} but the first tracked frame was {w}x{h}: all frames of a run must have \
                     one size (tracking stops at the first frame of another size; resize the frames, or track \
                     the parts separately with --start/--max-frames)",
                    source.frame_name(frame.index)
                );
            }
            let t = Instant::now();
            let b = tracker
                .track(&frame.image)
                .with_context(|| format!("tracking {}", source.frame_name(frame.index)))?;
            let step = t.elapsed().as_secs_f64();
            if to_stdout {
                stdout.write_all(format_boxes(&[b]).as_bytes())?;
                stdout.flush()?;
            }
            // From stdin the time that matters is the latency from the image's arrival to its box.
            run.times.push(if live {
                frame.arrived.elapsed().as_secs_f64()
            } else {
                step
            });
            run.indices.push(frame.index);
            run.boxes.push(b);
            if let Some(r) = renderer.as_mut() {
                let fps = run.times.len() as f64 / started.elapsed().as_secs_f64();
                r.write(frame.image, frame.index, b, Some(fps))?;
            }
            bar.inc(1);
        }
    })();
    bar.finish_and_clear();
    drop(stdout);
    let interrupted = stop.load(Ordering::SeqCst);

    // What was tracked is written whether the run finished, was interrupted or hit an error.
    if !run.boxes.is_empty() {
        write_outputs(
            &args,
            &run,
            renderer,
            gt.as_deref(),
            &plots_dir,
            live,
            to_stdout,
            &source.name,
        )?;
    }
    match outcome {
        Err(e) if run.boxes.is_empty() => Err(e),
        Err(e) => Err(e.context(format!(
            "stopped after {} tracked frames (written out)",
            run.boxes.len()
        ))),
        Ok(()) if interrupted => {
            eprintln!(
                "interrupted: {} frames tracked and written",
                run.boxes.len()
            );
            std::process::exit(130);
        }
        Ok(()) => Ok(()),
    }
}

#[allow(clippy::too_many_arguments)]
fn write_outputs(
    args: &TrackArgs,
    run: &TrackRun,
    renderer: Option<Renderer>,
    gt: Option<&[BoxXywh]>,
    plots_dir: &Path,
    live: bool,
    to_stdout: bool,
    source_name: &str,
) -> anyhow::Result<()> {
    let n = run.boxes.len();
    let steps = &run.times[1.min(n - 1)..];
    let fps = steps.len() as f64 / steps.iter().sum::<f64>().max(f64::MIN_POSITIVE);
    if !to_stdout {
        write_atomic(&args.out, format_boxes(&run.boxes).as_bytes())?;
    }
    let out_name = if to_stdout {
        "stdout".to_string()
    } else {
        args.out.display().to_string()
    };
    eprintln!(
        "{n} frames of {source_name} ({}x{}), {fps:.1} fps (crop + forward + map back), boxes: {out_name}",
        run.size.0, run.size.1
    );
    if live {
        let mut sorted = steps.to_vec();
        sorted.sort_by(f64::total_cmp);
        if let (Some(max), false) = (sorted.last(), sorted.is_empty()) {
            let pick = |q: f64| sorted[((sorted.len() - 1) as f64 * q).round() as usize] * 1e3;
            eprintln!(
                "latency per frame (image arrived → box written): median {:.1} ms, 95th percentile {:.1} ms, \
                 max {:.1} ms",
                pick(0.5),
                pick(0.95),
                max * 1e3
            );
        }
    }
    if let Some(t) = &args.times {
        write_atomic(t, format_times(&run.times).as_bytes())?;
        eprintln!("per-frame seconds: {}", t.display());
    }
    if let Some(r) = renderer {
        let frames = r.frames;
        let target = r.finish()?;
        eprintln!("rendered {frames} frames: {}", target.path().display());
    }
    if let Some(gt) = gt {
        write_gt_report(args, run, gt, plots_dir, source_name)?;
    }
    Ok(())
}

/// Per-frame CLE plot and the sequence's scores against ground truth rows picked at the tracked frame indices.
fn write_gt_report(
    args: &TrackArgs,
    run: &TrackRun,
    gt: &[BoxXywh],
    dir: &Path,
    source_name: &str,
) -> anyhow::Result<()> {
    let gt_path = args.gt.as_deref().unwrap_or(Path::new("gt"));
    let covered = run.indices.iter().take_while(|&&i| i < gt.len()).count();
    if covered == 0 {
        bail!(
            "{}: {} rows, none for the tracked frames (first tracked frame is {})",
            gt_path.display(),
            gt.len(),
            run.indices[0]
        );
    }
    if covered < run.indices.len() {
        eprintln!(
            "note: {} has {} rows; scoring the {covered} of {} tracked frames it covers",
            gt_path.display(),
            gt.len(),
            run.indices.len()
        );
    }
    let pred = &run.boxes[..covered];
    let anno: Vec<BoxXywh> = run.indices[..covered].iter().map(|&i| gt[i]).collect();
    // UAV rule (the DCPT benchmarks'): frames without a valid annotation count as hits in precision.
    let errors = sequence_errors(pred, &anno, DatasetKind::Uav)
        .with_context(|| format!("scoring against {}", gt_path.display()))?;
    let scores = Curves::from_errors(&errors).scores();
    let cle: Vec<Option<f64>> = pred
        .iter()
        .zip(&anno)
        .zip(&errors.valid)
        .map(|((p, a), &valid)| valid.then(|| center_error(p, a)))
        .collect();
    let title = format!(
        "Centre location error: {}",
        Path::new(source_name)
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| source_name.to_string())
    );
    let files = write_center_error_plot(
        &run.indices[..covered],
        &cle,
        CLE_THRESHOLD,
        &title,
        dir,
        "cle",
    )?;
    let within = cle
        .iter()
        .flatten()
        .filter(|&&e| e <= CLE_THRESHOLD)
        .count();
    let valid = cle.iter().flatten().count();
    let json = serde_json::json!({
        "source": source_name,
        "weights": args.weights.display().to_string(),
        "config": args.config.as_ref().map(|c| c.display().to_string()).unwrap_or_else(|| "paper (DCPT-B/256)".into()),
        "ground_truth": gt_path.display().to_string(),
        "frames_scored": covered,
        "frames_with_valid_annotation": valid,
        "frames_start_every": [args.start, args.every],
        "rule": "pytracking one-pass measures, UAV kind (invalid annotation rows count as hits in precision)",
        "success_auc": scores.success_auc,
        "precision_20px": scores.precision_20px,
        "norm_precision_0.2": scores.norm_precision_02,
        "cle_px": cle,
    });
    let scores_path = dir.join("scores.json");
    write_atomic(
        &scores_path,
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    println!(
        "success {:.2}, precision {:.2} (CLE ≤ {CLE_THRESHOLD} px in {within} of {valid} annotated frames), \
         norm. precision {:.2}",
        scores.success_auc, scores.precision_20px, scores.norm_precision_02
    );
    eprintln!(
        "CLE plot: {}; scores: {}",
        files
            .iter()
            .map(|f| f.display().to_string())
            .collect::<Vec<_>>()
            .join(", "),
        scores_path.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_box_must_be_inside_the_frame() {
        assert!(check_init_inside([0.0, 0.0, 320.0, 180.0], 320, 180).is_ok());
        let err = check_init_inside([300.0, 10.0, 40.0, 20.0], 320, 180)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("outside") && err.contains("300,10,20,20"),
            "{err}"
        );
        let err = check_init_inside([400.0, 10.0, 40.0, 20.0], 320, 180)
            .unwrap_err()
            .to_string();
        assert!(err.contains("does not overlap"), "{err}");
        assert!(check_init_inside([-1.0, 0.0, 10.0, 10.0], 320, 180).is_err());
    }

    #[test]
    fn init_parsing() {
        assert_eq!(parse_init("1, 2,3,4").unwrap(), [1.0, 2.0, 3.0, 4.0]);
        assert!(parse_init("1,2,3").is_err());
        assert!(parse_init("1,2,0,4").is_err());
        assert!(parse_init("nan,2,3,4").is_err());
        assert!(parse_init("a,b,c,d").is_err());
    }

    #[test]
    fn counts_tracked_frames() {
        assert_eq!(tracked_count(30, 0, 1, None), 30);
        assert_eq!(tracked_count(30, 5, 2, None), 13);
        assert_eq!(tracked_count(30, 5, 2, Some(4)), 4);
        assert_eq!(tracked_count(3, 5, 1, None), 0);
    }
}
