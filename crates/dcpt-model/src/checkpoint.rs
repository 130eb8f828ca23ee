//! Reading and writing weights under the official parameter names: the `net` dict of the authors'
//! `.pth`/`.pth.tar` files (PyTorch zip pickles, read without Python: [`crate::pth`]) or flat safetensors files.

use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{VarBuilder, VarMap};

use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::model::Dcpt;
pub use crate::pth::STATE_DICT_KEYS;
pub use crate::tensors::{TensorKind, TensorSpec};
use dcpt_kernels::{Kernels, ModelOptions};

/// A backend that records what the model asks for and hands out zero-cost broadcast zeros, so the paper-size
/// key set and parameter counts are known without allocating 94M floats.
#[derive(Clone, Default)]
struct Recorder(std::sync::Arc<Mutex<Recorded>>);

/// The tensors asked for, in order, with the set of their names: a model asks for tens of thousands at large
/// depths, and looking each name up in the list made recording quadratic in the depth.
#[derive(Default)]
struct Recorded {
    specs: Vec<(TensorSpec, candle_nn::Init)>,
    names: std::collections::HashSet<String>,
}

impl SimpleBackend for Recorder {
    fn get(
        &self,
        s: Shape,
        name: &str,
        init: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut recorded = self
            .0
            .lock()
            .map_err(|_| candle_core::Error::msg("recorder poisoned"))?;
        if recorded.names.insert(name.to_string()) {
            let spec = TensorSpec {
                name: name.to_string(),
                shape: s.dims().to_vec(),
                dtype,
                kind: TensorKind::of(name),
            };
            recorded.specs.push((spec, init));
        }
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        candle_core::bail!("recorder: `{name}` requested without a shape")
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        true
    }
}

/// Every tensor a model of this configuration has, in construction order, under its official name.
pub fn expected_tensors(cfg: &ModelConfig) -> Result<Vec<TensorSpec>> {
    Ok(recorded_tensors(cfg)?
        .into_iter()
        .map(|(spec, _)| spec)
        .collect())
}

/// Every tensor with the initialisation a fresh model gives it.
fn recorded_tensors(cfg: &ModelConfig) -> Result<Vec<(TensorSpec, candle_nn::Init)>> {
    cfg.validate().map_err(|e| ModelError::Config {
        path: PathBuf::from("<config>"),
        message: format!("[model] {e}"),
    })?;
    let recorder = Recorder::default();
    let vb = VarBuilder::from_backend(Box::new(recorder.clone()), DType::F32, Device::Cpu);
    Dcpt::new(cfg, vb)?;
    let specs = recorder
        .0
        .lock()
        .map(|r| r.specs.clone())
        .unwrap_or_default();
    Ok(specs)
}

/// On-disk formats this crate reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CheckpointFormat {
    Safetensors,
    /// PyTorch ≥ 1.6 zip serialisation (`torch.save`), as the authors' trainer writes.
    TorchZip,
}

fn sniff(path: &Path) -> Result<CheckpointFormat> {
    let mut file = std::fs::File::open(path).map_err(|source| ModelError::Io {
        path: path.into(),
        source,
    })?;
    let mut head = [0u8; 9];
    let n = file.read(&mut head).map_err(|source| ModelError::Io {
        path: path.into(),
        source,
    })?;
    let not = |message: &str| ModelError::NotACheckpoint {
        path: path.into(),
        message: message.into(),
    };
    if n >= 4 && head[..4] == *b"PK\x03\x04" {
        return Ok(CheckpointFormat::TorchZip);
    }
    if n >= 2 && head[0] == 0x80 && head[1] <= 5 {
        return Err(not(
            "legacy (pre-1.6) PyTorch pickle; re-save it with torch.save(obj, path) from a current PyTorch",
        ));
    }
    if n == 9 && head[8] == b'{' {
        return Ok(CheckpointFormat::Safetensors);
    }
    Err(not(if n == 0 {
        "the file is empty"
    } else {
        "neither a safetensors file nor a PyTorch zip checkpoint"
    }))
}

