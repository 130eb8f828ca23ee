//! `dcpt track`: track one target through a frame folder, a video file or a live stream of images on stdin, from
//! an initial box; write the boxes, optionally an annotated video or frames, and with ground truth the per-frame
//! centre location error plot and the sequence's success and precision.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{anyhow, bail, Context};
use clap::Args;
use dcpt::{
    check_writable_dir, check_writable_file, init_outside_detail, track_stream, BoxLines, BoxXywh,
    FrameSource, RenderSink, RenderTarget, Selection, SinkError, StreamError, StreamOptions,
    StreamRun, TrackSink, TrackedFrame, Tracker, VideoError, RENDER_FPS,
};
use dcpt_eval::measures::DatasetKind;
use dcpt_eval::plots::write_center_error_plot;
use dcpt_eval::results::{format_boxes, format_times, read_boxes, write_atomic};
use dcpt_eval::score_tracked_frames;
use dcpt_io::paths::{contains, resolve};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use super::common::{load_config, refuse_output_over_inputs};
use super::eval::frame_bar;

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
    /// One x,y,w,h line per tracked frame, written and flushed as each box is known: a run that is killed
    /// leaves the boxes of the frames it tracked (line i is frame --start + i·--every), a finished run says so
    /// on stderr; `-` prints each box to stdout instead.
    #[arg(long, default_value = "boxes.txt")]
    pub out: PathBuf,
    /// Annotated output (box, frame index, fps): OUT.mp4 (H.264), OUT.gif (at most 648 px wide) or a folder
    /// DIR/ of PNG frames named by frame index.
    #[arg(long)]
    pub render: Option<PathBuf>,
    /// Frame rate of the rendered video, 0.1 to 240 (default: the video's, divided by --every, within that
    /// range; 30 for folders and stdin).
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
    /// Per-frame seconds, one line per tracked frame (written as --out is): the tracker step, or with --frames -
    /// the latency from the image's arrival to its box.
    #[arg(long)]
    pub times: Option<PathBuf>,
    #[command(flatten)]
    pub compute: super::common::ComputeArgs,
    /// Only errors, warnings and results (boxes to stdout, the --gt scores line): no progress bar or status.
    #[arg(long, short)]
    pub quiet: bool,
}

/// Precision threshold of the CLE plot and of the precision score, in pixels.
const CLE_THRESHOLD: f64 = 20.0;

pub fn parse_init(text: &str) -> anyhow::Result<BoxXywh> {
    // The box files' row parser: the fields may be split by commas, semicolons, spaces or tabs.
    let b = dcpt_data::box_rows::parse_box(text)
        .map_err(|e| anyhow::anyhow!("--init {text:?}: {e}"))?;
    let [x, y, w, h] = b;
    if !dcpt_data::bbox::is_finite(&b) {
        bail!("--init {text:?}: values must be finite, got {x},{y},{w},{h}")
    }
    if !dcpt_data::bbox::has_positive_size(&b) {
        bail!("--init {text:?}: width and height must be positive")
    }
    Ok(b)
}

