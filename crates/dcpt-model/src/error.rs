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

    #[error("{path}: checkpoint does not match the model: {missing_count} missing key(s) [{missing}]{unexpected_note}", missing_count = missing.len(), missing = missing.join(", "), unexpected_note = if unexpected.is_empty() { String::new() } else { format!("; {} unexpected key(s) [{}]", unexpected.len(), unexpected.join(", ")) })]
    KeyMismatch {
        path: PathBuf,
        missing: Vec<String>,
        unexpected: Vec<String>,
    },

    #[error(
        "{path}: tensor `{name}` has dtype {dtype:?}, expected a floating-point or integer tensor"
    )]
    UnsupportedDtype {
        path: PathBuf,
        name: String,
        dtype: candle_core::DType,
    },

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