/// A checkpoint's tensors as stored (dtype unchanged), and the entries that are tensors this reader cannot
/// build, `(name, why)` (PyTorch storages of bool, int32, complex … values; none in safetensors files).
#[derive(Debug)]
pub struct StoredTensors {
    pub tensors: BTreeMap<String, Tensor>,
    pub unreadable: Vec<(String, String)>,
}

/// All tensors of a checkpoint ([`read_stored`]); the entries it cannot read are left out. For `.pth` files the
/// state dict is the first entry of [`STATE_DICT_KEYS`] that holds tensors, else the top-level dict itself.
pub fn read_tensors(path: &Path) -> Result<BTreeMap<String, Tensor>> {
    Ok(read_stored(path)?.tensors)
}

/// All tensors of a checkpoint, as stored, and the entries it cannot read. For `.pth` files the state dict is
/// the first entry of [`STATE_DICT_KEYS`] that holds tensors, else the top-level dict itself
/// ([`crate::pth::read_pth`]).
pub fn read_stored(path: &Path) -> Result<StoredTensors> {
    match sniff(path)? {
        CheckpointFormat::Safetensors => {
            let tensors = candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| {
                ModelError::NotACheckpoint {
                    path: path.into(),
                    message: e.to_string(),
                }
            })?;
            Ok(StoredTensors {
                tensors: tensors.into_iter().collect(),
                unreadable: Vec::new(),
            })
        }
        CheckpointFormat::TorchZip => {
            let contents = crate::pth::read_pth(path)?;
            if contents.tensors.is_empty() && contents.unreadable.is_empty() {
                return Err(ModelError::NotACheckpoint {
                    path: path.into(),
                    message: format!(
                        "a PyTorch file without any tensors under {} or at the top level",
                        STATE_DICT_KEYS.map(|k| format!("`{k}`")).join(", ")
                    ),
                });
            }
            Ok(StoredTensors {
                tensors: contents.tensors,
                unreadable: contents.unreadable,
            })
        }
    }
}

/// Converts stored tensors to what the model computes in: floats to f32, integers to i64.
fn normalise_dtype(path: &Path, name: &str, t: Tensor) -> Result<Tensor> {
    match t.dtype() {
        DType::F32 => Ok(t),
        DType::F16 | DType::BF16 | DType::F64 => Ok(t.to_dtype(DType::F32)?),
        DType::I64 => Ok(t),
        DType::U8 | DType::U32 | DType::I32 | DType::I16 => Ok(t.to_dtype(DType::I64)?),
        dtype => Err(ModelError::UnsupportedDtype {
            path: path.into(),
            name: name.into(),
            dtype,
        }),
    }
}

/// Which keys may be absent from a checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MissingKeys {
    /// Every tensor of the model must be present.
    #[default]
    Error,
    /// The prompt machinery may be absent (a foundation checkpoint loaded into a prompted model); it keeps its
    /// fresh initialisation.
    AllowPrompt,
}

/// A float tensor with NaN or ±∞ in it is refused: such weights (a diverged run, a broken export) give constant
/// boxes that score like a tracker, with nothing said.
fn refuse_non_finite(path: &Path, name: &str, t: &Tensor) -> Result<()> {
    // x − x is 0 for every finite x and NaN otherwise, so one reduction tells whether all values are finite.
    if t.sub(t)?.sum_all()?.to_scalar::<f32>()? == 0.0 {
        return Ok(());
    }
    let values = t.flatten_all()?.to_vec1::<f32>()?;
    let nan = values.iter().filter(|v| v.is_nan()).count();
    let inf = values.iter().filter(|v| v.is_infinite()).count();
    Err(ModelError::NotACheckpoint {
        path: path.into(),
        message: format!(
            "tensor `{name}` holds non-finite values ({nan} NaN, {inf} infinite of {}): the weights are broken, \
             e.g. saved from a diverged training run",
            values.len()
        ),
    })
}

