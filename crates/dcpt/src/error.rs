use std::path::PathBuf;

/// What can go wrong loading a tracker or tracking a frame.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("reading config {}", path.display())]
    Config {
        path: PathBuf,
        source: dcpt_model::ModelError,
    },

    /// Loading the weights, cutting a crop, running the model.
    #[error(transparent)]
    Tracking(#[from] dcpt_eval::EvalError),
}

pub type Result<T> = std::result::Result<T, Error>;
