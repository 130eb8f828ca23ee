//! `dcpt info`, `dcpt forward`, `dcpt convert`, `dcpt export`: the model tools.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{bail, Context};
use candle_core::Tensor;
use clap::Args;
use dcpt_model::checkpoint::{convert_to_safetensors, expected_tensors, load_model, read_tensors};
use dcpt_model::params::{count_parameters, forward_cost};
use dcpt_model::ForwardOptions;

use super::common::load_config;

#[derive(Args)]
pub struct InfoArgs {
    /// Model configuration (TOML); the paper's DCPT-B/256 when omitted.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Also check that this checkpoint loads into the configured model.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Print the numbers as JSON.
    #[arg(long)]
    pub json: bool,
}

fn thousands(n: usize) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, ch) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(ch);
    }
    out
}

/// What a checkpoint that does not fit the config is reported under, by every command that checks one.
fn loading_context(weights: &std::path::Path) -> String {
    format!("loading {} into the configured model", weights.display())
}

pub fn info(args: InfoArgs) -> anyhow::Result<()> {
    let cfg = load_config(args.config.as_deref())?;
    let specs = expected_tensors(&cfg.model)?;
    let counts = count_parameters(&specs);
    let cost = forward_cost(&cfg.model);
    if let Some(w) = &args.weights {
        load_model(&cfg.model, w, &candle_core::Device::Cpu).with_context(|| loading_context(w))?;
    }
    if args.json {
        let value = serde_json::json!({
            "tensors": specs.len(),
            "parameters": counts,
            "forward": { "macs": cost.macs(), "flops": cost.flops(), "by_part_macs": cost },
            "weights_checked": args.weights,
        });
        println!("{}", serde_json::to_string_pretty(&value)?);
        return Ok(());
    }
    let m = &cfg.model;
    let kind = if m.prompt.dcp {
        "DCPT (prompted)"
    } else {
        "base (foundation)"
    };
    println!(
        "model: {kind}, ViT depth {} width {} heads {}, patch {}, template {} ({} tokens), search {} ({} tokens)",
        m.depth,
        m.embed_dim,
        m.num_heads,
        m.patch_size,
        m.template_size,
        m.template_tokens(),
        m.search_size,
        m.search_tokens()
    );
    if m.prompt.dcp {
        println!(
            "prompt switches: dcp {}, gfa_pp {}, gfa_pb {}",
            m.prompt.dcp, m.prompt.gfa_pp, m.prompt.gfa_pb
        );
    }
    println!("tensors in a checkpoint: {}", specs.len());
    println!("parameters: {:>14}", thousands(counts.total));
    for (module, n) in &counts.per_module {
        println!("  {module:<32} {:>12}", thousands(*n));
    }
    println!(
        "prompt parameters:            {:>12}",
        thousands(counts.prompt)
    );
    println!(
        "trainable, foundation stage:  {:>12}",
        thousands(counts.trainable_foundation)
    );
    println!(
        "trainable, prompt stage:      {:>12}",
        thousands(counts.trainable_prompt)
    );
    println!(
        "BatchNorm buffers:            {:>12}",
        thousands(counts.buffers)
    );
    println!(
        "forward (batch 1): {:.2} GFLOP = {:.2} GMAC (patch embed {:.2}, blocks {:.2}, prompts {:.2}, head {:.2})",
        cost.flops() as f64 / 1e9,
        cost.macs() as f64 / 1e9,
        cost.patch_embed as f64 / 1e9,
        cost.blocks as f64 / 1e9,
        cost.prompts as f64 / 1e9,
        cost.head as f64 / 1e9
    );
    if let Some(w) = &args.weights {
        println!("weights: {} loads into this model", w.display());
    }
    Ok(())
}

#[derive(Args)]
pub struct ForwardArgs {
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Checkpoint: safetensors or the authors' .pth/.pth.tar.
    #[arg(long)]
    pub weights: PathBuf,
    /// safetensors file with `input.template` (B,3,Ht,Wt) and `input.search` (B,3,Hs,Ws), already normalised.
    #[arg(long)]
    pub inputs: PathBuf,
    /// Where to write the outputs (safetensors, names as in the reference files).
    #[arg(long)]
    pub out: PathBuf,
    /// Compare every output with the tensor of the same name in this file and print the max differences;
    /// fails when no output is in it, or one has another shape.
    #[arg(long)]
    pub compare: Option<PathBuf>,
    /// With --compare: also fail when an output's max |diff| exceeds this (or is NaN).
    #[arg(long, requires = "compare")]
    pub tolerance: Option<f32>,
    #[command(flatten)]
    pub compute: super::common::ComputeArgs,
}

