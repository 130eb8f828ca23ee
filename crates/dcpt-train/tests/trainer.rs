//! The trainer on the tiny configuration: freezing in the prompt stage, exact resume, the non-finite stop,
//! Ctrl-C checkpoints, and a short run whose loss falls.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use candle_core::{DType, Device};
use candle_nn::VarMap;
use dcpt_model::checkpoint::{fresh_varmap_model, load_model, save_varmap};
use dcpt_model::params::is_prompt_parameter;
use dcpt_model::{DcptConfig, Kernels, Stage};
use dcpt_train::trainer::{latest_checkpoint, read_log};
use dcpt_train::{Initialisation, ProgressMode, RunOutcome, TrainConfig, TrainError, Trainer};

use common::Squares;

const TINY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/tiny.toml");

fn tiny(dcp: bool) -> DcptConfig {
    let mut cfg = DcptConfig::from_toml_file(Path::new(TINY)).unwrap();
    cfg.model.prompt.dcp = dcp;
    cfg
}

fn recipe(stage: Stage, steps_per_epoch: usize, epochs: usize) -> TrainConfig {
    let mut t = TrainConfig::paper(stage);
    t.epochs = epochs;
    t.batch_size = 4;
    t.grad_accum_steps = 2;
    t.samples_per_epoch = steps_per_epoch * 8;
    t.lr = 1e-3;
    t.lr_drop_epoch = 1;
    t.log_every = 1;
    t.seed = 11;
    t
}

fn source(cfg: &DcptConfig, t: &TrainConfig) -> Squares {
    Squares::new(
        t.seed,
        t.batch_size,
        cfg.model.template_size,
        cfg.model.search_size,
    )
}

/// Fresh weights written to a file, so that several runs start from exactly the same values.
fn initial_weights(dir: &Path, cfg: &DcptConfig) -> PathBuf {
    let (varmap, _) = fresh_varmap_model(&cfg.model, &Device::Cpu).unwrap();
    let path = dir.join(if cfg.model.prompt.dcp {
        "init-prompted.safetensors"
    } else {
        "init-base.safetensors"
    });
    save_varmap(&varmap, &path).unwrap();
    path
}

/// Every tensor's bits.
fn snapshot(varmap: &VarMap) -> BTreeMap<String, Vec<u64>> {
    let data = varmap.data().lock().unwrap();
    data.iter()
        .map(|(name, var)| {
            let t = var.as_tensor().flatten_all().unwrap();
            let bits = match t.dtype() {
                DType::F32 => t
                    .to_vec1::<f32>()
                    .unwrap()
                    .into_iter()
                    .map(|x| x.to_bits() as u64)
                    .collect(),
                DType::I64 => t
                    .to_vec1::<i64>()
                    .unwrap()
                    .into_iter()
                    .map(|x| x as u64)
                    .collect(),
                other => panic!("unexpected dtype {other:?} for {name}"),
            };
            (name.clone(), bits)
        })
        .collect()
}

/// A foundation-stage run from fresh weights on the fused kernels, the shape most tests here need.
fn scratch_foundation(run: &Path, cfg: &DcptConfig, t: TrainConfig) -> dcpt_train::Result<Trainer> {
    Trainer::create(
        run,
        cfg,
        t,
        Stage::Foundation,
        Initialisation::Scratch,
        (Device::Cpu, Kernels::Fused),
        vec![],
    )
}

fn quiet(mut trainer: Trainer) -> Trainer {
    trainer.set_progress(ProgressMode::Quiet);
    trainer
}

