//! The DCPT network as the tracker's [`BoxPredictor`]: the template is embedded once per sequence and every search
//! crop runs the backbone and corner head on it.

use std::path::Path;

use candle_core::{Device, Tensor};
use dcpt_model::{Dcpt, DcptConfig, ForwardOptions, ModelOptions};

use crate::error::{EvalError, Result};
use crate::tracker::{BoxPredictor, TrackerParams};

fn model_err(e: dcpt_model::ModelError) -> EvalError {
    EvalError::Predictor(e.to_string())
}

/// Crop factors from the config's `[tracker]` table, crop sizes from its `[model]` table.
pub fn tracker_params(cfg: &DcptConfig) -> TrackerParams {
    TrackerParams {
        template_factor: cfg.tracker.template_factor,
        template_size: cfg.model.template_size as u32,
        search_factor: cfg.tracker.search_factor,
        search_size: cfg.model.search_size as u32,
    }
}

pub struct DcptPredictor {
    model: Dcpt,
    device: Device,
    options: ForwardOptions,
    template_tokens: Option<Tensor>,
}

impl DcptPredictor {
    pub fn new(model: Dcpt, device: Device) -> Self {
        Self {
            model,
            device,
            options: ForwardOptions::default(),
            template_tokens: None,
        }
    }

    /// Load a safetensors or official `.pth.tar` checkpoint for the config's model, computing as `options`
    /// say (kernels and precision).
    pub fn load(
        cfg: &DcptConfig,
        weights: &Path,
        device: &Device,
        options: ModelOptions,
    ) -> Result<Self> {
        let model = dcpt_model::load_model_with_options(&cfg.model, weights, device, options)
            .map_err(model_err)?;
        Ok(Self::new(model, device.clone()))
    }

    pub fn model(&self) -> &Dcpt {
        &self.model
    }
}

impl BoxPredictor for DcptPredictor {
    fn set_template(&mut self, template: &Tensor) -> Result<()> {
        let tokens = self.model.backbone().embed_template(template)?;
        self.template_tokens = Some(tokens);
        Ok(())
    }

    fn predict(&mut self, search: &Tensor) -> Result<[f32; 4]> {
        let tokens = self
            .template_tokens
            .as_ref()
            .ok_or_else(|| EvalError::Predictor("predict called before set_template".into()))?;
        let out = self.model.forward_embedded(tokens, search, &self.options)?;
        let b: Vec<f32> = out
            .pred_boxes
            .flatten_all()?
            .to_dtype(candle_core::DType::F32)?
            .to_vec1()?;
        match b.as_slice() {
            [cx, cy, w, h] => Ok([*cx, *cy, *w, *h]),
            other => Err(EvalError::Predictor(format!(
                "expected one box (4 values), got {} values",
                other.len()
            ))),
        }
    }

    fn device(&self) -> &Device {
        &self.device
    }
}