/// A checkpoint checked against a configuration: exactly the expected keys (up to `missing`), right shapes, finite
/// float values.
pub fn read_checked(
    cfg: &ModelConfig,
    path: &Path,
    missing: MissingKeys,
    device: &Device,
) -> Result<HashMap<String, Tensor>> {
    let specs = expected_tensors(cfg)?;
    let StoredTensors {
        tensors: stored,
        unreadable,
    } = strip_data_parallel_prefix(path, read_stored(path)?);
    let mut out = HashMap::new();
    for spec in &specs {
        if let Some((_, why)) = unreadable.iter().find(|(name, _)| *name == spec.name) {
            return Err(ModelError::NotACheckpoint {
                path: path.into(),
                message: format!(
                    "tensor `{}` cannot be read ({why}); the model needs it as {}",
                    spec.name,
                    if spec.dtype == DType::I64 {
                        "an integer tensor"
                    } else {
                        "a float tensor"
                    }
                ),
            });
        }
        let Some(t) = stored.get(&spec.name) else {
            continue; // a prompt tensor `missing` allows to be absent
        };
        let found = t.dims().to_vec();
        // PyTorch stores 0-d scalars; some exporters write them as (1,).
        let same = found == spec.shape || (spec.shape.is_empty() && t.elem_count() == 1);
        if !same {
            return Err(ModelError::ShapeMismatch {
                path: path.into(),
                name: spec.name.clone(),
                expected: spec.shape.clone(),
                found,
            });
        }
        let t = normalise_dtype(path, &spec.name, t.reshape(spec.shape.as_slice())?)?;
        let t = if spec.dtype == DType::I64 {
            t.to_dtype(DType::I64)?
        } else {
            let t = t.to_dtype(DType::F32)?;
            refuse_non_finite(path, &spec.name, &t)?;
            t
        };
        out.insert(spec.name.clone(), t.to_device(device)?);
    }
    // After the shapes: a shared tensor of another shape says more about a wrong config than the key lists.
    let unreadable_names: Vec<&str> = unreadable.iter().map(|(n, _)| n.as_str()).collect();
    check_keys(path, &specs, &stored, &unreadable_names, missing)?;
    Ok(out)
}

/// The prefix `torch.nn.DataParallel` (and DistributedDataParallel) puts before every name of a model it wraps.
pub const DATA_PARALLEL_PREFIX: &str = "module.";

/// `stored` with the [`DATA_PARALLEL_PREFIX`] removed when every key has it (a checkpoint saved from a
/// wrapped model), which is said on stderr; unchanged otherwise.
fn strip_data_parallel_prefix(path: &Path, stored: StoredTensors) -> StoredTensors {
    let mut names = stored
        .tensors
        .keys()
        .chain(stored.unreadable.iter().map(|(n, _)| n));
    if stored.tensors.is_empty() || !names.all(|k| k.starts_with(DATA_PARALLEL_PREFIX)) {
        return stored;
    }
    eprintln!(
        "note: {}: every key starts with `{DATA_PARALLEL_PREFIX}` (saved from a DataParallel-wrapped model); \
         reading the keys without it",
        path.display()
    );
    let strip = |k: String| k[DATA_PARALLEL_PREFIX.len()..].to_string();
    StoredTensors {
        tensors: stored
            .tensors
            .into_iter()
            .map(|(k, v)| (strip(k), v))
            .collect(),
        unreadable: stored
            .unreadable
            .into_iter()
            .map(|(k, why)| (strip(k), why))
            .collect(),
    }
}

