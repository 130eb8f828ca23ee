//! The video tracking loop (pytracking's `run_video_generic`): frames from a [`FrameSource`] into the
//! [`Tracker`], each result handed to a [`TrackSink`] as soon as it is known.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use dcpt_data::BoxXywh;
use dcpt_video::{FrameSource, VideoError};
use image::RgbImage;

use crate::error::Error;
use crate::tracker::Tracker;

/// One tracked frame, as a sink receives it.
pub struct TrackedFrame {
    /// Index of the frame in its source (0-based, counting frames the selection passed over).
    pub index: usize,
    /// The frame itself, the sink's to keep or draw on.
    pub image: RgbImage,
    /// The target's box: the initial box on the first frame.
    pub bbox: BoxXywh,
    /// Seconds this frame took: the tracker step, or for a live source the latency from the image's arrival to
    /// its box; on the first frame, from its arrival to the initialised tracker.
    pub seconds: f64,
    /// Frames tracked per second of the run so far, from the second frame on.
    pub fps: Option<f64>,
}

/// Where tracked frames go (a box printer, a renderer, a progress bar, a robot's controller).
pub trait TrackSink {
    /// Take one tracked frame; an error stops the run after this frame.
    fn frame(&mut self, frame: TrackedFrame) -> Result<(), SinkError>;
}

/// An error of a sink, kept as it is.
pub type SinkError = Box<dyn std::error::Error + Send + Sync>;

/// How to run the loop.
#[derive(Debug, Clone, Default)]
pub struct StreamOptions {
    /// The target's box in the first selected frame; it must lie inside it.
    pub init: BoxXywh,
    /// Set (by a Ctrl-C handler, another thread) to stop after the current frame.
    pub stop: Option<Arc<AtomicBool>>,
}

/// Why a run stopped before its source ended.
#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    /// Reading or decoding a frame, or a source that ends before its first selected frame.
    #[error(transparent)]
    Source(#[from] VideoError),

    #[error("{source_name}: no frames{}", if *live { " arrived on stdin" } else { "" })]
    NoFrames { source_name: String, live: bool },

    #[error("initial box {}", init_outside_detail(*init, *width, *height))]
    InitOutside {
        init: BoxXywh,
        width: u32,
        height: u32,
    },

    /// The tracker crops around the previous box in frame coordinates, so a run keeps one frame size.
    #[error("{frame} is {width}x{height} but the first tracked frame was {first_width}x{first_height}: all frames of a run must have one size")]
    SizeChanged {
        frame: String,
        width: u32,
        height: u32,
        first_width: u32,
        first_height: u32,
    },

    #[error(transparent)]
    Initialize(Box<Error>),

    #[error("tracking {frame}")]
    Track { frame: String, source: Box<Error> },

    #[error(transparent)]
    Sink(SinkError),
}

/// `x,y,w,h lies outside the first frame (WxH)` and what part of the box is inside it, if any.
pub fn init_outside_detail(init: BoxXywh, width: u32, height: u32) -> String {
    let [x, y, w, h] = init;
    let (fw, fh) = (width as f64, height as f64);
    let x1 = x.clamp(0.0, fw);
    let y1 = y.clamp(0.0, fh);
    let x2 = (x + w).clamp(0.0, fw);
    let y2 = (y + h).clamp(0.0, fh);
    let hint = if x2 > x1 && y2 > y1 {
        format!("; the part inside is {x1},{y1},{},{}", x2 - x1, y2 - y1)
    } else {
        " and does not overlap it".to_string()
    };
    format!("{x},{y},{w},{h} lies outside the first frame ({width}x{height}){hint}")
}

/// The initial box must lie inside the first frame: the template is cut around it.
pub fn check_init_inside(init: BoxXywh, width: u32, height: u32) -> Result<(), StreamError> {
    let [x, y, w, h] = init;
    if x < 0.0 || y < 0.0 || x + w > width as f64 || y + h > height as f64 {
        return Err(StreamError::InitOutside {
            init,
            width,
            height,
        });
    }
    Ok(())
}

