//! `dcpt quickstart`: the whole method on a fresh machine with no datasets and no weights. Every step is an
//! ordinary `dcpt` command, printed before it runs and parsed by the same command-line parser, so what the user
//! sees is exactly what ran and can be rerun on real data.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use clap::{Args, Parser};
use dcpt_data::synth::{NightModel, Scenes};

/// The tiny model of `configs/tiny.toml`, embedded so the quickstart runs from any folder.
const TINY_CONFIG: &str = include_str!("../../../../configs/tiny.toml");

/// Published numbers (SPEC §9), printed for context beside the synthetic ones.
const PAPER_UAVDARK135: [(&str, f64, f64); 2] = [("Base", 55.07, 66.23), ("DCPT", 57.74, 70.26)];

/// The paper's ablation (SPEC §9): success on UAVDark135 and DarkTrack2021.
const PAPER_ABLATION_BASE: (f64, f64) = (55.07, 49.05);

/// A prompted tracker of the quickstart: the prompt stage trained with one of the configs of the paper's
/// ablation (`configs/ablation/`), which differ from `configs/tiny.toml` only in their prompt switches.
struct Variant {
    name: &'static str,
    /// The ablation table's row label.
    row: &'static str,
    /// The config's file name (written under `<out>/configs/`) and its text, embedded so the quickstart runs
    /// from any folder.
    config_file: &'static str,
    config: &'static str,
    /// Run folder under `<out>/runs/`.
    run_dir: &'static str,
    paper_success: (f64, f64),
}

/// The full DCPT first: it is trained first, so the quickstart's own table is ready before the ablation rows;
/// without `--ablation` only it is trained. The ablation table lists them in the paper's order.
const VARIANTS: [Variant; 3] = [
    Variant {
        name: "DCPT",
        row: "+DCP +GFA_pp +GFA_pb (DCPT)",
        config_file: "tiny.toml",
        config: TINY_CONFIG,
        run_dir: "prompt",
        paper_success: (57.74, 53.98),
    },
    Variant {
        name: "Base+DCP",
        row: "+DCP",
        config_file: "tiny-dcp.toml",
        config: include_str!("../../../../configs/ablation/tiny-dcp.toml"),
        run_dir: "prompt-dcp",
        paper_success: (57.02, 52.02),
    },
    Variant {
        name: "Base+DCP+GFA_pp",
        row: "+DCP +GFA_pp",
        config_file: "tiny-dcp-gfapp.toml",
        config: include_str!("../../../../configs/ablation/tiny-dcp-gfapp.toml"),
        run_dir: "prompt-dcp-gfapp",
        paper_success: (57.51, 53.44),
    },
];
const ABLATION_ORDER: [usize; 3] = [1, 2, 0];

