//! Ready-made [`TrackSink`]s: one box line per frame into any writer, and the annotated render of the frames.

use std::io::Write;

use dcpt_data::BoxXywh;
use dcpt_eval::render::annotate_tracked_frame;
use dcpt_eval::results::format_boxes;
use dcpt_video::{RenderTarget, Renderer, VideoError};

use crate::stream::{SinkError, TrackSink, TrackedFrame};

/// Writes `x,y,w,h` for each frame and flushes, so a reader at the other end of a pipe sees each box at once.
pub struct BoxLines<W: Write> {
    writer: W,
}

impl<W: Write> BoxLines<W> {
    pub fn new(writer: W) -> Self {
        Self { writer }
    }

    /// One line for `bbox`, flushed.
    pub fn write_box(&mut self, bbox: BoxXywh) -> std::io::Result<()> {
        self.writer.write_all(format_boxes(&[bbox]).as_bytes())?;
        self.writer.flush()
    }
}

impl<W: Write> TrackSink for BoxLines<W> {
    fn frame(&mut self, frame: TrackedFrame) -> Result<(), SinkError> {
        Ok(self.write_box(frame.bbox)?)
    }
}

/// Draws each frame's box, index and tracking rate, and writes it into a [`RenderTarget`], opened on the first
/// frame at its size.
pub struct RenderSink {
    target: RenderTarget,
    fps: f64,
    renderer: Option<Renderer>,
}

impl RenderSink {
    /// The render is played at `fps` frames per second.
    pub fn new(target: RenderTarget, fps: f64) -> Self {
        Self {
            target,
            fps,
            renderer: None,
        }
    }

    /// Complete the file: the target and how many frames it holds, or `None` when no frame came.
    pub fn finish(self) -> Result<Option<(RenderTarget, usize)>, VideoError> {
        match self.renderer {
            Some(r) => {
                let frames = r.frames;
                Ok(Some((r.finish()?, frames)))
            }
            None => Ok(None),
        }
    }
}

impl TrackSink for RenderSink {
    fn frame(&mut self, frame: TrackedFrame) -> Result<(), SinkError> {
        let mut image = frame.image;
        let renderer = match self.renderer.as_mut() {
            Some(r) => r,
            None => self.renderer.insert(Renderer::open(
                self.target.clone(),
                image.width(),
                image.height(),
                self.fps,
            )?),
        };
        annotate_tracked_frame(&mut image, frame.index, frame.bbox, frame.fps);
        renderer.write_image(image, frame.index)?;
        Ok(())
    }
}