#[test]
fn prompt_stage_changes_only_prompt_parameters() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(true);
    let foundation = initial_weights(dir.path(), &tiny(false));
    let t = recipe(Stage::Prompt, 3, 1);
    let run = dir.path().join("prompt");
    let mut trainer = quiet(
        Trainer::create(
            &run,
            &cfg,
            t.clone(),
            Stage::Prompt,
            Initialisation::Foundation(foundation),
            (Device::Cpu, Kernels::Fused),
            vec![],
        )
        .unwrap(),
    );
    let names: Vec<&str> = trainer.optimiser().names().collect();
    assert!(
        !names.is_empty() && names.iter().all(|n| is_prompt_parameter(n)),
        "optimiser holds {names:?}"
    );
    let prompt_count = trainer
        .varmap()
        .data()
        .lock()
        .unwrap()
        .keys()
        .filter(|k| is_prompt_parameter(k))
        .count();
    assert_eq!(
        names.len(),
        prompt_count,
        "every prompt parameter has optimiser state"
    );

    let before = snapshot(trainer.varmap());
    let summary = trainer.run(&mut source(&cfg, &t), None).unwrap();
    assert_eq!(summary.steps_run, 3);
    let after = snapshot(trainer.varmap());

    let mut frozen = 0;
    let mut moved = 0;
    for (name, bits) in &before {
        if is_prompt_parameter(name) {
            moved += usize::from(after[name] != *bits);
        } else {
            assert_eq!(&after[name], bits, "frozen tensor {name} changed");
            frozen += 1;
        }
    }
    assert!(frozen > 50, "only {frozen} frozen tensors compared");
    assert!(
        moved * 10 >= prompt_count * 9,
        "only {moved} of {prompt_count} prompt tensors moved"
    );

    // The optimiser file holds the prompt parameters only.
    let RunOutcome::Finished { weights } = summary.outcome else {
        panic!("run did not finish")
    };
    let checkpoint = latest_checkpoint(&run).unwrap().unwrap();
    let optim =
        candle_core::safetensors::load(checkpoint.join("optimizer.safetensors"), &Device::Cpu)
            .unwrap();
    assert_eq!(optim.len(), 2 * prompt_count);
    assert!(optim
        .keys()
        .all(|k| is_prompt_parameter(k.split_once('.').unwrap().1)));

    // The saved weights load as a whole model and run.
    let model = load_model(&cfg.model, &weights, &Device::Cpu).unwrap();
    let mut src = source(&cfg, &t);
    use dcpt_train::BatchSource;
    src.start_epoch(0, 0).unwrap();
    let batch = src.next_batch().unwrap();
    let out = model.forward(&batch.template, &batch.search).unwrap();
    assert_eq!(out.pred_boxes.dims(), [4, 1, 4]);
}

/// int8 and int8-bf16 are inference formats: a run asked for in either is refused before its folder is made,
/// with the way out.
#[test]
fn int8_training_is_refused_with_the_way_out() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(false);
    let init = initial_weights(dir.path(), &cfg);
    for precision in [dcpt_model::Precision::Int8, dcpt_model::Precision::Int8Bf16] {
        let run_dir = dir.path().join(precision.name());
        let options = dcpt_model::ModelOptions {
            kernels: Kernels::Fused,
            precision,
        };
        let e = Trainer::create(
            &run_dir,
            &cfg,
            recipe(Stage::Foundation, 1, 1),
            Stage::Foundation,
            Initialisation::Checkpoint(init.clone()),
            (Device::Cpu, options),
            vec![],
        )
        .err()
        .expect("int8 training must be refused")
        .to_string();
        assert!(
            e.contains(&format!("{precision} is an inference format"))
                && e.contains(&format!("--precision {precision}")),
            "{e}"
        );
        assert!(
            !run_dir.exists(),
            "the refused run left {}",
            run_dir.display()
        );
    }
}

