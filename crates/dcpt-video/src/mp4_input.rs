//! H.264 in MP4/MOV, decoded in-process: samples are read with `mp4` in decode order and turned from
//! length-prefixed NAL units into an Annex B stream for OpenH264, which returns pictures in display order (its
//! reorder buffer holds B-frames' references back); they are converted to RGB with the declared colour space
//! (luma only for monochrome streams) and turned as the track's display matrix says, as ffmpeg's autorotate does.
//! Streams OpenH264 does not decode (more than 8 bits, 4:2:2, 4:4:4, field coding) and display matrices other
//! than a quarter turn are refused with [`VideoError::NotInProcess`] before any frame, for ffmpeg to take.

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use image::RgbImage;
use openh264::decoder::{Decoder, DecoderConfig, Flush};
use openh264::formats::YUVSource;
use openh264::OpenH264API;

use crate::color::{ColorSpace, YuvToRgb};
use crate::error::{Result, VideoError};
use crate::sps::{parse_sps, Sps};
use crate::video::{VideoFrames, VideoInfo};

const START_CODE: [u8; 4] = [0, 0, 0, 1];

/// Run a call into the `mp4` crate, which panics on some corrupt tables (a zero timescale, a missing `stts`
/// entry): the panic becomes an error naming the file, and its message is not printed.
fn guarded<T>(path: &Path, what: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    std::panic::set_hook(hook);
    result.unwrap_or_else(|payload| {
        let reason = payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_default();
        Err(VideoError::bad_file(
            path,
            format!("corrupt MP4 tables ({what}): {reason}"),
        ))
    })
}

/// Length-prefixed NAL units (the MP4 `avcC` layout) of one sample.
fn split_length_prefixed(sample: &[u8], length_size: usize) -> Option<Vec<&[u8]>> {
    let mut nals = Vec::new();
    let mut pos = 0;
    while pos < sample.len() {
        let len_bytes = sample.get(pos..pos + length_size)?;
        let len = len_bytes
            .iter()
            .fold(0usize, |acc, &b| (acc << 8) | b as usize);
        pos += length_size;
        nals.push(sample.get(pos..pos + len)?);
        pos += len;
    }
    Some(nals)
}

/// An OpenH264 error without the crate's "Backtraces enabled." tail (its `Display` carries no backtrace, only
/// that line, which reads like a crash dump in a user's message).
fn decoder_message(e: &openh264::Error) -> String {
    let text = e.to_string();
    let text = text
        .trim_start_matches("OpenH264 encountered an error. ")
        .trim_end_matches(". Backtraces enabled.")
        .trim_end_matches(". User Message:None");
    format!("OpenH264 error ({text})")
}

/// A picture turn given by a track's display matrix, as ffmpeg's autorotate applies it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Turn {
    None,
    /// 90° clockwise (`-display_rotation 270`, matrix b = 1, c = −1).
    Clockwise90,
    Half,
    /// 90° counter-clockwise (`-display_rotation 90`, matrix b = −1, c = 1).
    CounterClockwise90,
}

impl Turn {
    /// The turn of a `tkhd` matrix (16.16 fixed point a, b, c, d; scaling ignored, as ffmpeg ignores it), or
    /// `None` for a mirror or an angle that is not a multiple of 90°.
    pub fn from_matrix(a: i32, b: i32, c: i32, d: i32) -> Option<Self> {
        match (a.signum(), b.signum(), c.signum(), d.signum()) {
            (1, 0, 0, 1) => Some(Self::None),
            (-1, 0, 0, -1) => Some(Self::Half),
            (0, -1, 1, 0) => Some(Self::CounterClockwise90),
            (0, 1, -1, 0) => Some(Self::Clockwise90),
            _ => None,
        }
    }

    /// Degrees clockwise.
    pub fn degrees(self) -> u32 {
        match self {
            Self::None => 0,
            Self::Clockwise90 => 90,
            Self::Half => 180,
            Self::CounterClockwise90 => 270,
        }
    }

    fn apply(self, image: RgbImage) -> RgbImage {
        match self {
            Self::None => image,
            Self::Clockwise90 => image::imageops::rotate90(&image),
            Self::Half => image::imageops::rotate180(&image),
            Self::CounterClockwise90 => image::imageops::rotate270(&image),
        }
    }

    fn swaps_sides(self) -> bool {
        matches!(self, Self::Clockwise90 | Self::CounterClockwise90)
    }
}

/// How decoded pictures become RGB frames: colour conversion, chroma or not, and the display turn.
struct Conversion {
    convert: YuvToRgb,
    color: ColorSpace,
    monochrome: bool,
    turn: Turn,
}

