//! Where `dcpt track` gets frames (a folder, a video file, a stream of images on stdin) and where it draws them
//! (an MP4, a GIF, a folder of PNGs), with the checks that let it fail before the work starts.

use std::fs::File;
use std::io::{BufWriter, StdinLock};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use dcpt_eval::benchmarks::list_frames;
use dcpt_eval::measures::BoxXywh;
use dcpt_eval::render::{draw_box, draw_label, write_png, Rgb, RgbImage};
use dcpt_eval::tracker::load_frame;
use dcpt_io::temp_sibling;
use dcpt_video::{open_video, ImageStream, Mp4Writer, VideoFrames};

/// One frame from a source: its 0-based index in the source, the picture, and when it was available.
pub struct SourceFrame {
    pub index: usize,
    pub image: RgbImage,
    /// When its bytes had arrived (before decoding): what per-frame latency is measured from.
    pub arrived: Instant,
}

enum Frames {
    Folder(Vec<PathBuf>),
    Video(Box<dyn VideoFrames>),
    Stdin(ImageStream<StdinLock<'static>>),
}

/// Frames in order from any of the three inputs.
pub struct FrameSource {
    frames: Frames,
    next: usize,
    /// What the source is, for messages.
    pub name: String,
}

impl FrameSource {
    /// A folder of JPEG/PNG frames (numeric names by value), or `-` for concatenated JPEG/PNG on stdin.
    pub fn folder_or_stdin(dir: &Path) -> anyhow::Result<Self> {
        if dir.as_os_str() == "-" {
            return Ok(Self {
                frames: Frames::Stdin(ImageStream::new(std::io::stdin().lock(), "stdin")),
                next: 0,
                name: "stdin".into(),
            });
        }
        let frames =
            list_frames(dir).with_context(|| format!("listing frames in {}", dir.display()))?;
        if frames.is_empty() {
            bail!("no .jpg/.jpeg/.png frames in {}", dir.display());
        }
        Ok(Self {
            frames: Frames::Folder(frames),
            next: 0,
            name: dir.display().to_string(),
        })
    }

    pub fn video(path: &Path) -> anyhow::Result<Self> {
        let video = open_video(path)?;
        Ok(Self {
            frames: Frames::Video(video),
            next: 0,
            name: path.display().to_string(),
        })
    }

