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
    #[error("{}: {what} is not decoded in-process (only 8-bit 4:2:0 progressive H.264 in MP4/MOV, unfragmented, is) and no `ffmpeg` was found ({}); install ffmpeg (e.g. `apt install ffmpeg`, `brew install ffmpeg`, or `pip install imageio-ffmpeg`) and put it on PATH or set DCPT_FFMPEG=/path/to/ffmpeg, or convert the video elsewhere with `ffmpeg -i IN -c:v libx264 -pix_fmt yuv420p OUT.mp4`", path.display(), crate::ffmpeg::where_looked())]
    NeedsFfmpeg { path: PathBuf, what: String },

    /// An H.264 MP4/MOV the in-process decoder does not take (see [`crate::sps::Sps::not_in_process`], or a
    /// display matrix that is not a quarter turn); [`crate::open_video`] hands it to ffmpeg.
    #[error("{}: {what} is not decoded in-process", path.display())]
    NotInProcess { path: PathBuf, what: String },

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

    #[error("listing frames in {}", dir.display())]
    ListFrames {
        dir: PathBuf,
        source: Box<dcpt_data::DataError>,
    },

    #[error("no .jpg/.jpeg/.png frames in {}", dir.display())]
    NoFrames { dir: PathBuf },

    /// The source ended before the first selected frame (`start` ≥ `frames`).
    #[error("the start frame {start} is past the end: {source_name} has {frames} frames (0 to {})", frames.saturating_sub(1))]
    StartBeyondEnd {
        source_name: String,
        start: usize,
        frames: usize,
    },

    /// A frame file that does not read (the strict reader of `dcpt_data::image_io`), or a PNG that does not
    /// write.
    #[error(transparent)]
    Data(Box<dcpt_data::DataError>),

    #[error("{} is a folder; a file name is expected", path.display())]
    NotAFile { path: PathBuf },

    /// An output that cannot be made: `action` says what was tried ("cannot write", "creating", ...).
    #[error("{action} {}", path.display())]
    Output {
        action: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },

    #[error("{}: .{ext} is not written; give OUT.mp4 (H.264 video), OUT.gif or a folder DIR/ (PNG frames)", path.display())]
    UnknownRenderFormat { path: PathBuf, ext: String },

    #[error("writing {}", path.display())]
    Gif {
        path: PathBuf,
        source: Box<gif::EncodingError>,
    },

    #[error("renaming {} to {}", from.display(), to.display())]
    Rename {
        from: PathBuf,
        to: PathBuf,
        source: std::io::Error,
    },
}

pub type Result<T> = std::result::Result<T, VideoError>;

impl From<dcpt_data::DataError> for VideoError {
    fn from(e: dcpt_data::DataError) -> Self {
        Self::Data(Box::new(e))
    }
}

impl VideoError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn output(
        action: &'static str,
        path: &std::path::Path,
        source: std::io::Error,
    ) -> Self {
        Self::Output {
            action,
            path: path.to_path_buf(),
            source,
        }
    }

    pub(crate) fn gif(path: &std::path::Path, source: gif::EncodingError) -> Self {
        Self::Gif {
            path: path.to_path_buf(),
            source: Box::new(source),
        }
    }

    pub(crate) fn bad_file(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::BadFile {
            path: path.into(),
            message: message.into(),
        }
    }
}