pub fn forward(args: ForwardArgs) -> anyhow::Result<()> {
    let cfg = load_config(args.config.as_deref())?;
    let compute = args
        .compute
        .resolve_or(dcpt_model::PrecisionRequest::Fp32)?;
    let dev = compute.device.clone();
    let model = dcpt_model::load_model_on(&cfg.model, &args.weights, &compute)?;
    eprintln!(
        "model on {} kernels, {}",
        model.kernels(),
        model.precision()
    );
    let inputs = candle_core::safetensors::load(&args.inputs, &dev)
        .with_context(|| format!("reading inputs {}", args.inputs.display()))?;
    let get = |name: &str| -> anyhow::Result<Tensor> {
        let t = inputs
            .get(name)
            .with_context(|| format!("{}: no tensor `{name}`", args.inputs.display()))?;
        Ok(t.to_dtype(candle_core::DType::F32)?)
    };
    let template = get("input.template")?;
    let search = get("input.search")?;
    // An empty or mis-shaped batch is refused here, naming the file, rather than inside the kernels.
    model.check_inputs(&template, &search).with_context(|| {
        format!(
            "{}: `input.template` {:?} and `input.search` {:?}",
            args.inputs.display(),
            template.dims(),
            search.dims()
        )
    })?;
    let options = ForwardOptions {
        record_blocks: true,
        ..Default::default()
    };
    let out = model.forward_with(&template, &search, &options)?;
    let mut outputs: HashMap<String, Tensor> = HashMap::new();
    outputs.insert("output.pred_boxes".into(), out.pred_boxes.clone());
    outputs.insert("output.backbone_out".into(), out.backbone_out.clone());
    outputs.insert("output.score_map_tl".into(), out.score_map_tl.clone());
    outputs.insert("output.score_map_br".into(), out.score_map_br.clone());
    for (i, t) in out.blocks.inputs.iter().enumerate() {
        outputs.insert(format!("output.block_in.{i}"), t.clone());
    }
    for (i, t) in out.blocks.outputs.iter().enumerate() {
        outputs.insert(format!("output.block_out.{i}"), t.clone());
    }
    let outputs: HashMap<String, Tensor> = outputs
        .into_iter()
        .map(|(k, v)| Ok((k, v.to_device(&candle_core::Device::Cpu)?)))
        .collect::<anyhow::Result<_>>()?;
    dcpt_io::save_safetensors(&args.out, &outputs, None)?;
    let boxes = out.pred_boxes.flatten_all()?.to_vec1::<f32>()?;
    println!("pred_boxes (cx, cy, w, h, normalised): {boxes:?}");
    println!("wrote {} tensors to {}", outputs.len(), args.out.display());
    if let Some(reference) = &args.compare {
        let theirs = candle_core::safetensors::load(reference, &candle_core::Device::Cpu)
            .with_context(|| format!("reading {}", reference.display()))?;
        let mut names: Vec<&String> = outputs.keys().collect();
        names.sort();
        println!("{:<24} {:>12} {:>12}", "tensor", "max |diff|", "max |ref|");
        let (mut compared, mut misshapen, mut beyond) = (0, Vec::new(), Vec::new());
        for name in names {
            match theirs.get(name) {
                Some(r) if r.dims() == outputs[name].dims() => {
                    let r = r.to_dtype(candle_core::DType::F32)?;
                    let diff = max_abs(&(&outputs[name] - &r)?)?;
                    println!("{name:<24} {diff:>12.3e} {:>12.3e}", max_abs(&r)?);
                    compared += 1;
                    // A NaN difference is beyond any tolerance.
                    if args.tolerance.is_some_and(|t| diff.is_nan() || diff > t) {
                        beyond.push(format!("{name} ({diff:.3e})"));
                    }
                }
                Some(r) => {
                    println!(
                        "{name:<24} shape {:?} vs ours {:?}",
                        r.dims(),
                        outputs[name].dims()
                    );
                    misshapen.push(name.as_str());
                }
                None => println!("{name:<24} (not in {})", reference.display()),
            }
        }
        let reference = reference.display();
        if compared + misshapen.len() == 0 {
            let mut theirs: Vec<&String> = theirs.keys().collect();
            theirs.sort();
            theirs.truncate(5);
            bail!(
                "--compare {reference}: none of the {} outputs is in it (it holds {theirs:?}…)",
                outputs.len()
            );
        }
        if !misshapen.is_empty() {
            bail!(
                "--compare {reference}: {} differ in shape",
                misshapen.join(", ")
            );
        }
        if let (false, Some(t)) = (beyond.is_empty(), args.tolerance) {
            bail!(
                "--compare {reference}: beyond --tolerance {t:e}: {}",
                beyond.join(", ")
            );
        }
    }
    Ok(())
}