    /// Frames in the source, when known before reading them all.
    pub fn len(&self) -> Option<usize> {
        match &self.frames {
            Frames::Folder(f) => Some(f.len()),
            Frames::Video(v) => v.info().frames,
            Frames::Stdin(_) => None,
        }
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
                Some(match info.color {
                    Some(cs) => format!("{}, {cs}", info.codec),
                    None => info.codec.clone(),
                })
            }
            _ => None,
        }
    }

    /// Pass over one frame without decoding it where the source allows; false at the end.
    pub fn skip(&mut self) -> anyhow::Result<bool> {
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

    /// The next frame, or `None` after the last.
    pub fn next_frame(&mut self) -> anyhow::Result<Option<SourceFrame>> {
        let arrived;
        let image = match &mut self.frames {
            Frames::Folder(f) => match f.get(self.next) {
                Some(path) => {
                    arrived = Instant::now();
                    Some(load_frame(path)?)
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

/// Fail now, not after tracking, when `path` cannot be written: create its folder and a temporary sibling.
pub fn check_writable_file(path: &Path) -> anyhow::Result<()> {
    if path.is_dir() {
        bail!("{} is a folder; a file name is expected", path.display());
    }
    let tmp = temp_sibling(path);
    if let Some(parent) = tmp.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create the folder for {}", path.display()))?;
    }
    File::create(&tmp).with_context(|| format!("cannot write {}", path.display()))?;
    std::fs::remove_file(&tmp).with_context(|| format!("removing {}", tmp.display()))?;
    Ok(())
}

/// Create `dir` if needed and check that files can be made in it.
pub fn check_writable_dir(dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    check_writable_file(&dir.join("probe"))
}

/// What `--render` writes, chosen by its name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RenderTarget {
    Mp4(PathBuf),
    Gif(PathBuf),
    PngDir(PathBuf),
}

impl RenderTarget {
    pub fn parse(path: &Path) -> anyhow::Result<Self> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase());
        let is_dir_name =
            path.to_string_lossy().ends_with(std::path::MAIN_SEPARATOR) || path.is_dir();
        Ok(match ext.as_deref() {
            _ if is_dir_name => Self::PngDir(path.to_path_buf()),
            Some("mp4" | "m4v" | "mov") => Self::Mp4(path.to_path_buf()),
            Some("gif") => Self::Gif(path.to_path_buf()),
            None => Self::PngDir(path.to_path_buf()),
            Some(other) => bail!(
                "--render {}: .{other} is not written; give OUT.mp4 (H.264 video), OUT.gif or a folder DIR/ \
                 (PNG frames)",
                path.display()
            ),
        })
    }

    pub fn check_writable(&self) -> anyhow::Result<()> {
        match self {
            Self::Mp4(p) | Self::Gif(p) => check_writable_file(p),
            Self::PngDir(d) => check_writable_dir(d),
        }
    }

    pub fn path(&self) -> &Path {
        match self {
            Self::Mp4(p) | Self::Gif(p) | Self::PngDir(p) => p,
        }
    }
}

/// A GIF is a quick look: frames are scaled down to at most this width (two 320-pixel panels side by side fit).
const GIF_MAX_WIDTH: u32 = 648;

enum Sink {
    Mp4(Box<Mp4Writer<BufWriter<File>>>),
    Gif(gif::Encoder<BufWriter<File>>, u16),
    PngDir,
}

/// Draws each tracked frame (box, frame index, fps) into the render target.
pub struct Renderer {
    target: RenderTarget,
    sink: Option<Sink>,
    /// The temporary file of an MP4 or GIF, renamed to the target by [`Renderer::finish`].
    tmp: Option<PathBuf>,
    pub frames: usize,
}

impl Renderer {
    /// Open the target for frames of `width × height` shown at `fps`.
    pub fn open(target: RenderTarget, width: u32, height: u32, fps: f64) -> anyhow::Result<Self> {
        let (sink, tmp) = match &target {
            RenderTarget::Mp4(p) => {
                let tmp = temp_sibling(p);
                let file =
                    File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
                let writer = Mp4Writer::new(BufWriter::new(file), p, width, height, fps)?;
                (Sink::Mp4(Box::new(writer)), Some(tmp))
            }
            RenderTarget::Gif(p) => {
                let tmp = temp_sibling(p);
                let file =
                    File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
                let (w, h) = gif_size(width, height);
                let mut enc = gif::Encoder::new(BufWriter::new(file), w as u16, h as u16, &[])
                    .with_context(|| format!("writing {}", p.display()))?;
                enc.set_repeat(gif::Repeat::Infinite)
                    .with_context(|| format!("writing {}", p.display()))?;
                // GIF delays are in hundredths of a second.
                let delay = (100.0 / fps).round().clamp(2.0, 65535.0) as u16;
                (Sink::Gif(enc, delay), Some(tmp))
            }
            RenderTarget::PngDir(d) => {
                std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
                (Sink::PngDir, None)
            }
        };
        Ok(Self {
            target,
            sink: Some(sink),
            tmp,
            frames: 0,
        })
    }

    /// Draw `b` and a label onto `image` and write it; PNG frames are named by their index in the source.
    pub fn write(
        &mut self,
        mut image: RgbImage,
        index: usize,
        b: BoxXywh,
        fps: Option<f64>,
    ) -> anyhow::Result<()> {
        let thickness = (image.width().min(image.height()) / 200).max(2);
        draw_box(&mut image, b, Rgb([0, 255, 0]), thickness);
        let label = match fps {
            Some(f) => format!("frame {index}  {f:.1} fps"),
            None => format!("frame {index}"),
        };
        let size = (image.height() / 24).clamp(12, 48);
        draw_label(&mut image, &label, size);
        self.write_image(image, index)
    }

    /// Write `image` as it is (already annotated); PNG frames are named by `index`.
    pub fn write_image(&mut self, image: RgbImage, index: usize) -> anyhow::Result<()> {
        match self.sink.as_mut() {
            Some(Sink::Mp4(w)) => w.write_frame(&image)?,
            Some(Sink::Gif(enc, delay)) => {
                let (w, h) = gif_size(image.width(), image.height());
                let small = if (w, h) == image.dimensions() {
                    image
                } else {
                    image::imageops::resize(&image, w, h, image::imageops::FilterType::Triangle)
                };
                let mut frame = gif::Frame::from_rgb_speed(w as u16, h as u16, small.as_raw(), 10);
                frame.delay = *delay;
                enc.write_frame(&frame)
                    .with_context(|| format!("writing {}", self.target.path().display()))?;
            }
            Some(Sink::PngDir) => {
                write_png(&image, &self.target.path().join(format!("{index:06}.png")))?
            }
            None => bail!("render target already finished"),
        }
        self.frames += 1;
        Ok(())
    }

    /// Complete the file (index of an MP4, trailer of a GIF) and move it to its name.
    pub fn finish(mut self) -> anyhow::Result<RenderTarget> {
        let path = self.target.path().to_path_buf();
        let file = match self.sink.take() {
            Some(Sink::Mp4(w)) => Some(w.finish()?.0),
            Some(Sink::Gif(enc, _)) => Some(
                enc.into_inner()
                    .with_context(|| format!("writing {}", path.display()))?,
            ),
            Some(Sink::PngDir) | None => None,
        };
        if let (Some(file), Some(tmp)) = (file, self.tmp.take()) {
            let file = file
                .into_inner()
                .map_err(|e| e.into_error())
                .with_context(|| format!("writing {}", tmp.display()))?;
            file.sync_all()
                .with_context(|| format!("writing {}", tmp.display()))?;
            std::fs::rename(&tmp, &path)
                .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
        }
        Ok(self.target.clone())
    }
}

impl Drop for Renderer {
    fn drop(&mut self) {
        // Not finished: leave no half-written temporary file behind.
        if let Some(tmp) = &self.tmp {
            let _ = std::fs::remove_file(tmp);
        }
    }
}

fn gif_size(width: u32, height: u32) -> (u32, u32) {
    if width <= GIF_MAX_WIDTH {
        (width, height)
    } else {
        let h = (height as u64 * GIF_MAX_WIDTH as u64 / width as u64).max(1) as u32;
        (GIF_MAX_WIDTH, h)
    }
}
