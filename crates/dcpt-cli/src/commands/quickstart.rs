//! `dcpt quickstart`: the whole method on a fresh machine with no datasets and no weights. Every step is an
//! ordinary `dcpt` command, printed before it runs and parsed by the same command-line parser, so what the user
//! sees is exactly what ran and can be rerun on real data.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::{Args, Parser};

/// The tiny model of `configs/tiny.toml`, embedded so the quickstart runs from any folder.
const TINY_CONFIG: &str = include_str!("../../../../configs/tiny.toml");

/// Published numbers (SPEC §9), printed for context beside the synthetic ones.
const PAPER_UAVDARK135: [(&str, f64, f64); 2] = [("Base", 55.07, 66.23), ("DCPT", 57.74, 70.26)];

#[derive(Args)]
pub struct QuickstartArgs {
    /// Everything (data, runs, results, plots) goes under this folder; rerunning skips finished steps.
    #[arg(long, default_value = "quickstart")]
    pub out: PathBuf,
    /// Training time budget in minutes, split 2:1 between the foundation and the prompt stage. The data
    /// generation and the four evaluations come on top (about two minutes on two cores).
    #[arg(long, default_value_t = 10.0)]
    pub minutes: f64,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Every step at a few frames and a few training pairs: for tests of the plumbing, not for numbers.
    #[arg(long, hide = true)]
    pub smoke: bool,
}

/// Sequences and frames of each generated set.
struct DataSizes {
    videos: (&'static str, &'static str),
    images: (&'static str, &'static str),
    benchmark: (&'static str, &'static str),
}

const FULL: DataSizes = DataSizes {
    videos: ("32", "60"),
    images: ("24", "60"),
    benchmark: ("10", "80"),
};
const SMOKE: DataSizes = DataSizes {
    videos: ("3", "24"),
    images: ("2", "20"),
    benchmark: ("2", "10"),
};

/// Pairs a second the tiny config trains at on two cores (measured in release builds); used to turn the time
/// budget into a number of pairs, so a slower machine takes longer rather than learning less.
const FOUNDATION_PAIRS_PER_SECOND: f64 = 150.0;
const PROMPT_PAIRS_PER_SECOND: f64 = 170.0;
const EPOCHS: usize = 4;

struct Steps {
    total: usize,
    done: usize,
    started: Instant,
}

impl Steps {
    fn run(
        &mut self,
        what: &str,
        argv: &[String],
        skip_because: Option<&str>,
    ) -> anyhow::Result<()> {
        self.done += 1;
        let elapsed = self.started.elapsed().as_secs_f64() / 60.0;
        eprintln!("\n[{}/{}  {elapsed:4.1} min] {what}", self.done, self.total);
        eprintln!("  $ dcpt {}", shell_words(argv));
        if let Some(reason) = skip_because {
            eprintln!("  (skipped: {reason})");
            return Ok(());
        }
        let cli = crate::Cli::try_parse_from(
            std::iter::once("dcpt".to_string()).chain(argv.iter().cloned()),
        )
        .map_err(|e| anyhow::anyhow!("quickstart built a command the parser rejects: {e}"))?;
        crate::run(cli.command).with_context(|| format!("quickstart step {}: {what}", self.done))
    }
}