/// Exactly the expected keys (up to `missing`), or an error that names what differs and, where the difference is
/// the prompt machinery as a whole, says which kind of checkpoint this is.
fn check_keys(
    path: &Path,
    specs: &[TensorSpec],
    stored: &BTreeMap<String, Tensor>,
    unreadable: &[&str],
    missing: MissingKeys,
) -> Result<()> {
    use crate::params::is_prompt_tensor;
    let expected: std::collections::HashSet<&str> = specs.iter().map(|s| s.name.as_str()).collect();
    let missing_names: Vec<String> = specs
        .iter()
        .filter(|s| !stored.contains_key(&s.name))
        .filter(|s| !(missing == MissingKeys::AllowPrompt && is_prompt_tensor(&s.name)))
        .map(|s| s.name.clone())
        .collect();
    let unexpected: Vec<String> = stored
        .keys()
        .map(String::as_str)
        .chain(unreadable.iter().copied())
        .filter(|k| !expected.contains(k))
        .map(String::from)
        .collect();
    if missing_names.is_empty() && unexpected.is_empty() {
        return Ok(());
    }
    if unexpected.is_empty() && missing_names.iter().all(|k| is_prompt_tensor(k)) {
        return Err(ModelError::FoundationCheckpoint {
            path: path.into(),
            missing: missing_names.len(),
        });
    }
    if missing_names.is_empty() && unexpected.iter().all(|k| is_prompt_tensor(k)) {
        return Err(ModelError::PromptedCheckpoint {
            path: path.into(),
            unexpected: unexpected.len(),
        });
    }
    Err(ModelError::KeyMismatch {
        path: path.into(),
        missing: missing_names,
        unexpected,
    })
}

/// Builds an inference model from a checkpoint (safetensors or official `.pth.tar`), on the default kernels
/// for `device`.
pub fn load_model(cfg: &ModelConfig, path: &Path, device: &Device) -> Result<Dcpt> {
    load_model_with_kernels(cfg, path, device, Kernels::default_for(device))
}

/// [`load_model`] on the given kernels, in f32.
pub fn load_model_with_kernels(
    cfg: &ModelConfig,
    path: &Path,
    device: &Device,
    kernels: Kernels,
) -> Result<Dcpt> {
    load_model_with_options(cfg, path, device, ModelOptions::fp32(kernels))
}

/// [`load_model`] on the given kernels and precision: the network built from the checkpoint, then frozen
/// ([`Dcpt::freeze`]).
pub fn load_model_with_options(
    cfg: &ModelConfig,
    path: &Path,
    device: &Device,
    options: ModelOptions,
) -> Result<Dcpt> {
    let tensors = read_checked(cfg, path, MissingKeys::Error, device)?;
    let model = Dcpt::with_options(
        cfg,
        options,
        VarBuilder::from_tensors(tensors, DType::F32, device),
    )?;
    Ok(model.freeze()?)
}

/// [`load_model`] as `compute` says: on its device, kernels and precision.
pub fn load_model_on(
    cfg: &ModelConfig,
    path: &Path,
    compute: &dcpt_kernels::Compute,
) -> Result<Dcpt> {
    load_model_with_options(cfg, path, &compute.device, compute.options())
}

/// A model whose tensors all live in a [`VarMap`] (freshly initialised), for training.
pub fn fresh_varmap_model(cfg: &ModelConfig, device: &Device) -> Result<(VarMap, Dcpt)> {
    let varmap = VarMap::new();
    let model = Dcpt::new(cfg, VarBuilder::from_varmap(&varmap, DType::F32, device))?;
    Ok((varmap, model))
}

/// [`fresh_varmap_model`] with every initial value drawn from a generator seeded by `seed` and the tensor's
/// name, so two runs from scratch with the same seed start from the same weights (candle's own initialisers
/// cannot be seeded on the CPU).
pub fn fresh_varmap_model_seeded(
    cfg: &ModelConfig,
    device: &Device,
    seed: u64,
) -> Result<(VarMap, Dcpt)> {
    use rand::{Rng, SeedableRng};
    let (varmap, model) = fresh_varmap_model(cfg, device)?;
    let data = varmap.data().lock().map_err(|_| ModelError::Lock)?;
    for (spec, init) in recorded_tensors(cfg)? {
        let Some(var) = data.get(&spec.name) else {
            continue;
        };
        if var.dtype() != DType::F32 {
            continue;
        }
        // FNV-1a of the name: each tensor gets its own stream, independent of construction order.
        let name_hash = spec.name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
        });
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ name_hash);
        let n: usize = spec.shape.iter().product();
        let values: Vec<f32> = match init {
            candle_nn::Init::Const(v) => vec![v as f32; n],
            candle_nn::Init::Uniform { lo, up } => {
                (0..n).map(|_| rng.random_range(lo..up) as f32).collect()
            }
            candle_nn::Init::Randn { mean, stdev } => (0..n)
                .map(|_| {
                    // Box–Muller
                    let u1: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
                    let u2: f64 = rng.random();
                    (mean + stdev * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos())
                        as f32
                })
                .collect(),
            candle_nn::Init::Kaiming { .. } => continue,
        };
        var.set(&Tensor::from_vec(values, spec.shape.as_slice(), device)?)?;
    }
    drop(data);
    Ok((varmap, model))
}

