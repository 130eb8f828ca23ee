//! Where a tracker's frames come from: a folder of JPEG/PNG frames, a video file, or a stream of images on
//! stdin, read in order with the frames a run asks for ([`Selection`]: a first frame, a stride, a count).

use std::io::StdinLock;
use std::path::{Path, PathBuf};
use std::time::Instant;

use dcpt_data::benchmarks::list_frames;
use dcpt_data::image_io::read_rgb;
use image::RgbImage;

use crate::error::{Result, VideoError};
use crate::image_stream::ImageStream;
use crate::open::open_video;
use crate::video::VideoFrames;

/// One frame from a source: its 0-based index in the source, the picture, and when it was available.
pub struct SourceFrame {
    pub index: usize,
    pub image: RgbImage,
    /// When its bytes had arrived (before decoding): what per-frame latency is measured from.
    pub arrived: Instant,
}

/// Which frames of a source are tracked: frame `start`, then every `every`-th, at most `max_frames` of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Selection {
    pub start: usize,
    pub every: usize,
    pub max_frames: Option<usize>,
}

impl Default for Selection {
    /// Every frame from the first.
    fn default() -> Self {
        Self {
            start: 0,
            every: 1,
            max_frames: None,
        }
    }
}

impl Selection {
    /// A stride of 0 or a count of 0 would select nothing, so they are refused.
    pub fn new(start: usize, every: usize, max_frames: Option<usize>) -> Result<Self> {
        if every == 0 {
            return Err(VideoError::Invalid(
                "the frame stride must be at least 1".into(),
            ));
        }
        if max_frames == Some(0) {
            return Err(VideoError::Invalid(
                "the frame count must be at least 1".into(),
            ));
        }
        Ok(Self {
            start,
            every,
            max_frames,
        })
    }

    /// How many frames are selected from a source of `len` frames.
    pub fn count(&self, len: usize) -> usize {
        let n = if len > self.start {
            (len - self.start).div_ceil(self.every)
        } else {
            0
        };
        self.max_frames.map_or(n, |m| n.min(m))
    }
}

enum Frames {
    Folder(Vec<PathBuf>),
    Video(Box<dyn VideoFrames>),
    Stdin(ImageStream<StdinLock<'static>>),
}

/// The selected frames, in order, from any of the three inputs.
pub struct FrameSource {
    frames: Frames,
    selection: Selection,
    /// Index of the next frame the source would give.
    next: usize,
    /// Frames handed out so far.
    given: usize,
    /// What the source is, for messages.
    pub name: String,
}

impl FrameSource {
    /// A folder of JPEG/PNG frames in frame order (numbers in names by value: `frame_2` before `frame_10`;
    /// [`list_frames`]), or `-` for concatenated JPEG/PNG
    /// images on stdin, each taken as it arrives.
    pub fn folder_or_stdin(dir: &Path) -> Result<Self> {
        if dir.as_os_str() == "-" {
            let stream = ImageStream::new(std::io::stdin().lock(), "stdin");
            return Ok(Self::new(Frames::Stdin(stream), "stdin".into()));
        }
        let frames = list_frames(dir).map_err(|source| VideoError::ListFrames {
            dir: dir.to_path_buf(),
            source: Box::new(source),
        })?;
        if frames.is_empty() {
            return Err(VideoError::NoFrames {
                dir: dir.to_path_buf(),
            });
        }
        Ok(Self::new(Frames::Folder(frames), dir.display().to_string()))
    }

    /// A video file ([`open_video`]: H.264 MP4/MOV in-process, other formats through ffmpeg).
    pub fn video(path: &Path) -> Result<Self> {
        Ok(Self::new(
            Frames::Video(open_video(path)?),
            path.display().to_string(),
        ))
    }

    fn new(frames: Frames, name: String) -> Self {
        Self {
            frames,
            selection: Selection::default(),
            next: 0,
            given: 0,
            name,
        }
    }

    /// Give only the frames `selection` picks (set before the first frame is read).
    pub fn select(mut self, selection: Selection) -> Self {
        self.selection = selection;
        self
    }

    pub fn selection(&self) -> Selection {
        self.selection
    }

    /// The frame files, in order, when the source is a folder.
    pub fn folder_frames(&self) -> Option<&[PathBuf]> {
        match &self.frames {
            Frames::Folder(f) => Some(f),
            _ => None,
        }
    }

    /// Frames in the source, when known before reading them all.
    pub fn frames_in_source(&self) -> Option<usize> {
        match &self.frames {
            Frames::Folder(f) => Some(f.len()),
            Frames::Video(v) => v.info().frames,
            Frames::Stdin(_) => None,
        }
    }

    /// Frames the selection will give, when the source's length is known.
    pub fn selected_len(&self) -> Option<usize> {
        self.frames_in_source().map(|n| self.selection.count(n))
    }

    /// Images that arrive while tracking runs (stdin): what matters there is each frame's latency.
    pub fn is_live(&self) -> bool {
        matches!(self.frames, Frames::Stdin(_))
    }