impl Conversion {
    fn to_rgb(&self, yuv: &impl YUVSource) -> RgbImage {
        let (w, h) = yuv.dimensions();
        let (sy, su, sv) = yuv.strides();
        let image = if self.monochrome {
            self.convert.convert_luma(yuv.y(), sy, w as u32, h as u32)
        } else {
            self.convert.convert_420(
                [yuv.y(), yuv.u(), yuv.v()],
                [sy, su, sv],
                w as u32,
                h as u32,
            )
        };
        self.turn.apply(image)
    }

    /// Follow an SPS (in the header or inside the stream).
    fn follow(&mut self, sps: &Sps) {
        let color = sps.signal.color_space();
        if color != self.color {
            self.color = color;
            self.convert = YuvToRgb::new(color);
        }
        self.monochrome = sps.is_monochrome();
    }
}

/// Decoded frames of an H.264 track in display order.
pub struct Mp4H264Reader {
    path: PathBuf,
    reader: mp4::Mp4Reader<BufReader<File>>,
    track_id: u32,
    length_size: usize,
    /// Next sample to feed (1-based, as `mp4` counts).
    next_sample: u32,
    decoder: Decoder,
    conversion: Conversion,
    /// Pictures decoded ahead of the caller (OpenH264 returns them in display order, reordering B-frames).
    ready: std::collections::VecDeque<RgbImage>,
    flushed: bool,
    returned: usize,
    info: VideoInfo,
}

impl Mp4H264Reader {
    /// Open the first H.264 video track of an MP4/MOV file (structure already checked by
    /// [`crate::container::probe`]).
    pub fn open(path: &Path) -> Result<Self> {
        guarded(path, "index", || Self::open_unguarded(path))
    }

    fn open_unguarded(path: &Path) -> Result<Self> {
        let file = File::open(path).map_err(|e| VideoError::io(path, e))?;
        let size = file.metadata().map_err(|e| VideoError::io(path, e))?.len();
        let reader = mp4::Mp4Reader::read_header(BufReader::new(file), size)
            .map_err(|e| VideoError::bad_file(path, format!("reading the MP4 structure: {e}")))?;
        let track = reader
            .tracks()
            .values()
            .filter(|t| matches!(t.media_type(), Ok(mp4::MediaType::H264)))
            .min_by_key(|t| t.track_id())
            .ok_or_else(|| VideoError::bad_file(path, "no H.264 video track"))?;
        let avc1 = track
            .trak
            .mdia
            .minf
            .stbl
            .stsd
            .avc1
            .as_ref()
            .ok_or_else(|| {
                VideoError::bad_file(path, "the H.264 track has no avc1 sample entry")
            })?;
        let avcc = &avc1.avcc;
        let length_size = avcc.length_size_minus_one as usize + 1;
        if !matches!(length_size, 1 | 2 | 4) {
            return Err(VideoError::bad_file(
                path,
                format!("avcC NAL length size {length_size} (expected 1, 2 or 4)"),
            ));
        }
        let track_id = track.track_id();
        let frames = track.sample_count() as usize;
        let secs = track.duration().as_secs_f64();
        let fps = (secs > 0.0 && frames > 0).then(|| frames as f64 / secs);
        let m = &track.trak.tkhd.matrix;
        let turn = Turn::from_matrix(m.a, m.b, m.c, m.d).ok_or_else(|| VideoError::NotInProcess {
            path: path.to_path_buf(),
            what: format!(
                "a display matrix that mirrors the picture or turns it by other than a multiple of 90° \
                 (a {} b {} c {} d {})",
                m.a, m.b, m.c, m.d
            ),
        })?;
        let (mut width, mut height) = (track.width() as u32, track.height() as u32);
        if turn.swaps_sides() {
            (width, height) = (height, width);
        }

        let mut conversion = Conversion {
            convert: YuvToRgb::new(ColorSpace::default()),
            color: ColorSpace::default(),
            monochrome: false,
            turn,
        };
        let mut header = Vec::new();
        for sps in &avcc.sequence_parameter_sets {
            if let Some(sps) = parse_sps(&sps.bytes) {
                if let Some(what) = sps.not_in_process() {
                    return Err(VideoError::NotInProcess {
                        path: path.to_path_buf(),
                        what,
                    });
                }
                conversion.follow(&sps);
            }
            header.extend_from_slice(&START_CODE);
            header.extend_from_slice(&sps.bytes);
        }
        for pps in &avcc.picture_parameter_sets {
            header.extend_from_slice(&START_CODE);
            header.extend_from_slice(&pps.bytes);
        }
        // No flush after each packet: flushing while B-frames wait for their later reference breaks the
        // reorder buffer. The remaining pictures are flushed once after the last sample.
        let config = DecoderConfig::new().flush_after_decode(Flush::NoFlush);
        let mut decoder =
            Decoder::with_api_config(OpenH264API::from_source(), config).map_err(|e| {
                VideoError::bad_file(
                    path,
                    format!("starting the H.264 decoder: {}", decoder_message(&e)),
                )
            })?;
        if !header.is_empty() {
            decoder.decode(&header).map_err(|e| {
                VideoError::bad_file(
                    path,
                    format!(
                        "the stream's SPS/PPS do not decode: {}",
                        decoder_message(&e)
                    ),
                )
            })?;
        }
        let info = VideoInfo {
            width,
            height,
            frames: Some(frames),
            fps,
            codec: "H.264 (in-process, OpenH264)".into(),
            color: Some(conversion.color),
            rotation: turn.degrees(),
        };
        Ok(Self {
            path: path.to_path_buf(),
            reader,
            track_id,
            length_size,
            next_sample: 1,
            decoder,
            conversion,
            ready: Default::default(),
            flushed: false,
            returned: 0,
            info,
        })
    }

