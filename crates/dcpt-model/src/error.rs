use std::path::PathBuf;

/// Errors of the model crate. Loading errors name the file and the tensor involved.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),

    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("config {path}: {message}")]
    Config { path: PathBuf, message: String },

    #[error("{path}: not a checkpoint this program can read ({message})")]
    NotACheckpoint { path: PathBuf, message: String },

    #[error("{path}: tensor `{name}` has shape {found:?}, the config expects {expected:?}")]
    ShapeMismatch {
        path: PathBuf,
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },

    #[error(
        "{path}: checkpoint does not match the model: {} missing key(s){}{}",
        missing.len(),
        key_list(missing),
        if unexpected.is_empty() {
            String::new()
        } else {
            format!("; {} unexpected key(s){}", unexpected.len(), key_list(unexpected))
        }
    )]
    KeyMismatch {
        path: PathBuf,
        missing: Vec<String>,
        unexpected: Vec<String>,
    },

    /// A foundation (base tracker) checkpoint loaded under a configuration with the prompt machinery.
    #[error(
        "{path}: this is a foundation checkpoint: it has every tensor of the base tracker and none of the {missing} \
         prompt tensors (DCP blocks, prompt norms and gates) this prompted configuration needs. Load it with a \
         foundation configuration ([model.prompt] dcp = false), or use it as the starting point of the prompt \
         stage, which initialises the prompts"
    )]
    FoundationCheckpoint { path: PathBuf, missing: usize },

    /// A prompted (DCPT) checkpoint loaded under a foundation configuration.
    #[error(
        "{path}: this is a prompted (DCPT) checkpoint: it has the base tracker and {unexpected} prompt tensors that \
         this foundation configuration ([model.prompt] dcp = false) has no place for. Load it with a prompted \
         configuration (dcp = true)"
    )]
    PromptedCheckpoint { path: PathBuf, unexpected: usize },

    #[error(
        "{path}: tensor `{name}` has dtype {dtype:?}, expected a floating-point or integer tensor"
    )]
    UnsupportedDtype {
        path: PathBuf,
        name: String,
        dtype: candle_core::DType,
    },

    /// An input image batch of the wrong shape, or an empty one (which the kernels cannot run).
    #[error(
        "the {name} batch has shape {found:?}, expected (B, 3, {size}, {size}) with B at least 1"
    )]
    InputShape {
        name: &'static str,
        found: Vec<usize>,
        size: usize,
    },

    #[error(
        "the template batch holds {template} images and the search batch {search}: give equal batches, or one \
         template for every search image"
    )]
    BatchMismatch { template: usize, search: usize },

    #[error("tensor `{name}` is needed by the network but not among the weights")]
    MissingTensor { name: String },

    #[error("MAE initialisation: {0}")]
    MaeInit(String),

    /// Another thread panicked while holding the model's VarMap.
    #[error("the model's VarMap lock is poisoned (a thread panicked while holding it)")]
    Lock,

    #[error(transparent)]
    Save(#[from] dcpt_io::SaveError),

    #[error(
        "`{file}` of `{repo}` is not in the Hugging Face cache at {cache_dir} (offline mode: nothing is downloaded).\n\
         Place it there with, on a machine with network access:\n  \
         huggingface-cli download {repo} {file} --cache-dir {cache_dir}\n\
         or pass the file directly with --init-from PATH."
    )]
    NotInHubCache {
        repo: String,
        file: String,
        cache_dir: PathBuf,
    },
}

pub type Result<T> = std::result::Result<T, ModelError>;

/// How many names a key-mismatch error lists of each kind before the last; the count says how many there are.
pub const LISTED_KEYS: usize = 8;

/// ` [a, b, …, (N more), z]`: the first [`LISTED_KEYS`] names and the last (a checkpoint of another model differs in
/// hundreds; the last one often tells the depth).
fn key_list(keys: &[String]) -> String {
    match keys {
        [] => String::new(),
        _ if keys.len() <= LISTED_KEYS + 1 => format!(" [{}]", keys.join(", ")),
        [.., last] => format!(
            " [{}, … and {} more …, {last}]",
            keys[..LISTED_KEYS].join(", "),
            keys.len() - LISTED_KEYS - 1
        ),
    }
}
