//! Frames in and out for tracking: where a tracker's frames come from and where drawn frames go.
//!
//! - [`frame_source`]: [`FrameSource`], the selected frames of a frame folder, a video file or an image stream
//!   on stdin, in order.
//! - [`render`]: [`Renderer`] writes frames into a [`RenderTarget`] (MP4, GIF or a PNG folder); [`writable`]
//!   checks outputs before the work starts.
//! - [`mp4_input`]: H.264 in MP4/MOV (High profile, B-frames) demuxed with `mp4` and decoded in-process with
//!   OpenH264, frames in display order, converted to RGB with the stream's declared matrix and range ([`color`],
//!   [`sps`]) as ffmpeg converts them.
//! - [`ffmpeg`]: every other codec and container, through an `ffmpeg` found on PATH.
//! - [`container`]: tells the two apart and reports truncated or foreign files.
//! - [`image_stream`]: concatenated JPEG/PNG images from a pipe, split as they arrive.
//! - [`mp4_output`]: annotated H.264 MP4 (OpenH264 encoder, `mp4` muxer).

//!
//! It knows frames and files only (`dcpt-data` for the frame-folder order and the strict image reader,
//! `dcpt-io` for atomic writes): no model, no tracker, no drawing.
//!
//! ```
//! use dcpt_video::{FrameSource, RenderTarget, Renderer, Selection};
//! use image::{Rgb, RgbImage};
//!
//! let dir = tempfile::tempdir()?;
//! for i in 0..5u8 {
//!     let frame = RgbImage::from_pixel(32, 24, Rgb([i * 40, 0, 0]));
//!     dcpt_data::image_io::write_png(&frame, &dir.path().join(format!("{i}.png")))?;
//! }
//! // Frames 1 and 3: from frame 1, every second one, at most two.
//! let mut source = FrameSource::folder_or_stdin(dir.path())?.select(Selection::new(1, 2, Some(2))?);
//! assert_eq!(source.selected_len(), Some(2));
//! let out = RenderTarget::parse(&dir.path().join("out/"))?;
//! let mut renderer = Renderer::open(out, 32, 24, 30.0)?;
//! while let Some(frame) = source.next_frame()? {
//!     renderer.write_image(frame.image, frame.index)?;
//! }
//! assert_eq!(renderer.frames, 2);
//! assert!(dir.path().join("out/000003.png").is_file());
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod color;
pub mod container;
pub mod error;
pub mod ffmpeg;
pub mod frame_source;
pub mod image_stream;
pub mod mp4_input;
pub mod mp4_output;
pub mod open;
pub mod render;
pub mod sps;
pub mod video;
pub mod writable;

pub use color::{ColorSpace, Matrix};
pub use container::Container;
pub use error::{Result, VideoError};
pub use frame_source::{FrameSource, Selection, SourceFrame};
pub use image_stream::ImageStream;
pub use mp4_output::Mp4Writer;
pub use open::open_video;
pub use render::{RenderTarget, Renderer, RENDER_FPS};
pub use video::{VideoFrames, VideoInfo};
pub use writable::{check_writable_dir, check_writable_file};