fn shell_words(argv: &[String]) -> String {
    argv.iter()
        .map(|a| {
            if a.contains(' ') {
                format!("'{a}'")
            } else {
                a.clone()
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

fn args(list: &[&str]) -> Vec<String> {
    list.iter().map(|a| a.to_string()).collect()
}

fn non_empty_dir(p: &Path) -> bool {
    std::fs::read_dir(p)
        .map(|mut d| d.next().is_some())
        .unwrap_or(false)
}

/// Round a pair count to whole batches of 32.
fn pairs(minutes: f64, per_second: f64) -> usize {
    let n = (minutes * 60.0 * per_second / EPOCHS as f64) as usize;
    (n / 32).max(2) * 32
}

struct Scores {
    success: f64,
    precision: f64,
    norm_precision: f64,
}

fn read_scores(json: &Path, tracker: &str) -> anyhow::Result<Scores> {
    let text =
        std::fs::read_to_string(json).with_context(|| format!("reading {}", json.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", json.display()))?;
    let t = &v["trackers"][tracker];
    let get = |k: &str| {
        t[k].as_f64()
            .with_context(|| format!("{}: no `{k}` for tracker `{tracker}`", json.display()))
    };
    Ok(Scores {
        success: get("success_auc")?,
        precision: get("precision_20px")?,
        norm_precision: get("norm_precision_0.2")?,
    })
}

pub fn run(a: QuickstartArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.minutes > 0.0, "--minutes must be positive");
    let out = a.out.clone();
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let config = out.join("configs/tiny.toml");
    std::fs::create_dir_all(out.join("configs"))?;
    std::fs::write(&config, TINY_CONFIG)
        .with_context(|| format!("writing {}", config.display()))?;

    let data = out.join("data");
    let day_videos = data.join("day-got10k");
    let night_videos = data.join("night-got10k");
    let night_images = data.join("night-bdd100k");
    let bench_night = data.join("uavdark135-night");
    let bench_day = data.join("uavdark135-day");
    let foundation = out.join("runs/foundation");
    let prompt = out.join("runs/prompt");
    let results_night = out.join("results/night");
    let results_day = out.join("results/day");
    let seed = a.seed;
    let seed_str = |k: u64| (seed * 1000 + k).to_string();
    let (sizes, foundation_pairs, prompt_pairs, epochs) = if a.smoke {
        (&SMOKE, 64, 64, 1)
    } else {
        (
            &FULL,
            pairs(a.minutes * 2.0 / 3.0, FOUNDATION_PAIRS_PER_SECOND),
            pairs(a.minutes / 3.0, PROMPT_PAIRS_PER_SECOND),
            EPOCHS,
        )
    };

    let mut steps = Steps {
        total: 14,
        done: 0,
        started: Instant::now(),
    };
    eprintln!(
        "dcpt quickstart in {}: synthetic day and night data, the tiny model ({}), about {:.0} min of training",
        out.display(),
        s(&config),
        a.minutes
    );

    let exists = |p: &Path| non_empty_dir(p).then_some("already generated");
    let synth = |format: &str, dir: &Path, night: bool, sequences: &str, frames: &str, k: u64| {
        let mut v = args(&["data", "synth", "--format", format, "--out"]);
        v.push(s(dir));
        if night {
            v.push("--night".into());
        }
        v.extend(args(&[
            "--sequences",
            sequences,
            "--frames",
            frames,
            "--seed",
        ]));
        v.push(seed_str(k));
        v.push("--quiet".into());
        v
    };
    steps.run(
        "day training videos (GOT-10k format)",
        &synth(
            "got10k",
            &day_videos,
            false,
            sizes.videos.0,
            sizes.videos.1,
            1,
        ),
        exists(&day_videos),
    )?;
    steps.run(
        "night training videos (GOT-10k format, standing in for SHIFT-Night)",
        &synth(
            "got10k",
            &night_videos,
            true,
            sizes.videos.0,
            sizes.videos.1,
            2,
        ),
        exists(&night_videos),
    )?;
    steps.run(
        "night training images (BDD100K format, timeofday=night)",
        &synth(
            "bdd100k-night",
            &night_images,
            true,
            sizes.images.0,
            sizes.images.1,
            3,
        ),
        exists(&night_images),
    )?;
    steps.run(
        "night benchmark, unseen scenes (UAVDark135 format)",
        &synth(
            "uavdark135",
            &bench_night,
            true,
            sizes.benchmark.0,
            sizes.benchmark.1,
            4,
        ),
        exists(&bench_night),
    )?;
    steps.run(
        "the same benchmark scenes by day",
        &synth(
            "uavdark135",
            &bench_day,
            false,
            sizes.benchmark.0,
            sizes.benchmark.1,
            4,
        ),
        exists(&bench_day),
    )?;

    let foundation_weights = foundation.join("weights.safetensors");
    let mut train_f = args(&["train", "--stage", "foundation", "--config"]);
    train_f.push(s(&config));
    train_f.push("--data".into());
    train_f.push(format!("got10k={}:1", s(&day_videos)));
    train_f.extend(args(&["--from-scratch", "--out"]));
    train_f.push(s(&foundation));
    train_f.extend(args(&[
        "--epochs",
        &epochs.to_string(),
        "--samples-per-epoch",
        &foundation_pairs.to_string(),
    ]));
    train_f.extend(args(&["--seed", &seed_str(5), "--log-plain"]));
    let (what, argv, skip) = train_step(
        "train the tiny foundation (base tracker) on day data",
        train_f,
        &foundation,
        &foundation_weights,
    );
    steps.run(what, &argv, skip)?;
    ensure_trained(&foundation_weights)?;

    let eval = |bench: &Path, weights: &Path, cfg: &Path, name: &str, results: &Path| {
        let mut v = args(&["eval", "--bench", "uavdark135", "--data-root"]);
        v.push(s(bench));
        v.push("--weights".into());
        v.push(s(weights));
        v.push("--config".into());
        v.push(s(cfg));
        v.extend(args(&["--name", name, "--out"]));
        v.push(s(results));
        v.push("--quiet".into());
        v
    };
    let foundation_cfg = foundation.join("config.toml");
    steps.run(
        "Base on the night benchmark",
        &eval(
            &bench_night,
            &foundation_weights,
            &foundation_cfg,
            "Base",
            &results_night,
        ),
        None,
    )?;
    steps.run(
        "Base on the day benchmark",
        &eval(
            &bench_day,
            &foundation_weights,
            &foundation_cfg,
            "Base",
            &results_day,
        ),
        None,
    )?;

    let prompt_weights = prompt.join("weights.safetensors");
    let mut train_p = args(&["train", "--stage", "prompt", "--config"]);
    train_p.push(s(&config));
    train_p.push("--foundation".into());
    train_p.push(s(&foundation_weights));
    // Night and day mixed as the authors do (night sets 4 each, day sets 1): prompts tuned on night alone
    // forget the day.
    for (format, dir, ratio) in [
        ("bdd100k-night", &night_images, 4),
        ("got10k", &night_videos, 4),
        ("got10k", &day_videos, 1),
    ] {
        train_p.push("--data".into());
        train_p.push(format!("{format}={}:{ratio}", s(dir)));
    }
    train_p.push("--out".into());
    train_p.push(s(&prompt));
    train_p.extend(args(&[
        "--epochs",
        &epochs.to_string(),
        "--samples-per-epoch",
        &prompt_pairs.to_string(),
    ]));
    train_p.extend(args(&["--seed", &seed_str(6), "--log-plain"]));
    let (what, argv, skip) = train_step(
        "train the prompt stage (foundation frozen) on night + day data",
        train_p,
        &prompt,
        &prompt_weights,
    );
    steps.run(what, &argv, skip)?;
    ensure_trained(&prompt_weights)?;

    let prompt_cfg = prompt.join("config.toml");
    steps.run(
        "DCPT on the night benchmark",
        &eval(
            &bench_night,
            &prompt_weights,
            &prompt_cfg,
            "DCPT",
            &results_night,
        ),
        None,
    )?;
    steps.run(
        "DCPT on the day benchmark",
        &eval(
            &bench_day,
            &prompt_weights,
            &prompt_cfg,
            "DCPT",
            &results_day,
        ),
        None,
    )?;

    for (what, bench, results) in [
        ("score night", &bench_night, &results_night),
        ("score day", &bench_day, &results_day),
    ] {
        let mut v = args(&["score", "--bench", "uavdark135", "--data-root"]);
        v.push(s(bench));
        v.push("--results".into());
        v.push(s(results));
        v.extend(args(&["--trackers", "Base,DCPT", "--json"]));
        v.push(s(&results.join("scores.json")));
        v.push("--markdown".into());
        v.push(s(&results.join("scores.md")));
        v.push("--plots".into());
        v.push(s(&results.join("plots")));
        steps.run(what, &v, None)?;
    }

    let night = [
        read_scores(&results_night.join("scores.json"), "Base")?,
        read_scores(&results_night.join("scores.json"), "DCPT")?,
    ];
    let day = [
        read_scores(&results_day.join("scores.json"), "Base")?,
        read_scores(&results_day.join("scores.json"), "DCPT")?,
    ];
    let mut table = String::new();
    table.push_str("| tracker | night success | night precision | night norm. prec. | day success | day precision | day norm. prec. | paper UAVDark135 success / precision |\n");
    table.push_str("|---|---|---|---|---|---|---|---|\n");
    for (i, (name, paper_s, paper_p)) in PAPER_UAVDARK135.iter().enumerate() {
        table.push_str(&format!(
            "| {name} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {paper_s:.2} / {paper_p:.2} |\n",
            night[i].success, night[i].precision, night[i].norm_precision, day[i].success, day[i].precision, day[i].norm_precision
        ));
    }
    let summary = out.join("summary.md");
    let note = format!(
        "Synthetic benchmark (10 unseen scenes, night and day renderings of the same scenes), tiny model, {:.0} min of \
         CPU training; the paper's numbers are for DCPT-B on the real UAVDark135 and are context, not a target.\n\n",
        a.minutes
    );
    dcpt_eval::results::write_atomic(&summary, format!("{note}{table}").as_bytes())
        .with_context(|| format!("writing {}", summary.display()))?;
    println!("\n{note}{table}");
    println!(
        "night gap closed by the prompts: Base {:.2} -> DCPT {:.2} success at night (day: {:.2} -> {:.2})",
        night[0].success, night[1].success, day[0].success, day[1].success
    );
    println!(
        "plots: {} and {}; summary: {}; total {:.1} min",
        s(&results_night.join("plots")),
        s(&results_day.join("plots")),
        s(&summary),
        steps.started.elapsed().as_secs_f64() / 60.0
    );
    Ok(())
}

/// After a training step: its final weights, or (interrupted with Ctrl-C) a clear stop.
fn ensure_trained(weights: &Path) -> anyhow::Result<()> {
    if weights.exists() {
        return Ok(());
    }
    anyhow::bail!(
        "training stopped before writing {} (interrupted?); run the same `dcpt quickstart` again to resume it",
        weights.display()
    )
}

/// A training step is skipped when its final weights exist and resumed when its run folder has a checkpoint.
fn train_step<'a>(
    what: &'a str,
    argv: Vec<String>,
    run_dir: &Path,
    weights: &Path,
) -> (&'a str, Vec<String>, Option<&'static str>) {
    if weights.exists() {
        return (what, argv, Some("already trained"));
    }
    // A folder whose run never reached a checkpoint is started again rather than resumed.
    let has_checkpoint = dcpt_train::trainer::latest_checkpoint(run_dir).is_ok_and(|c| c.is_some());
    if run_dir.join("run.json").exists() && has_checkpoint {
        let mut resume = args(&["train", "--resume"]);
        resume.push(s(run_dir));
        resume.push("--log-plain".into());
        return (what, resume, None);
    }
    (what, argv, None)
}