/// A freshly initialised model on plain tensors (no `Var`s), frozen ([`Dcpt::freeze`]) as a loaded checkpoint
/// is: for timing and memory measurements without weights, at the inference model's speed and memory.
pub fn fresh_inference_model(
    cfg: &ModelConfig,
    device: &Device,
    seed: u64,
    options: ModelOptions,
) -> Result<Dcpt> {
    let (varmap, _) = fresh_varmap_model_seeded(cfg, device, seed)?;
    let tensors: HashMap<String, Tensor> = varmap
        .data()
        .lock()
        .map_err(|_| ModelError::Lock)?
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect();
    let model = Dcpt::with_options(
        cfg,
        options,
        VarBuilder::from_tensors(tensors, DType::F32, device),
    )?;
    Ok(model.freeze()?)
}

/// Overwrites the variables of `varmap` with the checkpoint's values (in place, so a model built on the
/// varmap sees them). Returns the names that kept their initial value (only possible with `AllowPrompt`).
pub fn load_into_varmap(
    cfg: &ModelConfig,
    varmap: &VarMap,
    path: &Path,
    missing: MissingKeys,
) -> Result<Vec<String>> {
    let data = varmap.data().lock().map_err(|_| ModelError::Lock)?;
    let device = data
        .values()
        .next()
        .map(|v| v.device().clone())
        .unwrap_or(Device::Cpu);
    let tensors = read_checked(cfg, path, missing, &device)?;
    let mut untouched = Vec::new();
    for (name, var) in data.iter() {
        match tensors.get(name) {
            Some(t) => var.set(&t.to_dtype(var.dtype())?)?,
            None => untouched.push(name.clone()),
        }
    }
    untouched.sort();
    Ok(untouched)
}

/// Saves every variable of a varmap (the whole model, buffers included) as safetensors, atomically.
pub fn save_varmap(varmap: &VarMap, path: &Path) -> Result<()> {
    let data = varmap.data().lock().map_err(|_| ModelError::Lock)?;
    let tensors: HashMap<String, Tensor> = data
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    drop(data);
    let metadata = HashMap::from([("format".to_string(), "pt".to_string())]);
    Ok(dcpt_io::save_safetensors(path, &tensors, Some(metadata))?)
}

/// What [`convert_to_safetensors`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct Conversion {
    /// Tensors written.
    pub written: usize,
    /// Tensor entries of the input that could not be read and so are not in the output, `(name, why)`.
    pub left_out: Vec<(String, String)>,
}

/// Converts any readable checkpoint to safetensors, keeping stored dtypes and names (less the
/// [`DATA_PARALLEL_PREFIX`] where every name has it, as the loaders read them). A float tensor holding NaN or ±∞
/// is refused (naming it) before anything is written: every loader would refuse the result. Entries this
/// reader cannot build are left out and returned by name.
pub fn convert_to_safetensors(input: &Path, output: &Path) -> Result<Conversion> {
    let StoredTensors {
        tensors,
        unreadable,
    } = strip_data_parallel_prefix(input, read_stored(input)?);
    for (name, t) in &tensors {
        if t.dtype().is_float() {
            refuse_non_finite(input, name, &t.to_dtype(DType::F32)?)?;
        }
    }
    let written = tensors.len();
    dcpt_io::save_safetensors(output, &tensors.into_iter().collect(), None)?;
    Ok(Conversion {
        written,
        left_out: unreadable,
    })
}
