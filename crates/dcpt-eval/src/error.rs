use std::path::PathBuf;

/// Everything that can go wrong while loading benchmarks, scoring results, tracking or plotting.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },

    /// A text file with a bad line; `line` is 1-based.
    #[error("{}:{line}: {message}", path.display())]
    Parse {
        path: PathBuf,
        line: usize,
        message: String,
    },

    /// A file whose content is wrong as a whole (empty, inconsistent lengths, ...).
    #[error("{}: {message}", path.display())]
    BadFile { path: PathBuf, message: String },

    #[error("{0}")]
    Invalid(String),

    /// Sequences of a benchmark run that cannot be tracked (unreadable annotation, missing frames, frames of
    /// mixed sizes); nothing was tracked.
    #[error(
        "{} of the {of} sequences to track cannot be tracked, so none was:\n  {}",
        sequences.len(),
        sequences.iter().map(|(name, e)| format!("{name}: {e}")).collect::<Vec<_>>().join("\n  ")
    )]
    Untrackable {
        of: usize,
        sequences: Vec<(String, dcpt_data::DataError)>,
    },

    /// Tracking one sequence of a benchmark failed part way (the sequences before it are written and kept).
    #[error("sequence {sequence} (annotation {}): {source}", anno.display())]
    InSequence {
        sequence: String,
        anno: PathBuf,
        source: Box<EvalError>,
    },

    #[error("reading {}", path.display())]
    ReadDir {
        path: PathBuf,
        source: std::io::Error,
    },

    /// A checkpoint that did not load into the config's model.
    #[error("loading weights {}", path.display())]
    Weights {
        path: PathBuf,
        source: Box<EvalError>,
    },

    /// Another live run holds the results folder's lock (`pid` as it recorded it, when readable).
    #[error(
        "{} is held by another run ({}); wait for it to finish or stop it",
        lock.display(),
        pid.map_or_else(|| "pid unknown".to_string(), |p| format!("process {p}"))
    )]
    Locked { lock: PathBuf, pid: Option<u32> },

    #[error("plot {}: {message}", path.display())]
    Plot { path: PathBuf, message: String },

    #[error(transparent)]
    Data(#[from] dcpt_data::DataError),

    #[error(transparent)]
    Candle(#[from] candle_core::Error),

    /// An error raised by a box predictor implemented outside this crate (the model adapter).
    #[error("predictor: {0}")]
    Predictor(String),
}

pub type Result<T> = std::result::Result<T, EvalError>;

impl EvalError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }
}
