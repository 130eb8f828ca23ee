//! `dcpt eval`, `dcpt score`, `dcpt profile`: benchmark runs, scoring of result folders, and the speed of the
//! tracker step (`dcpt track` is in `track.rs`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use clap::Args;
use dcpt_eval::plots::write_plots;
use dcpt_eval::results::{write_atomic, ResultDir};
use dcpt_eval::tracker::{run_benchmark, Progress};
use dcpt_eval::{
    check_tracker_name, default_tracker_name, discover_trackers, plan_result_dir,
    prepare_result_dir, score_trackers, tracker_names, tracker_params, Benchmark, BenchmarkKind,
    DcptPredictor, EvalManifest, Preparation, Report, TrackPlan, Tracker,
};
use dcpt_model::{Compute, DcptConfig};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use super::common::load_config;

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Benchmark: uavdark135, darktrack2021, nat2021, nat2021l, uav123 or otb.
    #[arg(long)]
    pub bench: String,
    /// Folder the benchmark is unpacked in.
    #[arg(long)]
    pub data_root: PathBuf,
    /// Checkpoint: safetensors or an official .pth.tar.
    #[arg(long)]
    pub weights: PathBuf,
    /// Model/tracker config (TOML); the paper's DCPT-B/256 when omitted.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Tracker name: the results sub-folder and the name in tables and plots (default: the weights file stem, or
    /// the run folder's name for a run's `weights.safetensors`). One folder name: no `/`, not `.` or `..`.
    #[arg(long)]
    pub name: Option<String>,
    /// When <out>/<name> holds results of other weights, configuration, benchmark data or precision, delete them
    /// (the files its manifest.json lists, nothing else) and track again (without it, such a folder is refused).
    #[arg(long)]
    pub retrack: bool,
    /// Results folder; this run writes <out>/<name>/<seq>.txt and <seq>_time.txt.
    #[arg(long, default_value = "results")]
    pub out: PathBuf,
    /// Only these sequences (comma separated).
    #[arg(long, value_delimiter = ',')]
    pub sequences: Vec<String>,
    #[command(flatten)]
    pub compute: super::common::ComputeArgs,
    /// No progress bars.
    #[arg(long, short)]
    pub quiet: bool,
}

