//! Picks the decoder for a video file from what its bytes say it is.

use std::path::Path;

use crate::container::{self, Container};
use crate::error::{Result, VideoError};
use crate::video::VideoFrames;
use crate::{ffmpeg, mp4_input};

/// Open a video file: 8-bit 4:2:0 (or monochrome) progressive H.264 in MP4/MOV in-process, anything else
/// (other codecs and containers, H.264 High 10, 4:2:2, 4:4:4, interlaced, a mirroring display matrix,
/// fragmented MP4) through ffmpeg (see [`ffmpeg::find_ffmpeg`]).
pub fn open_video(path: &Path) -> Result<Box<dyn VideoFrames>> {
    let container = container::probe(path)?;
    let not_in_process = match &container {
        // The in-process reader takes the samples `moov` indexes; fragments' samples are ffmpeg's.
        Container::Mp4 {
            video: Some(_),
            fragmented: true,
        } => "fragmented MP4 (moof boxes, as streaming recorders write)".to_string(),
        Container::Mp4 {
            video: Some([b'a', b'v', b'c', b'1']),
            ..
        } => match mp4_input::Mp4H264Reader::open(path) {
            Ok(reader) => return Ok(Box::new(reader)),
            Err(VideoError::NotInProcess { what, .. }) => what,
            Err(e) => return Err(e),
        },
        Container::Mp4 {
            video: Some(code), ..
        } => format!("{} in MP4/MOV", container::codec_name(code)),
        Container::Mp4 { video: None, .. } => {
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
        Some(exe) if not_in_process.is_empty() => {
            Ok(Box::new(ffmpeg::FfmpegReader::open(&exe, path)?))
        }
        Some(exe) => Ok(Box::new(
            ffmpeg::FfmpegReader::open(&exe, path)?
                .because(&format!("{not_in_process} is not decoded in-process")),
        )),
        None => Err(VideoError::NeedsFfmpeg {
            path: path.to_path_buf(),
            what: not_in_process,
        }),
    }
}