/// The largest |value| of a tensor (NaN where it holds one).
fn max_abs(t: &candle_core::Tensor) -> anyhow::Result<f32> {
    let v = t.flatten_all()?.to_vec1::<f32>()?;
    Ok(v.iter().fold(0.0f32, |m, x| {
        if x.is_nan() || m.is_nan() {
            f32::NAN
        } else {
            m.max(x.abs())
        }
    }))
}

#[derive(Args)]
pub struct ConvertArgs {
    /// An official .pth/.pth.tar checkpoint (the `net` dict is taken; else `model`, `state_dict` or the top
    /// level) or any readable checkpoint.
    #[arg(long)]
    pub weights: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
    /// Also check the result against this model configuration.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

pub fn convert(args: ConvertArgs) -> anyhow::Result<()> {
    // Every check runs on the input before anything is written, and the write itself is atomic: a failed
    // conversion leaves no output file behind.
    let mut inputs = vec![("--weights", args.weights.as_path())];
    if let Some(c) = &args.config {
        inputs.push(("--config", c.as_path()));
    }
    super::common::refuse_output_over_inputs("--out", &args.out, &inputs)?;
    if let Some(c) = &args.config {
        let cfg = load_config(Some(c))?;
        load_model(&cfg.model, &args.weights, &candle_core::Device::Cpu)?;
    }
    let conversion = convert_to_safetensors(&args.weights, &args.out)?;
    let n = conversion.written;
    let dtypes: std::collections::BTreeSet<String> = read_tensors(&args.out)?
        .values()
        .map(|t| format!("{:?}", t.dtype()))
        .collect();
    println!(
        "wrote {n} tensors ({}) to {}",
        dtypes.into_iter().collect::<Vec<_>>().join(", "),
        args.out.display()
    );
    if !conversion.left_out.is_empty() {
        let names: Vec<String> = conversion
            .left_out
            .iter()
            .map(|(name, why)| format!("`{name}` ({why})"))
            .collect();
        eprintln!(
            "warning: {} tensor entries of {} could not be read and are not in {}: {}",
            names.len(),
            args.weights.display(),
            args.out.display(),
            names.join(", ")
        );
    }
    if let Some(c) = &args.config {
        println!("checked: loads into the model of {}", c.display());
    }
    Ok(())
}

#[derive(Args)]
pub struct ExportArgs {
    /// Model configuration (TOML); the paper's DCPT-B/256 when omitted. Input and output shapes follow it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Checkpoint: safetensors or the authors' .pth/.pth.tar.
    #[arg(long)]
    pub weights: PathBuf,
    /// Where to write the ONNX model (atomically: a failed export leaves no file there).
    #[arg(long)]
    pub out: PathBuf,
}

pub fn export(args: ExportArgs) -> anyhow::Result<()> {
    let cfg = load_config(args.config.as_deref())?;
    let export = dcpt_model::onnx::OnnxExport::from_checkpoint(&cfg.model, &args.weights)
        .with_context(|| loading_context(&args.weights))?;
    export.write(&args.out)?;
    let graph = export.graph();
    let shapes = |values: &[dcpt_model::onnx::ValueSpec]| {
        values
            .iter()
            .map(|v| format!("{} {:?}", v.name, v.shape))
            .collect::<Vec<_>>()
            .join(", ")
    };
    println!("inputs:  {}", shapes(graph.inputs()));
    println!("outputs: {}", shapes(graph.outputs()));
    println!(
        "opset {}: {} nodes ({}), {} weights ({} values) under their official names",
        dcpt_model::onnx::OPSET,
        graph.node_count(),
        graph.operators().join(", "),
        export.weights(),
        thousands(export.weight_values())
    );
    println!(
        "wrote {} ({:.1} MB)",
        args.out.display(),
        export.bytes().len() as f64 / 1e6
    );
    Ok(())
}
