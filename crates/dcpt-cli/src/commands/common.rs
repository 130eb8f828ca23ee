//! Pieces every command family shares: configuration and device resolution, and the check that no output is
//! one of the command's inputs.

use std::path::Path;

use clap::Args;

use anyhow::Context;
use dcpt_model::{Compute, ComputeRequest, DcptConfig, Kernels, PrecisionRequest};

/// Refuse `out` (given as `out_flag`) when it is one of `inputs` (flag, path): the same file after resolving
/// links (hard links too), checked before anything is written.
pub fn refuse_output_over_inputs(
    out_flag: &str,
    out: &Path,
    inputs: &[(&str, &Path)],
) -> anyhow::Result<()> {
    for (input_flag, input) in inputs {
        if dcpt_io::paths::same_file(out, input) {
            let named = if out == *input {
                String::new()
            } else {
                format!(" {}", input.display())
            };
            anyhow::bail!(
                "{out_flag} {} is the {input_flag} input{named}: refusing to write over it; give another name",
                out.display()
            );
        }
    }
    Ok(())
}

/// Refuse an output folder (or file) `out` that lies inside the input folder `input` or holds it, where writing
/// would mix results into the input (or a later read of the input would take them for data).
pub fn refuse_output_in_input_folder(
    out_flag: &str,
    out: &Path,
    input_flag: &str,
    input: &Path,
) -> anyhow::Result<()> {
    use dcpt_io::paths::contains;
    if contains(input, out) || contains(out, input) {
        anyhow::bail!(
            "{out_flag} {} {} the {input_flag} folder {}: outputs go outside the input; give another folder",
            out.display(),
            if contains(input, out) { "is inside" } else { "holds" },
            input.display()
        );
    }
    Ok(())
}

/// Refuse an output inside (or holding) the folders a benchmark is read from: its annotations and its frames.
pub fn refuse_output_in_benchmark(
    out_flag: &str,
    out: &Path,
    bench: &dcpt_eval::Benchmark,
) -> anyhow::Result<()> {
    refuse_output_in_input_folder(out_flag, out, "benchmark's annotation", &bench.anno_dir)?;
    if let Some(frames) = &bench.frames_parent {
        refuse_output_in_input_folder(out_flag, out, "benchmark's frames", frames)?;
    }
    Ok(())
}

/// The configuration at `path`, or the paper's DCPT-B/256 when none is given.
/// `path` as a shell reads it back: as it is when it holds only characters no shell treats specially, else in
/// single quotes (a `'` inside written `'\''`), so a printed command can be pasted as it is.
pub fn shell_quoted(path: &Path) -> String {
    let text = path.to_string_lossy();
    let plain = |c: char| c.is_ascii_alphanumeric() || "/._-+=:,@%".contains(c);
    if !text.is_empty() && text.chars().all(plain) {
        return text.into_owned();
    }
    format!("'{}'", text.replace('\'', r"'\''"))
}

pub fn load_config(path: Option<&Path>) -> anyhow::Result<DcptConfig> {
    match path {
        Some(p) => {
            // The library's error names the file (and line) already.
            DcptConfig::from_toml_file(p).context("reading the config")
        }
        None => Ok(DcptConfig::paper()),
    }
}

/// The device and how the model computes on it, resolved once by the library ([`Compute::resolve`]):
/// `--kernels` as given (else fused on the CPU, candle's ops elsewhere), the precision asked for on this
/// machine for inference (`auto`: bf16 where AMX runs the fused kernels, int8-bf16 on the AVX-512 BF16 dot
/// products, int8 on other AVX2 CPUs, fp32 otherwise).
pub fn resolve_compute(
    device_spec: &str,
    kernels: Option<Kernels>,
    precision: PrecisionRequest,
) -> anyhow::Result<Compute> {
    Ok(Compute::resolve(&ComputeRequest {
        device: device_spec.to_string(),
        kernels,
        precision,
    })?)
}

/// `--precision fp32|bf16|int8|int8-bf16|auto`.
pub fn parse_precision(s: &str) -> Result<PrecisionRequest, String> {
    s.parse()
}

/// `--kernels fused|candle`.
pub fn parse_kernels(s: &str) -> Result<Kernels, String> {
    s.parse()
}

