//! Video in and out for `dcpt track`.
//!
//! - [`mp4_input`]: H.264 in MP4/MOV (High profile, B-frames) demuxed with `mp4` and decoded in-process with
//!   OpenH264, frames in display order, converted to RGB with the stream's declared matrix and range ([`color`],
//!   [`sps`]) as ffmpeg converts them.
//! - [`ffmpeg`]: every other codec and container, through an `ffmpeg` found on PATH.
//! - [`container`]: tells the two apart and reports truncated or foreign files.
//! - [`image_stream`]: concatenated JPEG/PNG images from a pipe, split as they arrive.
//! - [`mp4_output`]: annotated H.264 MP4 (OpenH264 encoder, `mp4` muxer).

pub mod color;
pub mod container;
pub mod error;
pub mod ffmpeg;
pub mod image_stream;
pub mod mp4_input;
pub mod mp4_output;
pub mod sps;

use std::path::Path;

use image::RgbImage;

pub use color::{ColorSpace, Matrix};
pub use container::Container;
pub use error::{Result, VideoError};
pub use image_stream::ImageStream;
pub use mp4_output::Mp4Writer;

/// What is known about a video before (or while) it is decoded.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoInfo {
    /// Frame size as the container declares it (0 until the first frame when it does not).
    pub width: u32,
    pub height: u32,
    /// Number of frames, when the container says.
    pub frames: Option<usize>,
    pub fps: Option<f64>,
    /// Which codec and decoder.
    pub codec: String,
    /// The YUV → RGB conversion applied, when done in-process.
    pub color: Option<ColorSpace>,
}

/// Frames of a video, decoded one at a time in display order.
pub trait VideoFrames {
    /// The next frame, or `None` after the last.
    fn next_frame(&mut self) -> Result<Option<RgbImage>>;
    fn info(&self) -> &VideoInfo;
}

/// Open a video file: H.264 in MP4/MOV in-process, anything else through ffmpeg (see [`ffmpeg::find_ffmpeg`]).
pub fn open_video(path: &Path) -> Result<Box<dyn VideoFrames>> {
    let container = container::probe(path)?;
    let not_in_process = match &container {
        Container::Mp4 {
            video: Some([b'a', b'v', b'c', b'1']),
        } => {
            return Ok(Box::new(mp4_input::Mp4H264Reader::open(path)?));
        }
        Container::Mp4 { video: Some(code) } => format!("{} in MP4/MOV", container::codec_name(code)),
        Container::Mp4 { video: None } => {
            return Err(VideoError::BadFile {
                path: path.to_path_buf(),
                message: "the MP4/MOV file has no video track".into(),
            })
        }
        Container::Other(Some(kind)) => format!("a {kind} file"),
        Container::Other(None) => match ffmpeg::find_ffmpeg() {
            Some(_) => String::new(),
            None => {
                return Err(VideoError::BadFile {
                    path: path.to_path_buf(),
                    message: "not a video file this build reads (not MP4/MOV, nor MKV, AVI, TS or another \
                              container ffmpeg could take); if it is a video in another format, install ffmpeg"
                        .into(),
                })
            }
        },
    };
    match ffmpeg::find_ffmpeg() {
        Some(exe) => Ok(Box::new(ffmpeg::FfmpegReader::open(&exe, path)?)),
        None => Err(VideoError::NeedsFfmpeg {
            path: path.to_path_buf(),
            what: not_in_process,
        }),
    }
}
