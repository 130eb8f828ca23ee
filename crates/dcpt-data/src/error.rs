//! The one error type of the crate.

use std::path::PathBuf;

/// Everything that can go wrong while reading, sampling or processing data.
///
/// Errors about files carry the path and, where it applies, the 1-based line number so a user can open the file
/// and see the offending row.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}:{line}: {message}")]
    Parse {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{path}: {message}")]
    Format { path: PathBuf, message: String },
    #[error("{path}: cannot decode image: {message}")]
    Image { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Encode {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error("invalid crop: {0}")]
    Crop(String),
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A `[data]` setting out of its range: the key and what was expected.
    #[error("invalid configuration: `{key}` {message}")]
    ConfigField { key: &'static str, message: String },
    #[error("no usable data: {0}")]
    Empty(String),
    /// A benchmark that cannot be used as asked (unknown name, missing sequence or frames).
    #[error("{0}")]
    Benchmark(String),
    /// No known directory layout fits a benchmark root.
    #[error("no {benchmark} layout found under {}; looked for:\n  {}", root.display(), looked_for.join("\n  "))]
    Layout {
        benchmark: String,
        root: PathBuf,
        looked_for: Vec<String>,
    },
    /// A frame of a tracked sequence whose size is not the size of the sequence's first frame.
    #[error(
        "{}: {}x{} pixels, but the first frame of its sequence, {}, is {}x{}: a tracked sequence needs one frame \
         size (its boxes and the tracker's state are pixel positions, which mean another place in a frame of \
         another size)",
        frame.display(), size.0, size.1, first.display(), first_size.0, first_size.1
    )]
    MixedFrameSizes {
        frame: PathBuf,
        size: (u32, u32),
        first: PathBuf,
        first_size: (u32, u32),
    },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

impl DataError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn parse(path: impl Into<PathBuf>, line: usize, message: impl Into<String>) -> Self {
        Self::Parse {
            path: path.into(),
            line,
            message: message.into(),
        }
    }

    pub(crate) fn format(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::Format {
            path: path.into(),
            message: message.into(),
        }
    }
}

pub type Result<T> = std::result::Result<T, DataError>;