#[test]
fn resumed_run_is_bit_identical_to_an_uninterrupted_one() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(false);
    let init = initial_weights(dir.path(), &cfg);
    // Two epochs of three steps, the lr drop at the second epoch, BN batch statistics and stochastic depth on.
    let t = recipe(Stage::Foundation, 3, 2);

    let straight_dir = dir.path().join("straight");
    let mut straight = quiet(
        Trainer::create(
            &straight_dir,
            &cfg,
            t.clone(),
            Stage::Foundation,
            Initialisation::Checkpoint(init.clone()),
            (Device::Cpu, Kernels::Fused),
            vec![],
        )
        .unwrap(),
    );
    let full = straight.run(&mut source(&cfg, &t), None).unwrap();
    assert_eq!(full.steps_run, 6);

    let split_dir = dir.path().join("split");
    let mut first = quiet(
        Trainer::create(
            &split_dir,
            &cfg,
            t.clone(),
            Stage::Foundation,
            Initialisation::Checkpoint(init),
            (Device::Cpu, Kernels::Fused),
            vec![],
        )
        .unwrap(),
    );
    // Stop in the middle of the first epoch.
    let part = first.run(&mut source(&cfg, &t), Some(2)).unwrap();
    assert!(
        matches!(part.outcome, RunOutcome::Interrupted { .. }),
        "{:?}",
        part.outcome
    );
    assert_eq!(first.state().step, 2);
    drop(first);
    // A record cut short by a power cut or a full disk (no line end) lies past the checkpoint: the resume
    // drops it as it drops whole records written after the checkpoint.
    let log = split_dir.join("train.jsonl");
    let mut text = std::fs::read_to_string(&log).unwrap();
    text.push_str(r#"{"step":3,"epoch":0,"lr":0.001,"lo"#);
    std::fs::write(&log, text).unwrap();

    let mut resumed =
        quiet(Trainer::resume(&split_dir, (Device::Cpu, Kernels::Fused), None).unwrap());
    assert_eq!(
        (resumed.state().epoch, resumed.state().step_in_epoch),
        (0, 2)
    );
    let rest = resumed.run(&mut source(&cfg, &t), None).unwrap();
    assert_eq!(rest.steps_run, 4);

    let a = snapshot(straight.varmap());
    let b = snapshot(resumed.varmap());
    for (name, bits) in &a {
        assert_eq!(&b[name], bits, "{name} differs after resume");
    }
    // BN running statistics are part of what must match, and they did move.
    let init_map = snapshot(&{
        let (vm, _) = fresh_varmap_model(&cfg.model, &Device::Cpu).unwrap();
        vm
    });
    let tracked = "box_head.conv1_tl.1.num_batches_tracked";
    assert_eq!(a[tracked], vec![12], "6 steps × 2 micro-batches");
    assert_ne!(
        a["box_head.conv1_tl.1.running_mean"],
        init_map["box_head.conv1_tl.1.running_mean"]
    );

    let log_a = read_log(&straight_dir.join("train.jsonl")).unwrap();
    let log_b = read_log(&split_dir.join("train.jsonl")).unwrap();
    assert_eq!(log_a.len(), 6);
    assert_eq!(log_b.len(), 6);
    for (x, y) in log_a.iter().zip(&log_b) {
        assert_eq!(
            (x.step, x.epoch, x.loss, x.grad_norm),
            (y.step, y.epoch, y.loss, y.grad_norm)
        );
    }
    assert!(log_a[3].lr < log_a[2].lr, "lr drops at the second epoch");
    let f1 = std::fs::read(straight_dir.join("weights.safetensors")).unwrap();
    let f2 = std::fs::read(split_dir.join("weights.safetensors")).unwrap();
    assert_eq!(f1, f2, "final weight files differ");
    // The optimiser's file too, metadata and all: a checksum of a checkpoint says whether two runs agree.
    let last = |run: &std::path::Path| latest_checkpoint(run).unwrap().unwrap();
    let (last_a, last_b) = (last(&straight_dir), last(&split_dir));
    assert_eq!(last_a.file_name(), last_b.file_name());
    let o1 = std::fs::read(last_a.join("optimizer.safetensors")).unwrap();
    let o2 = std::fs::read(last_b.join("optimizer.safetensors")).unwrap();
    assert!(o1 == o2, "final optimizer files differ");
}

#[test]
fn non_finite_loss_stops_naming_the_step_and_keeps_the_last_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(false);
    let t = recipe(Stage::Foundation, 2, 3);
    let run = dir.path().join("nan");
    let mut trainer = quiet(scratch_foundation(&run, &cfg, t.clone()).unwrap());
    let mut src = source(&cfg, &t);
    // Epoch 1 (0-based), micro-batch 1: the first optimiser step of that epoch, global step 3.
    src.poison_at = Some((1, 1));
    let err = trainer.run(&mut src, None).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(
            err,
            TrainError::NonFinite {
                step: 3,
                epoch: 1,
                ..
            }
        ),
        "{msg}"
    );
    assert!(
        msg.contains("step 3") && msg.contains("step-00000002"),
        "{msg}"
    );
    let kept = latest_checkpoint(&run).unwrap().unwrap();
    assert!(kept.ends_with("step-00000002"), "{}", kept.display());
    assert!(!run.join("weights.safetensors").exists());
    // The run can be resumed from the good checkpoint, once the stopped trainer has let go of the folder's lock.
    let locked = Trainer::resume(&run, (Device::Cpu, Kernels::Fused), None)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(locked.contains("in use by another"), "{locked}");
    drop(trainer);
    let resumed = Trainer::resume(&run, (Device::Cpu, Kernels::Fused), None).unwrap();
    assert_eq!(resumed.state().step, 2);
}

