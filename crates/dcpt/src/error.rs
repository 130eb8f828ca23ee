use std::path::PathBuf;

/// What can go wrong loading a tracker or tracking a frame.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The config TOML at `path` could not be read or parsed; `error` names the file (and the line, for a
    /// parse error), so it is the whole message.
    #[error("{error}")]
    Config {
        path: PathBuf,
        error: dcpt_model::ModelError,
    },

    /// The initial box must lie inside the first frame: the template is cut around it.
    #[error("the initial box {}", crate::stream::init_outside_detail(*init, *width, *height))]
    InitOutside {
        init: dcpt_data::BoxXywh,
        width: u32,
        height: u32,
    },

    /// A frame of another size than the first: boxes are carried from frame to frame in its pixels.
    #[error(
        "a {width}x{height} frame after a first frame of {first_width}x{first_height}: all frames of a run must \
         have one size"
    )]
    FrameSize {
        width: u32,
        height: u32,
        first_width: u32,
        first_height: u32,
    },

    /// A frame under the clip margin on a side: no box of that size fits inside it.
    #[error("a {width}x{height} frame: the tracker keeps boxes at least {margin} px on a side inside the frame, so both sides must be at least that")]
    FrameTooSmall {
        width: u32,
        height: u32,
        margin: f64,
    },

    /// Loading the weights, cutting a crop, running the model.
    #[error(transparent)]
    Tracking(#[from] dcpt_eval::EvalError),
}

pub type Result<T> = std::result::Result<T, Error>;