/// Ctrl-C: the first press stops after the current frame and writes what was tracked; a second ends at once.
fn install_interrupt() -> Arc<AtomicBool> {
    let flag = Arc::new(AtomicBool::new(false));
    let seen = flag.clone();
    let installed = ctrlc::set_handler(move || {
        if seen.swap(true, Ordering::SeqCst) {
            eprintln!(
                "\ninterrupted again: exiting now (--out and --times hold the frames tracked so far; the render \
                 and the --gt scores are not written)"
            );
            std::process::exit(130);
        }
        eprintln!("\ninterrupt: stopping after this frame and finishing the outputs (Ctrl-C again to quit)");
    });
    if let Err(e) = installed {
        eprintln!(
            "warning: no Ctrl-C handler ({e}); Ctrl-C will end tracking at once (--out keeps the boxes so far)"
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

/// A file written one flushed line at a time, created (replacing an older one) at the first line, so that a
/// run that fails before its first frame leaves an older file alone and a run that is killed keeps every line.
/// The writer holds the file's lock (`flock`) from then on: a second `dcpt track` writing to the same file is
/// refused before it truncates anything, instead of interleaving its lines with the first one's.
struct LineFile {
    path: PathBuf,
    file: Option<File>,
}

impl LineFile {
    fn new(path: &Path) -> Self {
        Self {
            path: path.to_path_buf(),
            file: None,
        }
    }

    fn write_line(&mut self, line: &str) -> Result<(), SinkError> {
        let path = &self.path;
        let context =
            |e: std::io::Error| -> SinkError { format!("writing {}: {e}", path.display()).into() };
        let file = match self.file.as_mut() {
            Some(f) => f,
            None => {
                // Opened without truncating: only the lock's holder may empty it.
                let file = std::fs::OpenOptions::new()
                    .write(true)
                    .create(true)
                    .truncate(false)
                    .open(path)
                    .map_err(context)?;
                match file.try_lock() {
                    Ok(()) => {}
                    Err(std::fs::TryLockError::WouldBlock) => return Err(in_use(path).into()),
                    Err(std::fs::TryLockError::Error(e)) => return Err(context(e)),
                }
                file.set_len(0).map_err(context)?;
                self.file.insert(file)
            }
        };
        file.write_all(line.as_bytes()).map_err(context)?;
        file.flush().map_err(context)
    }
}

fn in_use(path: &Path) -> String {
    format!(
        "{} is being written by another `dcpt track` (it holds the file's lock): wait for it to finish, or \
         write to another file",
        path.display()
    )
}

/// Refuses a file that another `dcpt track` is writing ([`LineFile`] holds its lock), before the model loads.
fn refuse_file_in_use(path: &Path) -> anyhow::Result<()> {
    let Ok(file) = File::open(path) else {
        return Ok(()); // not there yet (or unreadable: the write says why)
    };
    match file.try_lock() {
        Err(std::fs::TryLockError::WouldBlock) => bail!(in_use(path)),
        // Released when `file` closes.
        Ok(()) | Err(std::fs::TryLockError::Error(_)) => Ok(()),
    }
}

/// Everything `dcpt track` does per frame as it is tracked: write the box (`--out`, on stdout for `--out -`)
/// and the time (`--times`), draw the frame (`--render`), count it on the progress bar.
struct CliSink {
    stdout: Option<BoxLines<std::io::StdoutLock<'static>>>,
    boxes: Option<LineFile>,
    times: Option<LineFile>,
    render: Option<RenderSink>,
    bar: ProgressBar,
}

impl TrackSink for CliSink {
    fn frame(&mut self, frame: TrackedFrame) -> Result<(), SinkError> {
        if let Some(out) = self.stdout.as_mut() {
            out.write_box(frame.bbox)?;
        }
        if let Some(out) = self.boxes.as_mut() {
            out.write_line(&format_boxes(&[frame.bbox]))?;
        }
        if let Some(times) = self.times.as_mut() {
            times.write_line(&format_times(&[frame.seconds]))?;
        }
        if let Some(r) = self.render.as_mut() {
            r.frame(frame)?;
        }
        self.bar.inc(1);
        Ok(())
    }
}

/// The library's errors in the words of this command's options.
fn in_flag_terms(e: StreamError) -> anyhow::Error {
    match e {
        StreamError::Source(VideoError::StartBeyondEnd {
            source_name,
            start,
            frames,
        }) => anyhow!(
            "--start {start} is past the end: {source_name} has {frames} frames (--start 0 to {})",
            frames.saturating_sub(1)
        ),
        StreamError::InitOutside {
            init,
            width,
            height,
        } => anyhow!("--init {}", init_outside_detail(init, width, height)),
        StreamError::SizeChanged {
            frame,
            width,
            height,
            first_width,
            first_height,
        } => anyhow!(
            "{frame} is {width}x{height} but the first tracked frame was {first_width}x{first_height}: all frames \
             of a run must have one size (tracking stops at the first frame of another size; resize the frames, \
             or track the parts separately with --start/--max-frames)"
        ),
        other => other.into(),
    }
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
        let (low, high) = RENDER_FPS;
        if !(f.is_finite() && (low..=high).contains(&f)) {
            bail!("--fps {f}: must be a number from {low} to {high}");
        }
    }
    let to_stdout = args.out.as_os_str() == "-";
    let live = args.frames.as_deref().is_some_and(|f| f.as_os_str() == "-");
    let render = args
        .render
        .as_deref()
        .map(|p| RenderTarget::parse(p).map_err(|e| anyhow!("--render {e}")))
        .transpose()?;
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
    // Before anything is written: no output may be an input. Then every output is checked writable before the
    // model loads and the first frame is read.
    refuse_outputs_over_inputs(&args, render.as_ref(), &plots_dir, to_stdout)?;
    if !to_stdout {
        check_writable_file(&args.out)?;
        refuse_file_in_use(&args.out)?;
    }
    if let Some(r) = &render {
        r.check_writable()?;
    }
    if let Some(t) = &args.times {
        check_writable_file(t)?;
        refuse_file_in_use(t)?;
    }
    let gt = match &args.gt {
        Some(path) => {
            check_writable_dir(&plots_dir)?;
            Some(read_boxes(path)?)
        }
        None => None,
    };

    let source = match (&args.frames, &args.video) {
        (_, Some(video)) => FrameSource::video(video)?,
        (Some(dir), None) => FrameSource::folder_or_stdin(dir)?,
        (None, None) => bail!("pass --frames DIR, --frames - or --video FILE"),
    };
    // The ground truth's rows meet the frames in order, so a missing or renamed numbered frame would score every
    // later box against another frame's row: refused as `eval` refuses it.
    if let (Some(_), Some(frames), Some(dir)) = (&gt, source.folder_frames(), &args.frames) {
        dcpt_data::benchmarks::check_numbering(dir, frames).with_context(|| {
            format!(
                "--gt {}",
                args.gt.as_deref().unwrap_or(Path::new("")).display()
            )
        })?;
    }
    let mut source = source.select(Selection::new(args.start, args.every, args.max_frames)?);
    // Rows past the source's last frame are never scored: a longer file is likely another video's.
    if let (Some(rows), Some(frames)) = (gt.as_ref().map(Vec::len), source.frames_in_source()) {
        if rows > frames {
            eprintln!(
                "note: {} has {rows} rows but {} has {frames} frames; the rows past its end are not scored (the \
                 ground truth of another video?)",
                args.gt.as_deref().unwrap_or(Path::new("--gt")).display(),
                source.name
            );
        }
    }
    let quiet = args.quiet;
    if let Some(d) = source.decoder().filter(|_| !quiet) {
        eprintln!("{}: {d}", source.name);
    }
    let cfg = load_config(args.config.as_deref())?;
    let mut tracker = Tracker::from_config(&cfg, &args.weights, &args.compute.resolve(quiet)?)?;
    if !quiet {
        eprintln!(
            "model on {} kernels, {}",
            tracker.kernels(),
            tracker.precision()
        );
    }
    let stop = install_interrupt();

    let fps = args
        .fps
        .or_else(|| {
            source
                .fps()
                .map(|f| (f / args.every as f64).clamp(RENDER_FPS.0, RENDER_FPS.1))
        })
        .unwrap_or(30.0);
    let mut sink = CliSink {
        stdout: to_stdout.then(|| BoxLines::new(std::io::stdout().lock())),
        boxes: (!to_stdout).then(|| LineFile::new(&args.out)),
        times: args.times.as_deref().map(LineFile::new),
        render: render.map(|target| RenderSink::new(target, fps)),
        bar: progress(args.quiet, source.selected_len()),
    };
    let options = StreamOptions {
        init,
        stop: Some(stop.clone()),
    };
    let mut run = track_stream(&mut tracker, &mut source, &mut sink, &options);
    sink.bar.finish_and_clear();
    drop(sink.stdout.take());
    // Closes --out and --times, complete up to the last tracked frame.
    drop((sink.boxes.take(), sink.times.take()));
    let interrupted = stop.load(Ordering::SeqCst);
    let outcome = std::mem::replace(&mut run.outcome, Ok(())).map_err(in_flag_terms);

    // What was tracked is in --out and --times already (line by line); the summary, the render and the scores
    // are written whether the run finished, was interrupted or hit an error.
    if !run.boxes.is_empty() {
        write_outputs(
            &args,
            &run,
            sink.render.take(),
            gt.as_deref(),
            &plots_dir,
            live,
            to_stdout,
            &source.name,
        )?;
    }
    match outcome {
        Err(e) if run.boxes.is_empty() => Err(e),
        Err(e) => Err(e.context(match run.boxes.len() {
            1 => "stopped after 1 tracked frame".to_string(),
            n => format!("stopped after {n} tracked frames"),
        })),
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
    run: &StreamRun,
    render: Option<RenderSink>,
    gt: Option<&[BoxXywh]>,
    plots_dir: &Path,
    live: bool,
    to_stdout: bool,
    source_name: &str,
) -> anyhow::Result<()> {
    let n = run.boxes.len();
    let steps = &run.times[1.min(n - 1)..];
    let fps = steps.len() as f64 / steps.iter().sum::<f64>().max(f64::MIN_POSITIVE);
    let out_name = if to_stdout {
        "stdout".to_string()
    } else {
        args.out.display().to_string()
    };
    if !args.quiet {
        // One frame is the initial box only: no tracking step ran to time.
        let rate = if n > 1 {
            format!("{fps:.1} fps (crop + forward + map back)")
        } else {
            "the initial box only (no tracking step)".to_string()
        };
        eprintln!(
            "{n} frames of {source_name} ({}x{}), {rate}, boxes: {out_name}",
            run.size.0, run.size.1
        );
    }
    if live && !args.quiet {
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
    if let Some(t) = args.times.as_ref().filter(|_| !args.quiet) {
        eprintln!("per-frame seconds: {}", t.display());
    }
    if let Some((target, frames)) = render.map(RenderSink::finish).transpose()?.flatten() {
        if !args.quiet {
            eprintln!("rendered {frames} frames: {}", target.path().display());
        }
    }
    if let Some(gt) = gt {
        write_gt_report(args, run, gt, plots_dir, source_name)?;
    }
    Ok(())
}

/// Files the plots of --gt write into the --plots folder.
const GT_REPORT_FILES: [&str; 3] = ["cle.png", "cle.svg", "scores.json"];

/// Refuse, before anything is written, any output that is one of the run's inputs (the same file after
/// resolving links), two outputs that are one file, a PNG render folder that is or holds the input frames, and
/// an image output or the plots folder inside the frames folder (where the next run would read it as a frame).
fn refuse_outputs_over_inputs(
    args: &TrackArgs,
    render: Option<&RenderTarget>,
    plots_dir: &Path,
    to_stdout: bool,
) -> anyhow::Result<()> {
    let mut inputs: Vec<(&str, &Path)> = vec![("--weights", &args.weights)];
    for (flag, path) in [
        ("--video", &args.video),
        ("--config", &args.config),
        ("--gt", &args.gt),
    ] {
        if let Some(p) = path {
            inputs.push((flag, p));
        }
    }
    let frames_dir = args.frames.as_deref().filter(|f| f.as_os_str() != "-");
    let mut outputs: Vec<(String, PathBuf)> = Vec::new();
    if !to_stdout {
        outputs.push(("--out".into(), args.out.clone()));
    }
    if let Some(t) = &args.times {
        outputs.push(("--times".into(), t.clone()));
    }
    match render {
        Some(RenderTarget::Mp4(p) | RenderTarget::Gif(p)) => {
            outputs.push(("--render".into(), p.clone()))
        }
        Some(RenderTarget::PngDir(d)) => {
            if let Some(frames) = frames_dir.filter(|f| contains(d, f)) {
                bail!(
                    "--render {} is or holds the --frames folder {}: its PNGs would be written among the input \
                     frames; give another folder",
                    d.display(),
                    frames.display()
                );
            }
        }
        None => {}
    }
    if args.gt.is_some() {
        for name in GT_REPORT_FILES {
            outputs.push((format!("--plots (--gt's {name})"), plots_dir.join(name)));
        }
        if let Some(frames) = frames_dir.filter(|f| resolve(plots_dir) == resolve(f)) {
            bail!(
                "the --gt plots would go into the --frames folder {} (the folder of --out unless --plots is given), \
                 where cle.png would be read as a frame; give --plots another folder",
                frames.display()
            );
        }
    }
    for (i, (flag, out)) in outputs.iter().enumerate() {
        refuse_output_over_inputs(flag, out, &inputs)?;
        for (other_flag, other) in &outputs[..i] {
            if resolve(out) == resolve(other) {
                bail!(
                    "{flag} and {other_flag} are the same file {}; give each its own",
                    out.display()
                );
            }
        }
        let is_image = out
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| ["png", "jpg", "jpeg"].contains(&e.to_ascii_lowercase().as_str()));
        if let Some(frames) = frames_dir {
            let in_frames = resolve(out).parent().is_some_and(|p| p == resolve(frames));
            if is_image && in_frames {
                bail!(
                    "{flag} {} is inside the --frames folder {}, where it would be read as a frame; write it elsewhere",
                    out.display(),
                    frames.display()
                );
            }
        }
    }
    Ok(())
}

/// Per-frame CLE plot and the sequence's scores against ground truth rows picked at the tracked frame indices.
fn write_gt_report(
    args: &TrackArgs,
    run: &StreamRun,
    gt: &[BoxXywh],
    dir: &Path,
    source_name: &str,
) -> anyhow::Result<()> {
    let gt_path = args.gt.as_deref().unwrap_or(Path::new("gt"));
    // UAV rule (the DCPT benchmarks'): frames without a valid annotation count as hits in precision.
    let Some(scored) = score_tracked_frames(&run.indices, &run.boxes, gt, DatasetKind::Uav)
        .with_context(|| format!("scoring against {}", gt_path.display()))?
    else {
        bail!(
            "{}: {} rows, none for the tracked frames (first tracked frame is {})",
            gt_path.display(),
            gt.len(),
            run.indices[0]
        );
    };
    let covered = scored.scored;
    if covered < run.indices.len() {
        eprintln!(
            "note: {} has {} rows; scoring the {covered} of {} tracked frames it covers",
            gt_path.display(),
            gt.len(),
            run.indices.len()
        );
    }
    let (scores, cle) = (&scored.scores, &scored.center_error);
    let title = format!(
        "Centre location error: {}",
        Path::new(source_name)
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| source_name.to_string())
    );
    let files = write_center_error_plot(
        &run.indices[..covered],
        cle,
        CLE_THRESHOLD,
        &title,
        dir,
        "cle",
    )?;
    let within = scored.within(CLE_THRESHOLD);
    let valid = scored.annotated();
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
    if args.quiet {
        return Ok(());
    }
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
    fn init_parsing() {
        assert_eq!(parse_init("1, 2,3,4").unwrap(), [1.0, 2.0, 3.0, 4.0]);
        assert_eq!(
            parse_init("30 20 20\t20").unwrap(),
            [30.0, 20.0, 20.0, 20.0]
        );
        assert!(parse_init("1,2,3").is_err());
        assert!(parse_init("1,2,0,4").is_err());
        assert!(parse_init("nan,2,3,4").is_err());
        assert!(parse_init("a,b,c,d").is_err());
    }
}
