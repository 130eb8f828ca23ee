//! Both stages on generated data in the real on-disk formats, through dcpt-data's loader: a short tiny-config
//! foundation run from scratch on daytime GOT-10k-format data whose loss falls, then the prompt stage on
//! night BDD100K-format data starting from that foundation.

use std::path::Path;

use candle_core::Device;
use dcpt_data::synth::{write_dataset, SynthConfig};
use dcpt_model::checkpoint::load_model;
use dcpt_model::{DcptConfig, Kernels, Stage};
use dcpt_train::trainer::read_log;
use dcpt_train::{
    DataSpec, Initialisation, LoaderSource, ProgressMode, RunOutcome, StepRecord, TrainConfig,
    Trainer,
};

const TINY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/tiny.toml");

fn mean(records: &[StepRecord], f: impl Fn(&StepRecord) -> f64) -> f64 {
    records.iter().map(f).sum::<f64>() / records.len() as f64
}

fn synth(format: &str, out: &Path, night: bool, seed: u64) {
    let mut cfg = SynthConfig::new(format, out);
    cfg.night = night;
    cfg.sequences = 6;
    cfg.frames = 30;
    cfg.seed = seed;
    write_dataset(&cfg).unwrap();
}

#[test]
fn foundation_then_prompt_on_generated_data() {
    let dir = tempfile::tempdir().unwrap();
    let day = dir.path().join("got10k");
    let night = dir.path().join("bdd-night");
    synth("got10k", &day, false, 1);
    synth("bdd100k-night", &night, true, 2);
    let config = DcptConfig::from_toml_file(Path::new(TINY)).unwrap();

    let mut recipe = TrainConfig::paper(Stage::Foundation);
    recipe.epochs = 4;
    recipe.samples_per_epoch = 80;
    recipe.batch_size = 8;
    recipe.grad_accum_steps = 1;
    recipe.lr = 1e-3;
    recipe.backbone_lr_multiplier = 1.0;
    recipe.lr_drop_epoch = 3;
    recipe.seed = 3;
    let data = vec![format!("got10k={}", day.display())];
    let specs: Vec<DataSpec> = data.iter().map(|s| s.parse().unwrap()).collect();
    let run = dir.path().join("foundation");
    let mut trainer = Trainer::create(
        &run,
        &config,
        recipe,
        Stage::Foundation,
        Initialisation::Scratch,
        (Device::Cpu, Kernels::Fused),
        data,
    )
    .unwrap();
    trainer.set_progress(ProgressMode::Quiet);
    let mut source =
        LoaderSource::new(&specs, trainer.config(), trainer.train_config(), 2, "tiny").unwrap();
    let summary = trainer.run(&mut source, None).unwrap();
    let RunOutcome::Finished {
        weights: foundation,
    } = summary.outcome
    else {
        panic!("foundation did not finish")
    };

    let log = read_log(&run.join("train.jsonl")).unwrap();
    assert_eq!(log.len(), 40);
    let (head, tail) = (&log[..8], &log[log.len() - 8..]);
    let (l1_first, l1_last) = (mean(head, |r| r.loss_l1), mean(tail, |r| r.loss_l1));
    let (iou_first, iou_last) = (mean(head, |r| r.mean_iou), mean(tail, |r| r.mean_iou));
    eprintln!(
        "foundation, generated GOT-10k: loss {:.4} -> {:.4}, L1 {l1_first:.4} -> {l1_last:.4}, IoU {iou_first:.3} -> \
         {iou_last:.3} (means of the first/last 8 steps), {:.1} samples/s",
        mean(head, |r| r.loss),
        mean(tail, |r| r.loss),
        summary.samples_per_s
    );
    // The total loss of the first steps is L1 alone while a fresh head still predicts unordered corners (the
    // GIoU term is dropped for those batches), so the box error and IoU are what show learning here.
    assert!(
        l1_last < 0.85 * l1_first,
        "L1 did not fall clearly: {l1_first:.4} -> {l1_last:.4}"
    );
    assert!(
        iou_last > iou_first && iou_last > 0.02,
        "IoU did not rise: {iou_first:.3} -> {iou_last:.3}"
    );
    // Among batches with ordered corners the whole loss (GIoU included) falls too.
    let full: Vec<StepRecord> = log.iter().filter(|r| r.degenerate == 0).cloned().collect();
    assert!(
        full.len() >= 16,
        "only {} steps had ordered corners",
        full.len()
    );
    let (full_first, full_last) = (
        mean(&full[..8], |r| r.loss),
        mean(&full[full.len() - 8..], |r| r.loss),
    );
    eprintln!("  loss over steps with ordered corners: {full_first:.4} -> {full_last:.4}");
    assert!(
        full_last < 0.95 * full_first,
        "loss did not fall: {full_first:.4} -> {full_last:.4}"
    );

    // The prompt stage from that foundation, on night data.
    let mut prompt_recipe = TrainConfig::paper(Stage::Prompt);
    prompt_recipe.epochs = 1;
    prompt_recipe.samples_per_epoch = 24;
    prompt_recipe.batch_size = 8;
    prompt_recipe.grad_accum_steps = 1;
    let data = vec![format!("bdd100k-night={}", night.display())];
    let specs: Vec<DataSpec> = data.iter().map(|s| s.parse().unwrap()).collect();
    let prompt_run = dir.path().join("prompt");
    let mut trainer = Trainer::create(
        &prompt_run,
        &config,
        prompt_recipe,
        Stage::Prompt,
        Initialisation::Foundation(foundation),
        (Device::Cpu, Kernels::Fused),
        data,
    )
    .unwrap();
    trainer.set_progress(ProgressMode::Quiet);
    let mut source =
        LoaderSource::new(&specs, trainer.config(), trainer.train_config(), 2, "tiny").unwrap();
    let summary = trainer.run(&mut source, None).unwrap();
    let RunOutcome::Finished { weights } = summary.outcome else {
        panic!("prompt stage did not finish")
    };
    assert_eq!(summary.steps_run, 3);
    eprintln!(
        "prompt, generated BDD100K-night: loss {:.4} -> {:.4}, {:.1} samples/s",
        summary.first_loss.unwrap(),
        summary.last_loss.unwrap(),
        summary.samples_per_s
    );
    // The prompted checkpoint loads as a whole model with the tiny config as written (prompts on).
    load_model(&config.model, &weights, &Device::Cpu).unwrap();
}