/// What a run tracked, whole or up to the frame where it stopped.
#[derive(Debug)]
pub struct StreamRun {
    /// Source index of each tracked frame.
    pub indices: Vec<usize>,
    pub boxes: Vec<BoxXywh>,
    /// Per frame, as [`TrackedFrame::seconds`].
    pub times: Vec<f64>,
    /// Size of the first frame (0×0 when none was read).
    pub size: (u32, u32),
    /// `Ok` when the source ended or the stop flag was set, else why it stopped.
    pub outcome: Result<(), StreamError>,
}

/// Track the target from `options.init` through every frame `source` gives, handing each to `sink`; stops at the
/// end of the source, when `options.stop` is set, or at the first error (a frame that does not read, one of
/// another size than the first, a failing sink), returning what was tracked before in every case.
pub fn track_stream(
    tracker: &mut Tracker,
    source: &mut FrameSource,
    sink: &mut dyn TrackSink,
    options: &StreamOptions,
) -> StreamRun {
    let mut run = StreamRun {
        indices: Vec::new(),
        boxes: Vec::new(),
        times: Vec::new(),
        size: (0, 0),
        outcome: Ok(()),
    };
    run.outcome = track_into(tracker, source, sink, options, &mut run);
    run
}

fn track_into(
    tracker: &mut Tracker,
    source: &mut FrameSource,
    sink: &mut dyn TrackSink,
    options: &StreamOptions,
    run: &mut StreamRun,
) -> Result<(), StreamError> {
    let started = Instant::now();
    let live = source.is_live();
    let Some(first) = source.next_frame()? else {
        return Err(StreamError::NoFrames {
            source_name: source.name.clone(),
            live,
        });
    };
    let (width, height) = first.image.dimensions();
    check_init_inside(options.init, width, height)?;
    run.size = (width, height);
    tracker
        .initialize(&first.image, options.init)
        .map_err(|e| StreamError::Initialize(Box::new(e)))?;
    let seconds = first.arrived.elapsed().as_secs_f64();
    run.indices.push(first.index);
    run.boxes.push(options.init);
    run.times.push(seconds);
    sink.frame(TrackedFrame {
        index: first.index,
        image: first.image,
        bbox: options.init,
        seconds,
        fps: None,
    })
    .map_err(StreamError::Sink)?;
    let stopped = || {
        options
            .stop
            .as_ref()
            .is_some_and(|s| s.load(Ordering::SeqCst))
    };
    while !stopped() {
        let Some(frame) = source.next_frame()? else {
            return Ok(());
        };
        if frame.image.dimensions() != run.size {
            let (fw, fh) = frame.image.dimensions();
            return Err(StreamError::SizeChanged {
                frame: source.frame_name(frame.index),
                width: fw,
                height: fh,
                first_width: width,
                first_height: height,
            });
        }
        let t = Instant::now();
        let bbox = tracker
            .track(&frame.image)
            .map_err(|source_err| StreamError::Track {
                frame: source.frame_name(frame.index),
                source: Box::new(source_err),
            })?;
        let step = t.elapsed().as_secs_f64();
        // From a live source the time that matters is the latency from the image's arrival to its box.
        let seconds = if live {
            frame.arrived.elapsed().as_secs_f64()
        } else {
            step
        };
        run.indices.push(frame.index);
        run.boxes.push(bbox);
        run.times.push(seconds);
        let fps = run.times.len() as f64 / started.elapsed().as_secs_f64();
        sink.frame(TrackedFrame {
            index: frame.index,
            image: frame.image,
            bbox,
            seconds,
            fps: Some(fps),
        })
        .map_err(StreamError::Sink)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_box_must_be_inside_the_frame() {
        assert!(check_init_inside([0.0, 0.0, 320.0, 180.0], 320, 180).is_ok());
        let err = check_init_inside([300.0, 10.0, 40.0, 20.0], 320, 180)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("outside") && err.contains("300,10,20,20"),
            "{err}"
        );
        let err = check_init_inside([400.0, 10.0, 40.0, 20.0], 320, 180)
            .unwrap_err()
            .to_string();
        assert!(err.contains("does not overlap"), "{err}");
        assert!(check_init_inside([-1.0, 0.0, 10.0, 10.0], 320, 180).is_err());
    }
}
