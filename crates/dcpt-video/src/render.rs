//! Where drawn frames go: an H.264 MP4, a GIF, or a folder of PNGs named by frame index. What is drawn on them
//! is the caller's business; this module only encodes and writes, through a temporary file renamed at the end.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use dcpt_io::{remove_stale_temp_siblings, temp_sibling};
use image::RgbImage;

use crate::error::{Result, VideoError};
use crate::mp4_output::Mp4Writer;
use crate::writable::{check_writable_dir, check_writable_file};

/// What a render writes, chosen by its name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RenderTarget {
    Mp4(PathBuf),
    Gif(PathBuf),
    PngDir(PathBuf),
}

impl RenderTarget {
    /// `.mp4`/`.m4v`/`.mov` an H.264 video, `.gif` a GIF, a name ending in a separator, an existing folder or a
    /// name without extension a folder of PNGs.
    pub fn parse(path: &Path) -> Result<Self> {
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
            Some(other) => {
                return Err(VideoError::UnknownRenderFormat {
                    path: path.to_path_buf(),
                    ext: other.to_string(),
                })
            }
        })
    }

    /// Fail before the work when the target cannot be written.
    pub fn check_writable(&self) -> Result<()> {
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

/// Frame rates a render is written at (frames per second, inclusive). OpenH264 codes 1 to 60 fps and GIF delays
/// are whole hundredths of a second (at most 50 fps shown); the MP4's timestamps carry the rate given.
pub const RENDER_FPS: (f64, f64) = (0.1, 240.0);

/// A GIF is a quick look: frames are scaled down to at most this width (two 320-pixel panels side by side fit).
const GIF_MAX_WIDTH: u32 = 648;

enum Sink {
    Mp4(Box<Mp4Writer<BufWriter<File>>>),
    Gif(gif::Encoder<BufWriter<File>>, u16),
    PngDir,
}

/// Writes frames, as they are, into a [`RenderTarget`].
pub struct Renderer {
    target: RenderTarget,
    sink: Option<Sink>,
    /// The temporary file of an MP4 or GIF, renamed to the target by [`Renderer::finish`].
    tmp: Option<PathBuf>,
    /// Frames written so far.
    pub frames: usize,
}

impl Renderer {
    /// Open the target for frames of `width × height` shown at `fps`.
    pub fn open(target: RenderTarget, width: u32, height: u32, fps: f64) -> Result<Self> {
        let (low, high) = RENDER_FPS;
        if !(fps.is_finite() && (low..=high).contains(&fps)) {
            return Err(VideoError::Invalid(format!(
                "{}: frame rate {fps} is outside {low} to {high} frames per second",
                target.path().display()
            )));
        }
        if let RenderTarget::Mp4(p) | RenderTarget::Gif(p) = &target {
            // A run killed while rendering (kill -9, power cut) leaves its temporary file: removed here when its
            // process is gone.
            remove_stale_temp_siblings(p);
        }
        let (sink, tmp) = match &target {
            RenderTarget::Mp4(p) => {
                let tmp = temp_sibling(p);
                let file =
                    File::create(&tmp).map_err(|e| VideoError::output("creating", &tmp, e))?;
                let writer = Mp4Writer::new(BufWriter::new(file), p, width, height, fps)?;
                (Sink::Mp4(Box::new(writer)), Some(tmp))
            }
            RenderTarget::Gif(p) => {
                let tmp = temp_sibling(p);
                let file =
                    File::create(&tmp).map_err(|e| VideoError::output("creating", &tmp, e))?;
                let (w, h) = gif_size(width, height);
                let mut enc = gif::Encoder::new(BufWriter::new(file), w as u16, h as u16, &[])
                    .map_err(|e| VideoError::gif(p, e))?;
                enc.set_repeat(gif::Repeat::Infinite)
                    .map_err(|e| VideoError::gif(p, e))?;
                // GIF delays are in hundredths of a second.
                let delay = (100.0 / fps).round().clamp(2.0, 65535.0) as u16;
                (Sink::Gif(enc, delay), Some(tmp))
            }
            RenderTarget::PngDir(d) => {
                dcpt_io::create_dir_all(d).map_err(|e| VideoError::output("creating", d, e))?;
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

    /// Write `image` as it is; PNG frames are named by `index`, the frame's index in its source.
    pub fn write_image(&mut self, image: RgbImage, index: usize) -> Result<()> {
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
                    .map_err(|e| VideoError::gif(self.target.path(), e))?;
            }
            Some(Sink::PngDir) => dcpt_data::image_io::write_png(
                &image,
                &self.target.path().join(format!("{index:06}.png")),
            )?,
            None => return Err(VideoError::Invalid("render target already finished".into())),
        }
        self.frames += 1;
        Ok(())
    }

    /// Complete the file (index of an MP4, trailer of a GIF) and move it to its name.
    pub fn finish(mut self) -> Result<RenderTarget> {
        let path = self.target.path().to_path_buf();
        let file = match self.sink.take() {
            Some(Sink::Mp4(w)) => Some(w.finish()?.0),
            Some(Sink::Gif(enc, _)) => {
                Some(enc.into_inner().map_err(|e| VideoError::gif(&path, e))?)
            }
            Some(Sink::PngDir) | None => None,
        };
        // `self.tmp` stays set until the rename, so that a failure on the way (a full disk) leaves no
        // temporary file behind ([`Drop`]).
        if let (Some(file), Some(tmp)) = (file, self.tmp.clone()) {
            let file = file
                .into_inner()
                .map_err(|e| VideoError::output("writing", &tmp, e.into_error()))?;
            file.sync_all()
                .map_err(|e| VideoError::output("writing", &tmp, e))?;
            std::fs::rename(&tmp, &path).map_err(|source| VideoError::Rename {
                from: tmp.clone(),
                to: path.clone(),
                source,
            })?;
            self.tmp = None;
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
