//! A decoded video as the rest of the crate sees it, whichever decoder makes its frames.

use image::RgbImage;

use crate::color::ColorSpace;
use crate::error::Result;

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
    /// Degrees clockwise the in-process decoder turns each picture by, from the track's display matrix (0 for
    /// ffmpeg, which applies the matrix itself).
    pub rotation: u32,
}

/// Frames of a video, decoded one at a time in display order.
pub trait VideoFrames {
    /// The next frame, or `None` after the last.
    fn next_frame(&mut self) -> Result<Option<RgbImage>>;
    fn info(&self) -> &VideoInfo;
}