#[derive(Args)]
pub struct QuickstartArgs {
    /// Everything (data, runs, results, plots) goes under this folder; rerunning skips finished steps.
    #[arg(long, default_value = "quickstart")]
    pub out: PathBuf,
    /// Training budget: each minute of it is a fixed number of training pairs per stage (see below), so every
    /// machine trains the same models and a slower one takes longer. The default 10 trains for about 11.5 min on a
    /// 2-core AMD EPYC Zen 3 (4.3 min the foundation, 7.2 the prompt stage); the data generation and the four
    /// evaluations come on top (about two minutes).
    #[arg(long, default_value_t = 10.0)]
    pub minutes: f64,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Also train the paper's ablation rows (prompts without the gates, and with the prompt-prompt gate only)
    /// and print the ablation table beside the paper's; adds two more prompt stages (about 14 min on a 2-core AMD
    /// EPYC Zen 3).
    #[arg(long)]
    pub ablation: bool,
    /// Scene style of the training sets: patterns, photo-like, photos or mixed (see `dcpt data synth --help`).
    /// The benchmark takes the same style, except that `mixed` is benchmarked on its patterns scenes (the
    /// photographs' half is checked on real photographs by `scripts/photo_benchmark.py`).
    #[arg(long, default_value_t = Scenes::Mixed)]
    pub scenes: Scenes,
    /// Night model of the training sets' night frames: simple, camera or mixed (see `dcpt data synth --help`).
    /// The benchmark takes the same, except that `mixed` is benchmarked under the simple night.
    #[arg(long = "night-model", visible_alias = "night", default_value_t = NightModel::Mixed)]
    pub night_model: NightModel,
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

/// Many short training scenes rather than a few long ones: with 32 scenes of 60 frames the tiny foundation
/// learned its 32 targets (76 success on its own training scenes, 27 on unseen ones) instead of matching the
/// template; 600 scenes of 20 frames cost the same to train on and are cheap to generate.
const FULL: DataSizes = DataSizes {
    videos: ("600", "20"),
    images: ("120", "60"),
    benchmark: ("10", "80"),
};
const SMOKE: DataSizes = DataSizes {
    videos: ("3", "24"),
    images: ("2", "20"),
    benchmark: ("2", "10"),
};

/// Training pairs per minute of `--minutes`, per stage. The foundation's are those of every earlier release
/// (60k pairs in the default budget). The prompt stage's are four times the earlier releases' (84k instead of
/// 21k): on 384 real-photograph sequences at night (`scripts/photo_benchmark.py --sequences 384 --seed 27`, the
/// same foundation) DCPT's gain over Base went from +8.05 and +5.86 (two prompt-stage seeds) at 21k pairs to
/// +8.78 and +7.83 at 42k and +9.92 and +10.31 at 84k (+9.63 with a third seed; all with the 4:4:1 night mix of
/// then), and on the generated benchmark at night from 54.0 and 46.7 to 62.0 and 60.3, the day kept within 3
/// points of Base (NOTES.md, 2026-12-22).
const FOUNDATION_PAIRS_PER_BUDGET_MINUTE: f64 = 6000.0;
const PROMPT_PAIRS_PER_BUDGET_MINUTE: f64 = 8400.0;
/// Pairs a second the tiny config trains at on two cores (release build, AMD EPYC Zen 3, 2026-12-22: the
/// quickstart's foundation took 4.3 min for its 60k pairs, the prompt stage 7.2 for 84k), for the printed
/// estimate of the training time.
const FOUNDATION_PAIRS_PER_SECOND: f64 = 235.0;
const PROMPT_PAIRS_PER_SECOND: f64 = 195.0;
const EPOCHS: usize = 4;
/// The prompt stage's learning rate, twice the config's: its fresh prompt blocks have only a few hundred steps.
/// At the same pairs the quickstart's DCPT went from 44.1 to 57.4 success at night on its benchmark (and 38.9
/// to 39.5 on real photographs at night; NOTES.md, 2026-12-17).
const PROMPT_LR: &str = "2e-3";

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

/// Estimated training time in minutes at the measured rates: the foundation and `prompt_stages` prompt stages.
fn training_minutes(foundation_pairs: usize, prompt_pairs: usize, prompt_stages: usize) -> f64 {
    let seconds = (foundation_pairs * EPOCHS) as f64 / FOUNDATION_PAIRS_PER_SECOND
        + (prompt_stages * prompt_pairs * EPOCHS) as f64 / PROMPT_PAIRS_PER_SECOND;
    seconds / 60.0
}

/// Pairs per epoch for a budget: whole batches of 32.
fn pairs(minutes: f64, per_minute: f64) -> usize {
    let n = (minutes * per_minute / EPOCHS as f64) as usize;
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

/// The options that shape a quickstart's data and models, kept in its folder: a rerun resumes only what they
/// made (`--ablation` only adds rows, so it is not among them).
fn options_record(a: &QuickstartArgs) -> serde_json::Value {
    serde_json::json!({
        "minutes": a.minutes,
        "seed": a.seed,
        "scenes": a.scenes.to_string(),
        "night_model": a.night_model.to_string(),
        "smoke": a.smoke,
    })
}

/// A rerun into a quickstart's folder must ask for what that folder holds: its steps are skipped as done, and the
/// summary would describe options its models were not made with.
fn check_same_options(out: &Path, a: &QuickstartArgs) -> anyhow::Result<()> {
    let path = out.join("quickstart.json");
    let wanted = options_record(a);
    match std::fs::read_to_string(&path) {
        Ok(text) => {
            let found: serde_json::Value = serde_json::from_str(&text).with_context(|| {
                format!("{}: not a quickstart's options record", path.display())
            })?;
            if found != wanted {
                bail!(
                    "{} holds a quickstart made with other options ({found}; asked: {wanted}); rerun with those \
                     options to resume it, or choose another --out",
                    out.display()
                );
            }
            Ok(())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            dcpt_io::write_atomic(&path, wanted.to_string().as_bytes())
                .with_context(|| format!("writing {}", path.display()))
        }
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

pub fn run(a: QuickstartArgs) -> anyhow::Result<()> {
    // A day of training is past any use of the tiny model, and keeps the pair counts far from overflowing.
    anyhow::ensure!(
        a.minutes > 0.0 && a.minutes <= 1440.0,
        "--minutes must be a positive number of minutes, at most 1440 (a day); got {}",
        a.minutes
    );
    let out = a.out.clone();
    dcpt_io::create_dir_all(out.join("configs"))
        .with_context(|| format!("creating {}", out.join("configs").display()))?;
    check_same_options(&out, &a)?;
    let variants: Vec<&Variant> = if a.ablation {
        VARIANTS.iter().collect()
    } else {
        VARIANTS[..1].iter().collect()
    };
    for v in &variants {
        let path = out.join("configs").join(v.config_file);
        dcpt_io::write_atomic(&path, v.config.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let config = out.join("configs/tiny.toml");

    let data = out.join("data");
    let day_videos = data.join("day-got10k");
    let night_videos = data.join("night-got10k");
    let night_images = data.join("night-bdd100k");
    let bench_night = data.join("uavdark135-night");
    let bench_day = data.join("uavdark135-day");
    let foundation = out.join("runs/foundation");
    let results_night = out.join("results/night");
    let results_day = out.join("results/day");
    let seed = a.seed;
    let seed_str = |k: u64| (seed * 1000 + k).to_string();
    let (sizes, foundation_pairs, prompt_pairs, epochs) = if a.smoke {
        (&SMOKE, 64, 64, 1)
    } else {
        (
            &FULL,
            pairs(a.minutes, FOUNDATION_PAIRS_PER_BUDGET_MINUTE),
            pairs(a.minutes, PROMPT_PAIRS_PER_BUDGET_MINUTE),
            EPOCHS,
        )
    };

    let estimated_training = training_minutes(foundation_pairs, prompt_pairs, variants.len());

    let mut steps = Steps {
        // Data (5), foundation and its two evaluations (3), per prompted variant the same (3), scores (2), render.
        total: 5 + 3 + 3 * variants.len() + 2 + 1,
        done: 0,
        started: Instant::now(),
    };
    eprintln!(
        "dcpt quickstart in {}: generated day and night data ({} scenes, {} night), the tiny model ({}), about {:.0} \
         min of training{}",
        out.display(),
        a.scenes,
        a.night_model,
        s(&config),
        estimated_training,
        if a.ablation { " (with the ablation rows)" } else { "" }
    );

    let exists = |p: &Path| non_empty_dir(p).then_some("already generated");
    let (bench_scenes, bench_night_model) = benchmark_style(a.scenes, a.night_model);
    let synth = |format: &str, dir: &Path, night: bool, sequences: &str, frames: &str, k: u64| {
        let mut v = args(&["data", "synth", "--format", format, "--out"]);
        v.push(s(dir));
        if night {
            v.push("--night".into());
        }
        let (scenes, night_model) = if format == "uavdark135" {
            (bench_scenes, bench_night_model)
        } else {
            (a.scenes, a.night_model)
        };
        v.extend(args(&[
            "--scenes",
            scenes.name(),
            "--night-model",
            night_model.name(),
        ]));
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
    let data_steps = [
        (
            "day training videos (GOT-10k format)",
            "got10k",
            &day_videos,
            false,
            sizes.videos,
            1,
        ),
        (
            "night training videos (GOT-10k format, standing in for SHIFT-Night)",
            "got10k",
            &night_videos,
            true,
            sizes.videos,
            2,
        ),
        (
            "night training images (BDD100K format, timeofday=night)",
            "bdd100k-night",
            &night_images,
            true,
            sizes.images,
            3,
        ),
        (
            "night benchmark, unseen scenes (UAVDark135 format)",
            "uavdark135",
            &bench_night,
            true,
            sizes.benchmark,
            4,
        ),
        (
            "the same benchmark scenes by day",
            "uavdark135",
            &bench_day,
            false,
            sizes.benchmark,
            4,
        ),
    ];
    for (what, format, dir, night, (sequences, frames), k) in data_steps {
        steps.run(
            what,
            &synth(format, dir, night, sequences, frames, k),
            exists(dir),
        )?;
    }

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
    train_f.extend(args(&[
        "--seed",
        &seed_str(5),
        "--precision",
        PRECISION,
        "--log-plain",
    ]));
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
        v.extend(args(&["--name", name, "--precision", PRECISION, "--out"]));
        v.push(s(results));
        v.push("--quiet".into());
        v
    };
    let eval_both = |steps: &mut Steps, name: &str, run_dir: &Path| -> anyhow::Result<()> {
        let weights = run_dir.join("weights.safetensors");
        let cfg = run_dir.join("config.toml");
        for (when, bench, results) in [
            ("night", &bench_night, &results_night),
            ("day", &bench_day, &results_day),
        ] {
            steps.run(
                &format!("{name} on the {when} benchmark"),
                &eval(bench, &weights, &cfg, name, results),
                None,
            )?;
        }
        Ok(())
    };
    eval_both(&mut steps, "Base", &foundation)?;

    for v in &variants {
        let run_dir = out.join("runs").join(v.run_dir);
        let weights = run_dir.join("weights.safetensors");
        let mut train_p = args(&["train", "--stage", "prompt", "--config"]);
        train_p.push(s(&out.join("configs").join(v.config_file)));
        train_p.push("--foundation".into());
        train_p.push(s(&foundation_weights));
        // Night and day mixed, as the authors do: prompts tuned on night alone forget the day. Of the night, three
        // quarters are the night videos and one quarter the BDD100K-format stills (before, 4:4 after the authors:
        // half each). Same foundation and data on 384 real-photograph sequences at night, three
        // prompt-stage seeds each on a Zen 3 class CPU: DCPT's gain over Base +10.09, +10.62, +11.94 (mean
        // 10.88) against 4:4's +9.92, +10.31, +9.63 (mean 9.95), and on a Zen 5 +11.20, +11.83, +11.84 (mean
        // 11.62) against 10.87, the generated table's targets held at every seed (NOTES.md, eighteenth session).
        // A likely reason, not tested: a still's template and search come from the same frame, so its pairs
        // teach no motion or change of view, which the videos do.
        for (format, dir, ratio) in [
            ("bdd100k-night", &night_images, 2),
            ("got10k", &night_videos, 6),
            ("got10k", &day_videos, 1),
        ] {
            train_p.push("--data".into());
            train_p.push(format!("{format}={}:{ratio}", s(dir)));
        }
        train_p.push("--out".into());
        train_p.push(s(&run_dir));
        train_p.extend(args(&[
            "--epochs",
            &epochs.to_string(),
            "--samples-per-epoch",
            &prompt_pairs.to_string(),
        ]));
        // The same seed for every variant: the rows differ only in their switches.
        train_p.extend(args(&[
            "--lr",
            PROMPT_LR,
            "--seed",
            &seed_str(6),
            "--precision",
            PRECISION,
            "--log-plain",
        ]));
        let what = format!(
            "train the prompt stage of {} (foundation frozen) on night + day data",
            v.name
        );
        let (what, argv, skip) = train_step(&what, train_p, &run_dir, &weights);
        steps.run(what, &argv, skip)?;
        ensure_trained(&weights)?;
        eval_both(&mut steps, v.name, &run_dir)?;
    }

    let trackers: Vec<&str> = std::iter::once("Base")
        .chain(variants.iter().map(|v| v.name))
        .collect();
    for (what, bench, results) in [
        ("score night", &bench_night, &results_night),
        ("score day", &bench_day, &results_day),
    ] {
        let mut v = args(&["score", "--bench", "uavdark135", "--data-root"]);
        v.push(s(bench));
        v.push("--results".into());
        v.push(s(results));
        v.push("--trackers".into());
        v.push(trackers.join(","));
        v.push("--json".into());
        v.push(s(&results.join("scores.json")));
        v.push("--markdown".into());
        v.push(s(&results.join("scores.md")));
        v.push("--plots".into());
        v.push(s(&results.join("plots")));
        steps.run(what, &v, None)?;
    }

    let video = out.join("night-side-by-side.gif");
    let still = out.join("night-side-by-side.png");
    let mut render = args(&["render", "--bench", "uavdark135", "--data-root"]);
    render.push(s(&bench_night));
    render.push("--results".into());
    render.push(s(&results_night));
    render.extend(args(&["--trackers", "Base,DCPT", "--out"]));
    render.push(s(&video));
    render.push("--still".into());
    render.push(s(&still));
    steps.run(
        "Base and DCPT side by side on the night sequence where they differ most",
        &render,
        None,
    )?;

    let read = |results: &Path, tracker: &str| read_scores(&results.join("scores.json"), tracker);
    let mut table = String::new();
    table.push_str("| tracker | night success | night precision | night norm. prec. | day success | day precision | day norm. prec. | paper UAVDark135 success / precision |\n");
    table.push_str("|---|---|---|---|---|---|---|---|\n");
    let mut base_and_dcpt = Vec::new();
    for (name, paper_s, paper_p) in PAPER_UAVDARK135 {
        let (n, d) = (read(&results_night, name)?, read(&results_day, name)?);
        table.push_str(&format!(
            "| {name} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {paper_s:.2} / {paper_p:.2} |\n",
            n.success, n.precision, n.norm_precision, d.success, d.precision, d.norm_precision
        ));
        base_and_dcpt.push((n.success, d.success));
    }
    if a.ablation {
        table.push_str(
            "\nAblation (success; the paper's rows are DCPT-B on UAVDark135 / DarkTrack2021):\n\n",
        );
        table.push_str(
            "| row | night success | day success | paper UAVDark135 | paper DarkTrack2021 |\n",
        );
        table.push_str("|---|---|---|---|---|\n");
        let rows = std::iter::once(("Base", "Base", PAPER_ABLATION_BASE)).chain(
            ABLATION_ORDER
                .iter()
                .map(|&i| (VARIANTS[i].row, VARIANTS[i].name, VARIANTS[i].paper_success)),
        );
        for (row, name, (paper_uav, paper_dark)) in rows {
            let (n, d) = (read(&results_night, name)?, read(&results_day, name)?);
            table.push_str(&format!(
                "| {row} | {:.2} | {:.2} | {paper_uav:.2} | {paper_dark:.2} |\n",
                n.success, d.success
            ));
        }
    }
    let summary = out.join("summary.md");
    let sizes_note = format!(
        "{} unseen {bench_scenes} scenes of {} frames, {bench_night_model} night and day renderings of the same \
         scenes; trained on {} scenes and {} nights",
        sizes.benchmark.0, sizes.benchmark.1, a.scenes, a.night_model
    );
    let note = format!(
        "Synthetic benchmark ({sizes_note}), tiny model, a {}-minute training budget (sized to about {:.0} min of \
         training on a 2-core AMD EPYC Zen 3, where it was measured); the paper's numbers are for DCPT-B on the real benchmarks and are context, \
         not a target.\n\n",
        a.minutes,
        estimated_training
    );
    let elapsed = steps.started.elapsed().as_secs_f64() / 60.0;
    let footer = format!(
        "\nSide by side at night: {} (still frame: {}). This run took {elapsed:.1} min on {}.\n",
        s(&video),
        s(&still),
        dcpt_model::cpu_model().unwrap_or_else(|| "a CPU that gives no model name".into())
    );
    dcpt_io::write_atomic(&summary, format!("{note}{table}{footer}").as_bytes())
        .with_context(|| format!("writing {}", summary.display()))?;
    println!("\n{note}{table}");
    let [(base_night, base_day), (dcpt_night, dcpt_day)] = base_and_dcpt[..] else {
        unreachable!("two rows: Base and DCPT");
    };
    println!(
        "night gap closed by the prompts: Base {base_night:.2} -> DCPT {dcpt_night:.2} success at night (day: \
         {base_day:.2} -> {dcpt_day:.2})"
    );
    println!(
        "plots: {} and {}; side by side: {}; summary: {}; total {elapsed:.1} min",
        s(&results_night.join("plots")),
        s(&results_day.join("plots")),
        s(&video),
        s(&summary),
    );
    Ok(())
}

/// The scene style and night model of the benchmark for training data of `scenes` and `night`: the same,
/// except that a mixed choice is benchmarked on its first part, patterns scenes under the simple night: the
/// benchmark the quickstart's table has always been measured on, so its numbers stay comparable. (The
/// photographs' half is measured on real photographs by `scripts/photo_benchmark.py`; the generated scenes over
/// held-out photographs are harder than those: NOTES.md.)
fn benchmark_style(scenes: Scenes, night: NightModel) -> (Scenes, NightModel) {
    (
        match scenes {
            Scenes::Mixed => Scenes::Patterns,
            other => other,
        },
        match night {
            NightModel::Mixed => NightModel::Simple,
            other => other,
        },
    )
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

/// The quickstart trains and tracks in fp32 on every CPU, although `auto` (bf16 on AMX; on other AVX2 CPUs
/// int8-bf16 or int8 for tracking, and bf16 for training where AVX512_BF16 runs) is the default elsewhere: the tiny model
/// trained no faster in bf16 (on AMX), its four evaluations take about a
/// minute, and on its 10 sequences bf16 changes which ones are kept (DCPT night success 49.4 fp32, 65.7 bf16,
/// where thousands of such scenes show no shift: NOTES.md), so the printed table would depend on the CPU it
/// ran on.
const PRECISION: &str = "fp32";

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

#[cfg(test)]
mod tests {
    use super::*;
    use dcpt_model::{DcptConfig, PromptConfig};

    fn parse(text: &str, origin: &str) -> DcptConfig {
        DcptConfig::from_toml_str(text, Path::new(origin)).unwrap()
    }

    /// Each ablation config is its base config with the row's prompt switches, and nothing else changed: the
    /// rows differ only in what the paper's ablation varies.
    #[test]
    fn ablation_configs_differ_from_their_base_only_in_the_row_switches() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let rows = [("dcp", false, false), ("dcp-gfapp", true, false)];
        for base in ["tiny", "dcpt-vitb-256"] {
            let base_cfg = parse(
                &std::fs::read_to_string(root.join(format!("{base}.toml"))).unwrap(),
                base,
            );
            for (suffix, gfa_pp, gfa_pb) in rows {
                let file = root.join(format!("ablation/{base}-{suffix}.toml"));
                let cfg = parse(&std::fs::read_to_string(&file).unwrap(), suffix);
                let prompt = PromptConfig {
                    dcp: true,
                    gfa_pp,
                    gfa_pb,
                };
                assert_eq!(cfg.model.prompt, prompt, "{}", file.display());
                let mut expected = base_cfg.clone();
                expected.model.prompt = prompt;
                assert_eq!(cfg, expected, "{}", file.display());
            }
        }
    }

    #[test]
    fn the_quickstart_variants_are_the_ablation_files() {
        let switches = |v: &Variant| {
            let p = parse(v.config, v.config_file).model.prompt;
            (p.dcp, p.gfa_pp, p.gfa_pb)
        };
        assert_eq!(VARIANTS[0].config, TINY_CONFIG);
        assert_eq!(switches(&VARIANTS[0]), (true, true, true));
        assert_eq!(switches(&VARIANTS[1]), (true, false, false));
        assert_eq!(switches(&VARIANTS[2]), (true, true, false));
    }
}
