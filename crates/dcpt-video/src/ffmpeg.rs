//! Codecs and containers that are not decoded in-process (H.265, AV1, VP9, MJPEG, MKV, AVI, ...) through an
//! `ffmpeg` executable: it decodes to RGB PNG frames on a pipe, which [`ImageStream`] splits. ffmpeg applies the
//! stream's own colour matrix and range, and turns the picture as the container's display matrix says
//! (autorotate), so frames match what `ffmpeg -i V frames/%06d.png` writes.

use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::thread::JoinHandle;

use image::RgbImage;

use crate::error::{Result, VideoError};
use crate::image_stream::ImageStream;
use crate::video::{VideoFrames, VideoInfo};

/// Environment variable naming the ffmpeg executable to use instead of the one on PATH.
pub const FFMPEG_ENV: &str = "DCPT_FFMPEG";

/// The ffmpeg to run: `$DCPT_FFMPEG` if set, else `ffmpeg` from PATH; `None` when there is none.
pub fn find_ffmpeg() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os(FFMPEG_ENV) {
        let p = PathBuf::from(p);
        return p.is_file().then_some(p);
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .map(|dir| {
            dir.join(if cfg!(windows) {
                "ffmpeg.exe"
            } else {
                "ffmpeg"
            })
        })
        .find(|p| p.is_file())
}

/// Where [`find_ffmpeg`] looked, for a message saying it found none.
pub fn where_looked() -> String {
    match std::env::var_os(FFMPEG_ENV) {
        Some(p) => format!(
            "{FFMPEG_ENV}={} is not a file",
            std::path::Path::new(&p).display()
        ),
        None => format!("not on PATH, and {FFMPEG_ENV} is not set"),
    }
}

/// Frames decoded by an ffmpeg child process.
pub struct FfmpegReader {
    path: PathBuf,
    child: Child,
    frames: ImageStream<BufReader<ChildStdout>>,
    stderr: Option<JoinHandle<String>>,
    finished: bool,
    info: VideoInfo,
}

impl FfmpegReader {
    /// Start `ffmpeg` on `path`'s first video stream.
    pub fn open(ffmpeg: &Path, path: &Path) -> Result<Self> {
        let mut child = Command::new(ffmpeg)
            .args(["-hide_banner", "-nostdin", "-loglevel", "error", "-i"])
            .arg(path)
            .args([
                "-map",
                "0:v:0",
                "-an",
                "-sn",
                "-f",
                "image2pipe",
                "-c:v",
                "png",
                "-pix_fmt",
                "rgb24",
                "-compression_level",
                "0",
                "-",
            ])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| VideoError::io(ffmpeg, e))?;
        let stdout = child.stdout.take().expect("stdout is piped");
        let mut stderr = child.stderr.take().expect("stderr is piped");
        // Read stderr on its own thread so a chatty ffmpeg never blocks on a full pipe.
        let stderr = std::thread::spawn(move || {
            let mut s = String::new();
            let _ = stderr.read_to_string(&mut s);
            s
        });
        let frames = ImageStream::new(
            BufReader::with_capacity(1 << 20, stdout),
            format!("ffmpeg ({})", path.display()),
        );
        Ok(Self {
            path: path.to_path_buf(),
            child,
            frames,
            stderr: Some(stderr),
            finished: false,
            info: VideoInfo {
                width: 0,
                height: 0,
                frames: None,
                fps: None,
                codec: format!("decoded by {}", ffmpeg.display()),
                color: None,
                rotation: 0,
            },
        })
    }

    /// Say in [`VideoInfo::codec`] why the video went to ffmpeg (for the log line).
    pub fn because(mut self, why: &str) -> Self {
        self.info.codec = format!("{why}: {}", self.info.codec);
        self
    }

    fn finish(&mut self) -> Result<()> {
        self.finished = true;
        let status = self
            .child
            .wait()
            .map_err(|e| VideoError::io(&self.path, e))?;
        let stderr = self
            .stderr
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        if !status.success() {
            return Err(VideoError::Ffmpeg {
                path: self.path.clone(),
                status: status.to_string(),
                stderr: stderr.trim().lines().last().unwrap_or("").to_string(),
            });
        }
        Ok(())
    }
}

impl VideoFrames for FfmpegReader {
    fn next_frame(&mut self) -> Result<Option<RgbImage>> {
        if self.finished {
            return Ok(None);
        }
        match self.frames.next_image() {
            Ok(Some(img)) => {
                if self.info.width == 0 {
                    (self.info.width, self.info.height) = img.dimensions();
                }
                Ok(Some(img))
            }
            Ok(None) => {
                self.finish()?;
                Ok(None)
            }
            Err(e) => {
                // ffmpeg's own error explains a cut-off stream better than the splitter.
                let _ = self.child.kill();
                match self.finish() {
                    Err(ffmpeg_error) => Err(ffmpeg_error),
                    Ok(()) => Err(e),
                }
            }
        }
    }

    fn info(&self) -> &VideoInfo {
        &self.info
    }
}

impl Drop for FfmpegReader {
    fn drop(&mut self) {
        if !self.finished {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