#[derive(Args, Debug)]
pub struct ScoreArgs {
    #[arg(long)]
    pub bench: String,
    /// Folder the benchmark is unpacked in (only annotations are read).
    #[arg(long)]
    pub data_root: PathBuf,
    /// Folder of tracker result folders: <results>/<tracker>/<seq>.txt.
    #[arg(long)]
    pub results: PathBuf,
    /// Trackers to score (comma separated, a repeat counts once; default: every sub-folder holding .txt files).
    #[arg(long, value_delimiter = ',')]
    pub trackers: Vec<String>,
    /// Only these sequences (comma separated).
    #[arg(long, value_delimiter = ',')]
    pub sequences: Vec<String>,
    /// Write the scores as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write the scores table as markdown here.
    #[arg(long)]
    pub markdown: Option<PathBuf>,
    /// Write success/precision/normalised-precision plots (PNG and SVG) into this folder.
    #[arg(long)]
    pub plots: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct ProfileArgs {
    /// Model/tracker config (TOML); the paper's DCPT-B/256 when omitted.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Checkpoint to time; random weights of the config's shape when omitted (speed does not depend on values).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    #[command(flatten)]
    pub compute: super::common::ComputeArgs,
    /// Timed tracker steps (the median is reported).
    #[arg(long, default_value_t = 20)]
    pub runs: usize,
    /// Untimed steps first.
    #[arg(long, default_value_t = 3)]
    pub warmup: usize,
}

pub(super) fn frame_bar(quiet: bool, len: usize, message: String) -> ProgressBar {
    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(len as u64)
    };
    if !quiet {
        bar.set_draw_target(ProgressDrawTarget::stderr());
    }
    bar.set_style(
        ProgressStyle::with_template("{msg:>14} [{bar:40}] {pos}/{len} frames {per_sec} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_message(message);
    bar
}

/// The tracker of `--config` and `--weights`, computing as `compute` says; says which kernels and precision run.
fn load_tracker(
    cfg: &DcptConfig,
    weights: &Path,
    compute: &Compute,
) -> anyhow::Result<Tracker<DcptPredictor>> {
    let tracker = dcpt_eval::load_tracker(cfg, weights, compute)?;
    let model = tracker.predictor().model();
    eprintln!(
        "model on {} kernels, {}",
        model.kernels(),
        model.precision()
    );
    Ok(tracker)
}

fn print_and_write_report(
    report: &Report,
    bench: &Benchmark,
    json: Option<&Path>,
    markdown: Option<&Path>,
    plots: Option<&Path>,
) -> anyhow::Result<()> {
    let table = report.markdown_table();
    println!("{table}");
    if let Some(p) = json {
        let text = serde_json::to_string_pretty(&report.to_json())?;
        write_atomic(p, text.as_bytes())?;
        println!("scores: {}", p.display());
    }
    if let Some(p) = markdown {
        write_atomic(p, table.as_bytes())?;
        println!("table: {}", p.display());
    }
    if let Some(dir) = plots {
        let written = write_plots(report, bench.attributes.as_ref(), dir)?;
        println!("plots: {} files in {}", written.len(), dir.display());
    }
    Ok(())
}

/// Resume, start or clear `out` for this run (the decision is the library's: [`dcpt_eval::plan_result_dir`]
/// only reads, [`dcpt_eval::prepare_result_dir`] acts); refuse in this command's words.
/// `acted`: `prepared` is what was done (said), not what would be done (the plan, before the model loads).
fn check_preparation(out: &ResultDir, prepared: Preparation, acted: bool) -> anyhow::Result<()> {
    match prepared {
        Preparation::Resumed | Preparation::Started => Ok(()),
        Preparation::Cleared { removed } => {
            if acted {
                eprintln!(
                    "--retrack: removed {removed} files of another run from {}",
                    out.dir.display()
                );
            }
            Ok(())
        }
        Preparation::Refused {
            holds,
            replaceable: true,
        } => bail!(
            "{} holds {holds}; its results would be mixed with this run's. Evaluate under another --name (or \
             --out), or pass --retrack to delete those results and track again",
            out.dir.display()
        ),
        Preparation::Refused {
            holds,
            replaceable: false,
        } => bail!(
            "{} holds {holds}. Evaluate under another --name (or --out), or move those files away (--retrack \
             deletes only files a manifest.json lists)",
            out.dir.display()
        ),
    }
}

pub fn eval(args: EvalArgs) -> anyhow::Result<()> {
    let kind: BenchmarkKind = args.bench.parse()?;
    let name = match &args.name {
        Some(n) => n.clone(),
        None => default_tracker_name(&args.weights)
            .context("--weights has no file name; pass --name")?,
    };
    check_tracker_name(&name).with_context(|| {
        if args.name.is_some() {
            "--name".to_string()
        } else {
            format!(
                "the name taken from --weights {}; pass --name",
                args.weights.display()
            )
        }
    })?;
    let mut bench = Benchmark::open(kind, &args.data_root, true)?;
    if !args.sequences.is_empty() {
        bench.select(&args.sequences)?;
    }
    if !bench.unannotated.is_empty() {
        eprintln!(
            "{} frame folder(s) in {} have no annotation file in {} and are not evaluated: {}",
            bench.unannotated.len(),
            bench
                .frames_parent
                .as_deref()
                .unwrap_or(&bench.base)
                .display(),
            bench.anno_dir.display(),
            bench.unannotated.join(", ")
        );
    }
    warn_left_out(&bench);
    let cfg = load_config(args.config.as_deref())?;
    // The benchmark is read only: a result folder inside it (or holding it) would write box files among its
    // frames and annotations.
    super::common::refuse_output_in_benchmark("--out/--name", &args.out.join(&name), &bench)?;
    let out = ResultDir::new(args.out.join(&name));
    // Resolved here so that the manifest records the precision the boxes are made in (auto → bf16, int8 or fp32).
    let compute = args.compute.resolve(args.quiet)?;
    let mut manifest = EvalManifest::new(
        kind.id(),
        &args.weights,
        serde_json::json!({ "model": cfg.model, "tracker": cfg.tracker }),
        compute.precision.name(),
        args.compute.device_spec(),
        &args.data_root,
    )?;
    manifest.kernels = Some(compute.kernels.to_string());
    // What each sequence would be tracked on: a resume keeps only results made from the same files.
    let plan = TrackPlan::read(&bench).map_err(with_untrackable_hint)?;
    let data = plan.data();
    // Nothing is written before the model has loaded: a refused folder is refused first (reading only), then
    // the model loads, then the folder is locked and prepared, so a run that cannot start leaves no trace.
    check_preparation(
        &out,
        plan_result_dir(&out, &manifest, &bench, data, args.retrack)?,
        false,
    )?;
    let mut tracker = load_tracker(&cfg, &args.weights, &compute)?;
    // Only a held lock means another run: a full or read-only disk fails here too, and says so itself.
    let _lock = out.lock().map_err(|e| match e {
        dcpt_eval::EvalError::Locked { .. } => anyhow::Error::new(e).context(format!(
            "{} is in use by another `dcpt eval`",
            out.dir.display()
        )),
        e => e.into(),
    })?;
    // Again under the lock: another run may have written there meanwhile.
    check_preparation(
        &out,
        prepare_result_dir(&out, &mut manifest, &bench, data, args.retrack)?,
        true,
    )?;
    eprintln!(
        "{} from {} (annotations {}): {} sequences -> {}",
        kind.title(),
        bench.base.display(),
        bench.anno_dir.display(),
        bench.sequences.len(),
        out.dir.display()
    );

    let quiet = args.quiet;
    let mut bar: Option<ProgressBar> = None;
    let summary = run_benchmark(
        &mut tracker,
        &bench,
        plan,
        &out,
        &mut manifest,
        |event| match event {
            Progress::Skipped { sequence } => {
                if !quiet {
                    eprintln!(
                        "{sequence:>14} done already (same weights, config and data), skipped"
                    );
                }
            }
            Progress::Note { sequence, message } => eprintln!("{sequence:>14} note: {message}"),
            Progress::Started { sequence, frames } => {
                bar = Some(frame_bar(quiet, frames, sequence.to_string()))
            }
            Progress::Frame { .. } => {
                if let Some(b) = &bar {
                    b.inc(1);
                }
            }
            Progress::Finished { sequence, fps } => {
                if let Some(b) = bar.take() {
                    b.finish_and_clear();
                }
                if !quiet {
                    eprintln!("{sequence:>14} {fps:.1} fps");
                }
            }
        },
    )
    .map_err(with_untrackable_hint)?;
    eprintln!(
        "tracked {} sequences, {} already done",
        summary.tracked.len(),
        summary.skipped.len()
    );

    let report = score_trackers(&bench, std::slice::from_ref(&out))?;
    print_and_write_report(
        &report,
        &bench,
        Some(&out.dir.join("scores.json")),
        Some(&out.dir.join("scores.md")),
        Some(&out.dir.join("plots")),
    )
}

/// Sequences named by files or folders whose name is not UTF-8 are not in the benchmark: say so, with the count,
/// since the scores are then over fewer sequences than the benchmark has.
/// An eval error, with what to do when it lists sequences that cannot be tracked.
fn with_untrackable_hint(e: dcpt_eval::EvalError) -> anyhow::Error {
    match e {
        dcpt_eval::EvalError::Untrackable { .. } => anyhow::anyhow!(
            "{e}\nrepair those sequences, or leave them out with --sequences (list the others)"
        ),
        other => other.into(),
    }
}

/// What the benchmark reader left out, said before anything is tracked or scored: sequence files named in
/// something other than UTF-8, and attribute files that could not be read as written.
fn warn_left_out(bench: &Benchmark) {
    for problem in bench.attributes.iter().flat_map(|a| &a.problems) {
        eprintln!("warning: attributes: {problem}");
    }
    if !bench.not_utf8.is_empty() {
        let paths: Vec<String> = bench
            .not_utf8
            .iter()
            .map(|p| p.display().to_string())
            .collect();
        eprintln!(
            "warning: {} sequence file(s)/folder(s) left out (not evaluated or scored): their names are not UTF-8 \
             (rename them to evaluate them): {}",
            paths.len(),
            paths.join(", ")
        );
    }
}

pub fn score(args: ScoreArgs) -> anyhow::Result<()> {
    let kind: BenchmarkKind = args.bench.parse()?;
    let mut bench = Benchmark::open(kind, &args.data_root, false)?;
    if !args.sequences.is_empty() {
        bench.select(&args.sequences)?;
    }
    warn_left_out(&bench);
    let names = if args.trackers.is_empty() {
        discover_trackers(&args.results)?
    } else {
        tracker_names(&args.trackers).context("--trackers")?
    };
    let mut dirs = Vec::with_capacity(names.len());
    for n in &names {
        let dir = args.results.join(n);
        if !dir.is_dir() {
            bail!("tracker {n}: no result folder {}", dir.display());
        }
        dirs.push(ResultDir::new(dir));
    }
    let report = score_trackers(&bench, &dirs)?;
    print_and_write_report(
        &report,
        &bench,
        args.json.as_deref(),
        args.markdown.as_deref(),
        args.plots.as_deref(),
    )
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

pub fn profile(args: ProfileArgs) -> anyhow::Result<()> {
    if args.runs == 0 {
        bail!("--runs must be at least 1");
    }
    let cfg = load_config(args.config.as_deref())?;
    let compute = args.compute.resolve(false)?;
    let dev = compute.device.clone();
    let model = match &args.weights {
        Some(w) => dcpt_model::load_model_on(&cfg.model, w, &compute)
            .with_context(|| format!("loading {}", w.display()))?,
        None => {
            dcpt_model::checkpoint::fresh_inference_model(&cfg.model, &dev, 0, compute.options())?
        }
    };
    let counts = dcpt_model::params::count_parameters(&dcpt_model::checkpoint::expected_tensors(
        &cfg.model,
    )?);
    let cost = dcpt_model::params::forward_cost(&cfg.model);
    let params = tracker_params(&cfg);
    let mut tracker = Tracker::new(DcptPredictor::new(model, dev.clone()), params);

    // A textured 640×360 frame (typical of the UAV benchmarks) with a target-sized box in it.
    let frame = dcpt_eval::render::RgbImage::from_fn(640, 360, |x, y| {
        dcpt_eval::render::Rgb([
            (x * 7 % 251) as u8,
            (y * 13 % 241) as u8,
            ((x + y) * 3 % 239) as u8,
        ])
    });
    let init = [300.0, 160.0, 48.0, 40.0];
    tracker.initialize(&frame, init)?;
    for _ in 0..args.warmup {
        tracker.track(&frame)?;
    }
    let mut step = Vec::with_capacity(args.runs);
    for _ in 0..args.runs {
        // The state moves with each step; re-initialising keeps every timed step on the same crop geometry.
        tracker.initialize(&frame, init)?;
        let t = Instant::now();
        tracker.track(&frame)?;
        dev.synchronize()?;
        step.push(t.elapsed().as_secs_f64());
    }
    let median_step = median(step);
    println!(
        "config: {}",
        args.config
            .as_deref()
            .map(|p| p.display().to_string())
            .unwrap_or_else(|| "paper (DCPT-B/256)".into())
    );
    let model = tracker.predictor().model();
    // On the fused kernels, which bf16 unit and SIMD tier ran: they set the speed printed below.
    let runs_on = match model.kernels() {
        dcpt_model::Kernels::Fused => format!(" (on {})", model.precision().runs_on()),
        dcpt_model::Kernels::Candle => String::new(),
    };
    println!(
        "device: {}{}, kernels: {}, precision: {}{runs_on}",
        args.compute.device_spec(),
        cpu_named(args.compute.device_spec()),
        model.kernels(),
        model.precision()
    );
    println!("parameters: {} (prompt {})", counts.total, counts.prompt);
    println!(
        "FLOPs per forward: {:.2} G ({:.2} GMACs)",
        cost.flops() as f64 / 1e9,
        cost.macs() as f64 / 1e9
    );
    println!(
        "tracker step (crop + forward + map back): median {:.2} ms over {} runs = {:.1} fps",
        median_step * 1e3,
        args.runs,
        1.0 / median_step
    );
    Ok(())
}

/// ` (CPU model, N threads)` after a CPU device, so that the times printed beside it say what produced them.
pub(crate) fn cpu_named(device: &str) -> String {
    if device != "cpu" {
        return String::new();
    }
    let threads = dcpt_model::cpu_threads();
    match dcpt_model::cpu_model() {
        Some(model) => format!(" ({model}, {threads} threads)"),
        None => format!(" ({threads} threads)"),
    }
}
