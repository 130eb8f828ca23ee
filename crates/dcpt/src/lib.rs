//! Track a target through video with DCPT, from a program: a ground-station tool, a ROS 2 node, a script.
//!
//! A [`Tracker`] is loaded once from a config and weights ([`Tracker::from_files`]), computing as a
//! [`Compute`] says (resolved once from what was asked and what the machine can do). It is started on a
//! box ([`Tracker::initialize`]) and then given frame after frame ([`Tracker::track`]). [`track_stream`] runs the
//! whole loop over a [`FrameSource`] (a video file, a frame folder, images on stdin) and hands each result to a
//! [`TrackSink`] ([`BoxLines`], [`RenderSink`] or your own); it is what `dcpt track` runs.
//!
//! ```
//! use dcpt::{BoxXywh, Compute, DcptConfig, Tracker};
//! use image::{Rgb, RgbImage};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! // A tiny model with fresh weights, saved as a checkpoint would be.
//! let dir = tempfile::tempdir()?;
//! let config = dir.path().join("tiny.toml");
//! std::fs::write(&config, include_str!("../../../configs/tiny.toml"))?;
//! let cfg = DcptConfig::from_toml_file(&config)?;
//! let weights = dir.path().join("tiny.safetensors");
//! let (varmap, _) = dcpt_model::checkpoint::fresh_varmap_model(&cfg.model, &candle_core::Device::Cpu)?;
//! dcpt_model::checkpoint::save_varmap(&varmap, &weights)?;
//!
//! let mut tracker = Tracker::from_files(&config, &weights, &Compute::cpu_fp32())?;
//! let frame = |shift: u32| {
//!     RgbImage::from_fn(160, 120, |x, y| {
//!         let inside = (40 + shift..70 + shift).contains(&x) && (50..80).contains(&y);
//!         if inside { Rgb([230, 200, 40]) } else { Rgb([20, (x % 50) as u8, (y % 40) as u8]) }
//!     })
//! };
//! let init: BoxXywh = [40.0, 50.0, 30.0, 30.0];
//! tracker.initialize(&frame(0), init)?;
//! for shift in 1..3 {
//!     let [x, y, w, h] = tracker.track(&frame(2 * shift))?;
//!     // The box stays inside the frame, at least the clip margin in size.
//!     assert!(x >= 0.0 && y >= 0.0 && x + w <= 160.0 && y + h <= 120.0 && w >= 10.0 && h >= 10.0);
//! }
//! # Ok(())
//! # }
//! ```

mod error;
mod sinks;
mod stream;
mod tracker;

pub use dcpt_data::BoxXywh;
pub use dcpt_model::{
    Compute, ComputeRequest, DcptConfig, Kernels, Precision, PrecisionRequest, Workload,
};
pub use dcpt_video::{
    check_writable_dir, check_writable_file, FrameSource, RenderTarget, Renderer, Selection,
    SourceFrame, VideoError, RENDER_FPS,
};
pub use error::{Error, Result};
pub use image::{Rgb, RgbImage};
pub use sinks::{BoxLines, RenderSink};
pub use stream::{
    check_init_inside, init_outside_detail, track_stream, SinkError, StreamError, StreamOptions,
    StreamRun, TrackSink, TrackedFrame,
};
pub use tracker::Tracker;