    fn frame_error(&self, message: impl Into<String>) -> VideoError {
        VideoError::Decode {
            path: self.path.clone(),
            frame: self.returned + self.ready.len(),
            message: message.into(),
        }
    }

    /// Feed the next sample; false when all samples were fed.
    fn feed_sample(&mut self) -> Result<bool> {
        let total = self.info.frames.unwrap_or(0) as u32;
        if self.next_sample > total {
            return Ok(false);
        }
        let id = self.next_sample;
        self.next_sample += 1;
        let (reader, track_id) = (&mut self.reader, self.track_id);
        let read = guarded(&self.path, "sample table", || {
            Ok(reader.read_sample(track_id, id))
        })?;
        let sample = read
            .map_err(|e| self.frame_error(format!("reading sample {id}: {e}")))?
            .ok_or_else(|| self.frame_error(format!("sample {id} is missing")))?;
        let nals = split_length_prefixed(&sample.bytes, self.length_size).ok_or_else(|| {
            self.frame_error(format!(
                "sample {id}: NAL unit lengths run past the sample (corrupt data)"
            ))
        })?;
        let mut annex_b = Vec::with_capacity(sample.bytes.len() + 4 * nals.len());
        for nal in nals {
            // An SPS inside the stream may change the colour description or the format.
            if nal.first().is_some_and(|b| b & 0x1f == 7) {
                if let Some(sps) = parse_sps(nal) {
                    if let Some(what) = sps.not_in_process() {
                        return Err(self.frame_error(format!(
                            "sample {id}: the stream switches to {what}, which is not decoded in-process; \
                             convert it with ffmpeg (e.g. `ffmpeg -i IN -c:v libx264 -pix_fmt yuv420p OUT.mp4`)"
                        )));
                    }
                    self.conversion.follow(&sps);
                }
            }
            annex_b.extend_from_slice(&START_CODE);
            annex_b.extend_from_slice(nal);
        }
        let frame = self.returned + self.ready.len();
        let path = &self.path;
        let decoded = self
            .decoder
            .decode(&annex_b)
            .map_err(|e| VideoError::Decode {
                path: path.clone(),
                frame,
                message: format!(
                    "H.264 decoding failed at sample {id}: {}",
                    decoder_message(&e)
                ),
            })?;
        if let Some(yuv) = decoded {
            self.ready.push_back(self.conversion.to_rgb(&yuv));
        }
        Ok(true)
    }

    fn flush(&mut self) -> Result<()> {
        self.flushed = true;
        let frames = self
            .decoder
            .flush_remaining()
            .map_err(|e| VideoError::Decode {
                path: self.path.clone(),
                frame: self.returned,
                message: format!("H.264 decoder flush failed: {}", decoder_message(&e)),
            })?
            .iter()
            .map(|yuv| self.conversion.to_rgb(yuv))
            .collect::<Vec<_>>();
        self.ready.extend(frames);
        Ok(())
    }
}

impl VideoFrames for Mp4H264Reader {
    fn next_frame(&mut self) -> Result<Option<RgbImage>> {
        while self.ready.is_empty() && !self.flushed {
            if !self.feed_sample()? {
                self.flush()?;
            }
        }
        let img = self.ready.pop_front();
        if img.is_some() {
            self.returned += 1;
        } else if let Some(total) = self.info.frames {
            if self.returned < total {
                return Err(VideoError::Decode {
                    path: self.path.clone(),
                    frame: self.returned,
                    message: format!(
                        "the decoder returned {} pictures for {total} samples (corrupt or unsupported stream)",
                        self.returned
                    ),
                });
            }
        }
        Ok(img)
    }

    fn info(&self) -> &VideoInfo {
        &self.info
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_length_prefixed_units() {
        let sample = [0, 0, 0, 2, 0x65, 1, 0, 0, 0, 1, 0x41];
        assert_eq!(
            split_length_prefixed(&sample, 4).unwrap(),
            vec![&[0x65, 1][..], &[0x41][..]]
        );
        assert!(split_length_prefixed(&sample[..5], 4).is_none());
        assert!(split_length_prefixed(&sample[..8], 4).is_none());
        assert_eq!(split_length_prefixed(&[3, 9, 0], 1), None);
    }
}