#[test]
fn stop_flag_checkpoints_the_exact_position() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(false);
    let t = recipe(Stage::Foundation, 4, 1);
    let run = dir.path().join("stop");
    let mut trainer = quiet(scratch_foundation(&run, &cfg, t.clone()).unwrap());
    trainer.set_stop_flag(Arc::new(AtomicBool::new(true)));
    let summary = trainer.run(&mut source(&cfg, &t), None).unwrap();
    let RunOutcome::Interrupted { checkpoint } = summary.outcome else {
        panic!("not interrupted")
    };
    assert_eq!(summary.steps_run, 1);
    assert!(checkpoint.ends_with("step-00000001"));
    for f in ["weights.safetensors", "optimizer.safetensors", "state.json"] {
        assert!(checkpoint.join(f).is_file(), "{f} missing");
    }
    // No temporary files are left behind.
    let leftovers: Vec<_> = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains("tmp"))
        .collect();
    assert!(leftovers.is_empty());
    assert!(scratch_foundation(&run, &cfg, t)
        .err()
        .unwrap()
        .to_string()
        .contains("--resume"));
}

#[test]
fn short_foundation_run_lowers_the_loss() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(false);
    let mut t = recipe(Stage::Foundation, 12, 2);
    t.lr = 2e-3;
    t.lr_drop_epoch = 2;
    t.backbone_lr_multiplier = 1.0;
    let run = dir.path().join("fall");
    let mut trainer = quiet(scratch_foundation(&run, &cfg, t.clone()).unwrap());
    let summary = trainer.run(&mut source(&cfg, &t), None).unwrap();
    let log = read_log(&run.join("train.jsonl")).unwrap();
    assert_eq!(log.len(), 24);
    let mean = |rs: &[dcpt_train::StepRecord], f: fn(&dcpt_train::StepRecord) -> f64| {
        rs.iter().map(f).sum::<f64>() / rs.len() as f64
    };
    let (head, tail) = (&log[..6], &log[log.len() - 6..]);
    let (l1_first, l1_last) = (mean(head, |r| r.loss_l1), mean(tail, |r| r.loss_l1));
    eprintln!(
        "foundation on squares: loss {:.4} -> {:.4}, L1 {l1_first:.4} -> {l1_last:.4}, IoU {:.3} -> {:.3} \
         (first/last 6 steps), {:.1} samples/s",
        mean(head, |r| r.loss),
        mean(tail, |r| r.loss),
        mean(head, |r| r.mean_iou),
        mean(tail, |r| r.mean_iou),
        summary.samples_per_s
    );
    // A fresh head's first batches can have unordered corners, whose loss is L1 alone: compare the L1 term.
    assert!(
        l1_last < 0.7 * l1_first,
        "L1 did not fall clearly: {l1_first:.4} -> {l1_last:.4}"
    );
    let (iou_first, iou_last) = (mean(head, |r| r.mean_iou), mean(tail, |r| r.mean_iou));
    assert!(
        iou_last > iou_first + 0.05,
        "IoU did not rise: {iou_first:.3} -> {iou_last:.3}"
    );
}

/// `run.json` records the precision; `resume` keeps it (bit-exactly, as in f32: every AMX output block is
/// summed by one task in a fixed order) and refuses to continue a bf16 run where bf16 cannot run.
#[test]
fn a_run_keeps_its_precision_across_resume() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(false);
    let init = initial_weights(dir.path(), &cfg);
    let t = recipe(Stage::Foundation, 3, 1);
    let bf16 = dcpt_kernels::cpu::detect::available();
    let options = dcpt_model::ModelOptions {
        kernels: Kernels::Fused,
        precision: if bf16 {
            dcpt_model::Precision::Bf16
        } else {
            dcpt_model::Precision::Fp32
        },
    };
    let start = |name: &str| {
        quiet(
            Trainer::create(
                &dir.path().join(name),
                &cfg,
                t.clone(),
                Stage::Foundation,
                Initialisation::Checkpoint(init.clone()),
                (Device::Cpu, options),
                vec![],
            )
            .unwrap(),
        )
    };
    let mut straight = start("straight");
    assert_eq!(straight.precision(), options.precision);
    straight.run(&mut source(&cfg, &t), None).unwrap();
    let mut first = start("split");
    first.run(&mut source(&cfg, &t), Some(1)).unwrap();
    drop(first);
    let split = dir.path().join("split");
    let info = dcpt_train::trainer::read_run_info(&split).unwrap();
    assert_eq!(info.precision, options.precision);

    let mut resumed = quiet(Trainer::resume(&split, (Device::Cpu, Kernels::Fused), None).unwrap());
    assert_eq!(resumed.precision(), options.precision);
    resumed.run(&mut source(&cfg, &t), None).unwrap();
    let (a, b) = (snapshot(straight.varmap()), snapshot(resumed.varmap()));
    for (name, bits) in &a {
        assert_eq!(&b[name], bits, "{name} differs after resume");
    }
    drop(resumed);

    // A bf16 run recorded on candle's kernels cannot continue (bf16 is a fused backend; nor can it where
    // neither bf16 unit runs): refused, naming the run's precision. (A run recorded on the fused kernels and
    // resumed on candle's is refused for the kernels first.)
    let run_json = split.join("run.json");
    let text = std::fs::read_to_string(&run_json).unwrap();
    let bf16 = text
        .replace("\"precision\": \"fp32\"", "\"precision\": \"bf16\"")
        .replace("\"kernels\": \"fused\"", "\"kernels\": \"candle\"");
    assert!(bf16.contains("\"precision\": \"bf16\""), "{text}");
    assert!(bf16.contains("\"kernels\": \"candle\""), "{text}");
    std::fs::write(&run_json, bf16).unwrap();
    let err = Trainer::resume(&split, (Device::Cpu, Kernels::Candle), None)
        .err()
        .expect("a bf16 run resumed on candle kernels")
        .to_string();
    assert!(
        err.contains("bf16") && err.contains("--kernels candle"),
        "{err}"
    );
}

