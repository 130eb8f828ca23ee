//! The one error type of the crate.

use std::path::PathBuf;

/// Everything that can stop a training run. Errors about files name the file; numeric failures name the step.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),

    #[error(transparent)]
    Model(#[from] dcpt_model::ModelError),

    #[error(transparent)]
    Save(#[from] dcpt_io::SaveError),

    #[error(transparent)]
    Data(#[from] dcpt_data::DataError),

    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// A bad `[train]` or `[data]` setting; the message starts with the line (where known) and the table.
    #[error("config {origin}: {message}")]
    Config { origin: String, message: String },

    #[error("{path}: {message}")]
    Checkpoint { path: PathBuf, message: String },

    #[error(
        "non-finite {what} ({value}) at step {step} (epoch {epoch}); the run stopped, the last good checkpoint \
         is kept{last_note}",
        last_note = match last_checkpoint {
            Some(p) => format!(" at {}", p.display()),
            None => " (none was written yet)".to_string(),
        }
    )]
    NonFinite {
        what: &'static str,
        value: f64,
        step: u64,
        epoch: usize,
        last_checkpoint: Option<PathBuf>,
    },

    #[error("{0}")]
    Usage(String),
}

impl TrainError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn checkpoint(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::Checkpoint {
            path: path.into(),
            message: message.into(),
        }
    }
}

pub type Result<T> = std::result::Result<T, TrainError>;
