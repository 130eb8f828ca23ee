//! The tracker a program holds: loaded once, started on a box, then given one frame after another.

use std::path::Path;

use candle_core::Device;
use dcpt_data::BoxXywh;
use dcpt_eval::DcptPredictor;
use dcpt_model::{Compute, Dcpt, DcptConfig, Kernels, Precision};
use image::RgbImage;

use crate::error::{Error, Result};

/// DCPT's one-pass tracker (SPEC §5): the template is cut once around the initial box, then each frame is
/// searched around the previous box and the new box clipped to the frame.
pub struct Tracker {
    inner: dcpt_eval::Tracker<DcptPredictor>,
    /// The first frame's width and height: every frame of a run has them (boxes are carried in its pixels).
    frame_size: Option<(u32, u32)>,
}

impl Tracker {
    /// The tracker of the config TOML at `config` with the weights at `weights` (safetensors or an official
    /// `.pth.tar`), computing as `compute` says ([`Compute::resolve`], or [`Compute::cpu_fp32`]).
    pub fn from_files(config: &Path, weights: &Path, compute: &Compute) -> Result<Self> {
        let cfg = DcptConfig::from_toml_file(config).map_err(|error| Error::Config {
            path: config.to_path_buf(),
            error,
        })?;
        Self::from_config(&cfg, weights, compute)
    }

    /// [`Tracker::from_files`] with a config already read (e.g. [`DcptConfig::paper`]).
    pub fn from_config(config: &DcptConfig, weights: &Path, compute: &Compute) -> Result<Self> {
        Ok(Self {
            inner: dcpt_eval::load_tracker(config, weights, compute)?,
            frame_size: None,
        })
    }

    /// A tracker on a model already built for `config` on `device` (crop factors and sizes from `config`).
    pub fn from_model(model: Dcpt, config: &DcptConfig, device: Device) -> Self {
        let params = dcpt_eval::tracker_params(config);
        Self {
            inner: dcpt_eval::Tracker::new(DcptPredictor::new(model, device), params),
            frame_size: None,
        }
    }

    /// Start on `frame` with the target at `init`: finite, a positive size, inside the frame (the template is
    /// cut around it). The frame is at least the clip margin (10 px) on each side, so that a box can be kept
    /// inside it at that size.
    pub fn initialize(&mut self, frame: &RgbImage, init: BoxXywh) -> Result<()> {
        let (width, height) = frame.dimensions();
        let margin = dcpt_eval::tracker::CLIP_MARGIN;
        if f64::from(width) < margin || f64::from(height) < margin {
            return Err(Error::FrameTooSmall {
                width,
                height,
                margin,
            });
        }
        if dcpt_data::bbox::is_valid(&init) {
            crate::stream::check_init_inside(init, width, height).map_err(|_| {
                Error::InitOutside {
                    init,
                    width,
                    height,
                }
            })?;
        }
        self.inner.initialize(frame, init)?;
        self.frame_size = Some((width, height));
        Ok(())
    }

    /// The target's box in `frame`, the next frame after the last one seen; `frame` has the first frame's size.
    pub fn track(&mut self, frame: &RgbImage) -> Result<BoxXywh> {
        if let Some((first_width, first_height)) = self.frame_size {
            let (width, height) = frame.dimensions();
            if (width, height) != (first_width, first_height) {
                return Err(Error::FrameSize {
                    width,
                    height,
                    first_width,
                    first_height,
                });
            }
        }
        Ok(self.inner.track(frame)?)
    }

    /// The last box (the initial one before any [`Tracker::track`]), once initialised.
    pub fn state(&self) -> Option<BoxXywh> {
        self.inner.state()
    }

    /// Which implementation of the model's operations runs.
    pub fn kernels(&self) -> Kernels {
        self.inner.predictor().model().kernels()
    }

    /// The number format of the model's matrix products.
    pub fn precision(&self) -> Precision {
        self.inner.predictor().model().precision()
    }
}