/// `--epochs` on a resume may extend a run or end it at the epoch it stands at, never take it back: a run two
/// steps into its second epoch cannot become a one-epoch run (it would write its mid-epoch position as final
/// weights), and the refusal leaves config.toml as it was.
#[test]
fn resume_refuses_fewer_epochs_than_reached() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(false);
    let t = recipe(Stage::Foundation, 2, 3);
    let run = dir.path().join("short");
    let mut trainer = quiet(scratch_foundation(&run, &cfg, t.clone()).unwrap());
    trainer.run(&mut source(&cfg, &t), Some(3)).unwrap();
    drop(trainer);
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    let msg = Trainer::resume(&run, (Device::Cpu, Kernels::Fused), Some(1))
        .err()
        .unwrap()
        .to_string();
    assert!(
        msg.contains("--epochs 1 is fewer than the 2 epoch(s) this run has reached (step 3)"),
        "{msg}"
    );
    assert_eq!(
        std::fs::read_to_string(run.join("config.toml")).unwrap(),
        config
    );
    let mut resumed = quiet(Trainer::resume(&run, (Device::Cpu, Kernels::Fused), Some(2)).unwrap());
    assert_eq!(
        resumed.run(&mut source(&cfg, &t), None).unwrap().steps_run,
        1
    );
    assert!(run.join("weights.safetensors").is_file());
}

/// A new run starts only in a folder that is new, empty, or holds a run that never reached a checkpoint: not
/// over a finished run whose checkpoints were deleted (its log and config would be replaced beside its
/// weights), and not among other files.
#[test]
fn a_new_run_refuses_a_finished_run_or_a_folder_of_other_files() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(false);
    let t = recipe(Stage::Foundation, 1, 1);
    let create = |run: &Path| scratch_foundation(run, &cfg, t.clone());
    let run = dir.path().join("done");
    let mut trainer = quiet(create(&run).unwrap());
    trainer.run(&mut source(&cfg, &t), None).unwrap();
    drop(trainer);
    std::fs::remove_dir_all(run.join("checkpoints")).unwrap();
    let log = std::fs::read(run.join("train.jsonl")).unwrap();
    let msg = create(&run).err().unwrap().to_string();
    assert!(
        msg.contains("holds a finished run (weights.safetensors)"),
        "{msg}"
    );
    assert_eq!(std::fs::read(run.join("train.jsonl")).unwrap(), log);

    let docs = dir.path().join("documents");
    std::fs::create_dir_all(docs.join("photos")).unwrap();
    for f in ["a.txt", "b.txt", "c.txt", "d.txt"] {
        std::fs::write(docs.join(f), b"mine").unwrap();
    }
    let msg = create(&docs).err().unwrap().to_string();
    assert!(
        msg.contains("is not the folder of a run: it holds a.txt, b.txt, c.txt and 2 more"),
        "{msg}"
    );
    assert!(!docs.join("run.json").exists() && !docs.join("lock").exists());
    let file = dir.path().join("a-file");
    std::fs::write(&file, b"x").unwrap();
    assert!(create(&file)
        .err()
        .unwrap()
        .to_string()
        .contains("is a file"));

    // An empty folder, and a run stopped before its first checkpoint (its files only), start as before.
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    drop(create(&empty).unwrap());
    drop(create(&empty).unwrap());
}