/// Where and how a command that trains runs the model: `--device` and `--kernels`.
#[derive(Args, Debug, Clone)]
pub struct DeviceArgs {
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Implementation of the model's operations: fused (this crate's CPU kernels) or candle (candle's own
    /// ops, the reference; what CUDA runs). Default: fused on the CPU, candle elsewhere.
    #[arg(long, value_parser = parse_kernels)]
    pub kernels: Option<dcpt_model::Kernels>,
}

impl DeviceArgs {
    /// The device and the kernels (the precision of a training run is resolved with its other options).
    pub fn resolve(&self) -> anyhow::Result<(candle_core::Device, Kernels)> {
        let c = resolve_compute(&self.device, self.kernels, PrecisionRequest::Fp32)?;
        Ok((c.device, c.kernels))
    }
}

/// Where and how an inference command runs the model: `--device`, `--kernels` and `--precision`.
#[derive(Args, Debug, Clone)]
pub struct ComputeArgs {
    #[command(flatten)]
    pub device: DeviceArgs,
    /// Number format of the model's matrix products on the fused kernels: fp32, bf16 (AMX tiles or the
    /// AVX-512 BF16 dot products, f32 accumulation: the patch embedding, the ViT blocks' linears and
    /// attention, the DCP and corner-head convolutions; norms, gates and softmax stay f32), int8 (the ViT blocks' linears as int8 GEMMs: weights
    /// per channel, activations per token, int32 sums; everything else f32; needs AVX2; it moves the
    /// tracker's success within ±1 point in the README's check), int8-bf16 (those linears in int8;
    /// attention, the patch embedding and the corner head in bf16; needs AVX2 and a bf16 unit) or auto (bf16 where this CPU has AMX, else
    /// int8-bf16 where it has the AVX-512 BF16 dot products, else int8 where it has AVX2, else fp32).
    /// Default: auto; fp32 for `forward`, the parity tool. Pass fp32 for the authors' boxes.
    #[arg(long, value_parser = parse_precision)]
    pub precision: Option<dcpt_model::PrecisionRequest>,
}

impl ComputeArgs {
    /// Where and how the model computes, `--precision` defaulting to auto (eval, track, profile); where auto
    /// chose bf16 or int8, says so on stderr ([`Self::auto_precision_note`]) unless `quiet`.
    pub fn resolve(&self, quiet: bool) -> anyhow::Result<Compute> {
        let compute = self.resolve_or(PrecisionRequest::Auto)?;
        if let Some(note) = self
            .auto_precision_note(compute.precision)
            .filter(|_| !quiet)
        {
            eprintln!("{note}");
        }
        Ok(compute)
    }

    /// [`Self::resolve`] with `default` where `--precision` is not given (`forward` passes fp32: it compares
    /// against the reference, whose tolerances are fp32's).
    pub fn resolve_or(&self, default: PrecisionRequest) -> anyhow::Result<Compute> {
        let precision = self.precision.unwrap_or(default);
        resolve_compute(&self.device.device, self.device.kernels, precision)
    }

    /// A note for the log where `--precision` was left to `auto` and it chose another format than fp32 (bf16 on
    /// AMX, int8-bf16 on the AVX-512 BF16 dot products, int8 on other AVX2 CPUs): published numbers are
    /// fp32's, so say how to get them.
    fn auto_precision_note(&self, resolved: dcpt_model::Precision) -> Option<String> {
        let asked_auto = matches!(self.precision, None | Some(PrecisionRequest::Auto));
        (asked_auto && resolved != dcpt_model::Precision::Fp32).then(|| {
            format!(
                "precision {resolved}: auto's choice on this CPU; --precision fp32 gives the authors' fp32 boxes"
            )
        })
    }

    /// The `--device` as given (for messages and manifests).
    pub fn device_spec(&self) -> &str {
        &self.device.device
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shell_quoting_reads_back_as_the_path() {
        assert_eq!(
            shell_quoted(Path::new("runs/prompt-1.5")),
            "runs/prompt-1.5"
        );
        assert_eq!(shell_quoted(Path::new("my data/ночь")), "'my data/ночь'");
        assert_eq!(shell_quoted(Path::new("it's")), r"'it'\''s'");
        assert_eq!(shell_quoted(Path::new("")), "''");
        // What sh makes of each.
        for p in ["my data/run ü", "it's here", "a$b`c\"d", "plain/path"] {
            let out = std::process::Command::new("sh")
                .arg("-c")
                .arg(format!("printf %s {}", shell_quoted(Path::new(p))))
                .output()
                .unwrap();
            assert_eq!(String::from_utf8(out.stdout).unwrap(), p);
        }
    }
}
