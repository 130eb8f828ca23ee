//! Annotated video out: RGB frames → BT.601 limited-range YUV 4:2:0 (declared so in the stream's VUI) →
//! OpenH264 (I and P frames, every frame coded) → an MP4 with one H.264 track. The writer is any seekable sink;
//! the caller makes the file atomic (temporary name, renamed when [`Mp4Writer::finish`] succeeds).

use std::io::{Seek, Write};
use std::path::{Path, PathBuf};

use image::RgbImage;
use openh264::encoder::{
    BitRate, Encoder, EncoderConfig, FrameRate, FrameType, RateControlMode, VuiConfig,
};
use openh264::formats::{RgbSliceU8, YUVBuffer};
use openh264::OpenH264API;

use crate::error::{Result, VideoError};

/// Media timescale of the track (ticks per second): 90 kHz, as MPEG streams use.
const TIMESCALE: u32 = 90_000;

/// Writes frames of one size as an H.264 MP4 into `W`.
pub struct Mp4Writer<W: Write + Seek> {
    /// For messages.
    path: PathBuf,
    encoder: Encoder,
    muxer: mp4::Mp4Writer<W>,
    /// Coded size: the frame size rounded down to even (4:2:0 needs it).
    width: u32,
    height: u32,
    tick: u32,
    frames: u32,
    track_added: bool,
    yuv: YUVBuffer,
    rgb: Vec<u8>,
}

fn encode_err(path: &Path, e: impl std::fmt::Display) -> VideoError {
    VideoError::Encode {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

impl<W: Write + Seek> Mp4Writer<W> {
    /// Start a video of `width × height` frames at `fps` in `sink`; `path` names it in messages. Odd sizes lose
    /// their last column or row.
    pub fn new(sink: W, path: &Path, width: u32, height: u32, fps: f64) -> Result<Self> {
        let (w, h) = (width & !1, height & !1);
        if w < 16 || h < 16 {
            return Err(VideoError::Invalid(format!(
                "{}: frames of {width}x{height} are too small to encode as H.264 (16x16 at least)",
                path.display()
            )));
        }
        if !(fps.is_finite() && fps > 0.0) {
            return Err(VideoError::Invalid(format!(
                "{}: frame rate {fps} must be positive",
                path.display()
            )));
        }
        let bitrate = ((w as f64 * h as f64 * fps * 0.15) as u32).max(500_000);
        let config = EncoderConfig::new()
            .bitrate(BitRate::from_bps(bitrate))
            .max_frame_rate(FrameRate::from_hz(fps as f32))
            // Every frame coded (the video must have one picture per tracked frame), so no rate control that
            // relies on skipping frames.
            .skip_frames(false)
            .rate_control_mode(RateControlMode::Bufferbased)
            .vui(VuiConfig::bt601());
        let encoder = Encoder::with_api_config(OpenH264API::from_source(), config)
            .map_err(|e| encode_err(path, e))?;
        let brand = |s: &str| s.parse::<mp4::FourCC>().expect("four characters");
        let config = mp4::Mp4Config {
            major_brand: brand("isom"),
            minor_version: 512,
            compatible_brands: vec![brand("isom"), brand("iso2"), brand("avc1"), brand("mp41")],
            timescale: 1000,
        };
        let muxer = mp4::Mp4Writer::write_start(sink, &config).map_err(|e| encode_err(path, e))?;
        Ok(Self {
            path: path.to_path_buf(),
            encoder,
            muxer,
            width: w,
            height: h,
            tick: ((TIMESCALE as f64 / fps).round() as u32).max(1),
            frames: 0,
            track_added: false,
            yuv: YUVBuffer::new(w as usize, h as usize),
            rgb: Vec::with_capacity((w * h * 3) as usize),
        })
    }

    /// The coded frame size.
    pub fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// Encode one frame; it must have the size given to [`Mp4Writer::new`].
    pub fn write_frame(&mut self, img: &RgbImage) -> Result<()> {
        let (iw, ih) = img.dimensions();
        if iw & !1 != self.width || ih & !1 != self.height {
            return Err(VideoError::Invalid(format!(
                "{}: frame {} is {iw}x{ih}, the video is {}x{}",
                self.path.display(),
                self.frames,
                self.width,
                self.height
            )));
        }
        self.rgb.clear();
        for row in img
            .as_raw()
            .chunks_exact(iw as usize * 3)
            .take(self.height as usize)
        {
            self.rgb.extend_from_slice(&row[..self.width as usize * 3]);
        }
        self.yuv.read_rgb8(RgbSliceU8::new(
            &self.rgb,
            (self.width as usize, self.height as usize),
        ));
        let path = self.path.clone();
        let bitstream = self
            .encoder
            .encode(&self.yuv)
            .map_err(|e| encode_err(&path, e))?;
        let is_sync = matches!(bitstream.frame_type(), FrameType::IDR | FrameType::I);
        let mut sample = Vec::new();
        let (mut sps, mut pps) = (None, None);
        for l in 0..bitstream.num_layers() {
            let Some(layer) = bitstream.layer(l) else {
                continue;
            };
            for n in 0..layer.nal_count() {
                let Some(nal) = layer.nal_unit(n) else {
                    continue;
                };
                // Strip the Annex B start code (00 00 01 or 00 00 00 01).
                let start = nal
                    .iter()
                    .position(|&b| b != 0)
                    .map_or(nal.len(), |p| p + 1);
                let unit = &nal[start.min(nal.len())..];
                match unit.first().map(|b| b & 0x1f) {
                    Some(7) => sps = Some(unit.to_vec()),
                    Some(8) => pps = Some(unit.to_vec()),
                    Some(_) => {
                        sample.extend_from_slice(&(unit.len() as u32).to_be_bytes());
                        sample.extend_from_slice(unit);
                    }
                    None => {}
                }
            }
        }
        if sample.is_empty() {
            return Err(encode_err(
                &self.path,
                format!("the encoder produced no picture for frame {}", self.frames),
            ));
        }
        let muxer = &mut self.muxer;
        if !self.track_added {
            let (Some(sps), Some(pps)) = (sps, pps) else {
                return Err(encode_err(
                    &path,
                    "the first coded frame carries no SPS/PPS",
                ));
            };
            let track = mp4::TrackConfig {
                track_type: mp4::TrackType::Video,
                timescale: TIMESCALE,
                language: "und".into(),
                media_conf: mp4::MediaConfig::AvcConfig(mp4::AvcConfig {
                    width: self.width as u16,
                    height: self.height as u16,
                    seq_param_set: sps,
                    pic_param_set: pps,
                }),
            };
            muxer.add_track(&track).map_err(|e| encode_err(&path, e))?;
            self.track_added = true;
        }
        let sample = mp4::Mp4Sample {
            start_time: self.frames as u64 * self.tick as u64,
            duration: self.tick,
            rendering_offset: 0,
            is_sync,
            bytes: sample.into(),
        };
        muxer
            .write_sample(1, &sample)
            .map_err(|e| encode_err(&path, e))?;
        self.frames += 1;
        Ok(())
    }

    /// Write the index and hand back the sink. Returns it with the number of frames.
    pub fn finish(mut self) -> Result<(W, u32)> {
        if self.frames == 0 {
            return Err(encode_err(&self.path, "no frames were written"));
        }
        self.muxer
            .write_end()
            .map_err(|e| encode_err(&self.path, e))?;
        Ok((self.muxer.into_writer(), self.frames))
    }
}