    /// Frame rate the source declares.
    pub fn fps(&self) -> Option<f64> {
        match &self.frames {
            Frames::Video(v) => v.info().fps,
            _ => None,
        }
    }

    /// A line on how frames are decoded (video files), for the log.
    pub fn decoder(&self) -> Option<String> {
        match &self.frames {
            Frames::Video(v) => {
                let info = v.info();
                let mut line = match info.color {
                    Some(cs) => format!("{}, {cs}", info.codec),
                    None => info.codec.clone(),
                };
                let turn = match info.rotation {
                    90 => "90° clockwise",
                    180 => "by 180°",
                    270 => "90° counter-clockwise",
                    _ => "",
                };
                if !turn.is_empty() {
                    line += &format!(", turned {turn} as the display matrix says");
                }
                Some(line)
            }
            _ => None,
        }
    }

    /// The next selected frame, or `None` after the last. The first call passes over the frames before
    /// `start` (an error when the source ends before it), later calls over the `every − 1` between two.
    pub fn next_frame(&mut self) -> Result<Option<SourceFrame>> {
        let s = self.selection;
        if s.max_frames.is_some_and(|m| self.given >= m) {
            return Ok(None);
        }
        if self.given == 0 {
            for skipped in 0..s.start {
                if !self.skip()? {
                    return Err(VideoError::StartBeyondEnd {
                        source_name: self.name.clone(),
                        start: s.start,
                        frames: skipped,
                    });
                }
            }
        } else {
            for _ in 1..s.every {
                if !self.skip()? {
                    return Ok(None);
                }
            }
        }
        let frame = self.read()?;
        match &frame {
            Some(_) => self.given += 1,
            // The source holds exactly `start` frames: the start is past its end, as when it holds fewer.
            None if self.given == 0 && s.start > 0 => {
                return Err(VideoError::StartBeyondEnd {
                    source_name: self.name.clone(),
                    start: s.start,
                    frames: s.start,
                })
            }
            None => {}
        }
        Ok(frame)
    }

    /// Pass over one frame without decoding it where the source allows; false at the end.
    fn skip(&mut self) -> Result<bool> {
        let more = match &mut self.frames {
            Frames::Folder(f) => self.next < f.len(),
            Frames::Video(v) => v.next_frame()?.is_some(),
            Frames::Stdin(s) => s.next_encoded()?.is_some(),
        };
        if more {
            self.next += 1;
        }
        Ok(more)
    }

    fn read(&mut self) -> Result<Option<SourceFrame>> {
        let arrived;
        let image = match &mut self.frames {
            Frames::Folder(f) => match f.get(self.next) {
                Some(path) => {
                    arrived = Instant::now();
                    Some(read_rgb(path)?)
                }
                None => return Ok(None),
            },
            Frames::Video(v) => {
                let img = v.next_frame()?;
                arrived = Instant::now();
                img
            }
            Frames::Stdin(s) => {
                let img = s.next_image()?;
                // The splitter returns as soon as the image's last byte is in; decoding is part of the latency.
                arrived = Instant::now();
                img
            }
        };
        Ok(image.map(|image| {
            let index = self.next;
            self.next += 1;
            SourceFrame {
                index,
                image,
                arrived,
            }
        }))
    }

    /// A name for frame `index` in messages: the file for folders, the index otherwise.
    pub fn frame_name(&self, index: usize) -> String {
        match &self.frames {
            Frames::Folder(f) => f
                .get(index)
                .map(|p| p.display().to_string())
                .unwrap_or_else(|| format!("frame {index}")),
            _ => format!("{} frame {index}", self.name),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_selected_frames() {
        let s = |start, every, max| Selection::new(start, every, max).unwrap();
        assert_eq!(s(0, 1, None).count(30), 30);
        assert_eq!(s(5, 2, None).count(30), 13);
        assert_eq!(s(5, 2, Some(4)).count(30), 4);
        assert_eq!(s(5, 1, None).count(3), 0);
        assert!(Selection::new(0, 0, None).is_err());
        assert!(Selection::new(0, 1, Some(0)).is_err());
    }

    #[test]
    fn a_folder_of_unpadded_frame_names_is_read_in_frame_order() {
        let dir = tempfile::tempdir().unwrap();
        for i in 1..=12 {
            let img = image::RgbImage::from_pixel(8, 8, image::Rgb([i as u8 * 10, 0, 0]));
            dcpt_data::image_io::write_png(&img, &dir.path().join(format!("frame_{i}.png")))
                .unwrap();
        }
        let mut source = FrameSource::folder_or_stdin(dir.path()).unwrap();
        let mut reds = Vec::new();
        while let Some(frame) = source.next_frame().unwrap() {
            reds.push(frame.image.get_pixel(0, 0)[0]);
        }
        let want: Vec<u8> = (1..=12).map(|i| i * 10).collect();
        assert_eq!(reds, want);
    }
}
