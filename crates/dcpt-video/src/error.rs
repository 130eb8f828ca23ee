use std::path::PathBuf;

/// Everything that can go wrong while reading or writing video and image streams. Each variant names the file
/// (or stream) and, where it applies, the frame.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },

    /// The file is not a container this crate reads, or its structure is broken (truncated, garbage).
    #[error("{}: {message}", path.display())]
    BadFile { path: PathBuf, message: String },

    /// A format that is not decoded in-process and no `ffmpeg` to hand it to.
    #[error("{}: {what} is not decoded in-process (only H.264 in MP4/MOV is) and no `ffmpeg` was found on PATH; install ffmpeg (e.g. `apt install ffmpeg`, `brew install ffmpeg`, or `pip install imageio-ffmpeg` and put its binary on PATH), or convert the video to H.264 MP4", path.display())]
    NeedsFfmpeg { path: PathBuf, what: String },

    /// A frame that could not be decoded; `frame` is 0-based in display order where known, else decode order.
    #[error("{}: frame {frame}: {message}", path.display())]
    Decode {
        path: PathBuf,
        frame: usize,
        message: String,
    },

    /// `ffmpeg` ran and failed.
    #[error("{}: ffmpeg failed ({status}): {stderr}", path.display())]
    Ffmpeg {
        path: PathBuf,
        status: String,
        stderr: String,
    },

    /// A stream of concatenated images (stdin, ffmpeg's pipe) that is cut short or holds something else.
    #[error("{stream}: image {index} (0-based, starting at byte {offset}): {message}")]
    Stream {
        stream: String,
        index: usize,
        offset: u64,
        message: String,
    },

    #[error("{}: encoding: {message}", path.display())]
    Encode { path: PathBuf, message: String },

    #[error("{0}")]
    Invalid(String),
}

pub type Result<T> = std::result::Result<T, VideoError>;

impl VideoError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn bad_file(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::BadFile {
            path: path.into(),
            message: message.into(),
        }
    }
}
