//! DCPT (Darkness Clue-Prompted Tracking, ICRA 2024) in candle: the one-stream ViT tracker with a corner
//! head, darkness clue prompter blocks at every layer and the two gated-feature-aggregation gates, under the
//! official parameter names so that the authors' checkpoints load directly. See `docs/SPEC.md` §1–§4 (every
//! `SPEC §N` in this workspace's comments is a section of `docs/SPEC.md`).
//!
//! The layers (candle-transformers style: `Layer::new(cfg, vb)`, then `forward`) know no kernels: each takes
//! the [`ModelOptions`] of a resolved [`Compute`] and makes one branch, the fused op of `dcpt-kernels` or its
//! composed candle form. Which implementation runs is chosen once, by [`Compute::resolve`] (re-exported from
//! `dcpt-kernels`, where it lives), and a model is built with it ([`load_model_on`]).
//!
//! Building makes the plain network; its inference form is one explicit step, [`Dcpt::freeze`]: the weights
//! that track no gradient transposed (f32) or packed in the bf16 tile layout once, and in bf16 the DCP blocks
//! and the corner head packed position-major with the BatchNorms folded in ([`frozen`]). Loading a checkpoint
//! ([`load_model_on`]) builds and freezes; [`Dcpt::for_training`] freezes the frozen part of a training model
//! the same way.
//!
//! * [`model`]: [`Dcpt`], the whole network; [`backbone`], [`vit`], [`dcp`], [`gates`] and [`head`] its parts,
//!   [`ops`] the shared layers (linear, LayerNorm, convolution), [`frozen`] their frozen forms.
//! * [`checkpoint`]: reading, checking and converting weights; [`tensors`] and [`params`] what the tensors are.
//! * [`config`]: the TOML configuration.
//! * [`onnx`]: the network as an ONNX graph (`dcpt export`).
//!
//! ```
//! use std::path::Path;
//!
//! use candle_core::{DType, Tensor};
//! use dcpt_model::checkpoint::fresh_inference_model;
//! use dcpt_model::{Compute, ComputeRequest, DcptConfig, PrecisionRequest};
//!
//! let path = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/tiny.toml"));
//! let cfg = DcptConfig::from_toml_file(path)?.model;
//! // The CPU in f32, on any machine (`PrecisionRequest::Auto` takes bf16 where AMX runs, int8-bf16 on the
//! // AVX-512 BF16 dot products, int8 on other AVX2 CPUs).
//! let compute = Compute::resolve(&ComputeRequest {
//!     precision: PrecisionRequest::Fp32,
//!     ..Default::default()
//! })?;
//! // Random weights here; `dcpt_model::load_model_on(&cfg, weights, &compute)` reads a checkpoint.
//! let model = fresh_inference_model(&cfg, &compute.device, 0, compute.options())?;
//! let template = Tensor::zeros((1, 3, cfg.template_size, cfg.template_size), DType::F32, &compute.device)?;
//! let search = Tensor::zeros((1, 3, cfg.search_size, cfg.search_size), DType::F32, &compute.device)?;
//! let out = model.forward(&template, &search)?;
//! assert_eq!(out.pred_boxes.dims(), &[1, 1, 4]);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod backbone;
pub mod checkpoint;
pub mod config;
pub mod dcp;
pub mod error;
pub mod frozen;
pub mod gates;
pub mod head;
pub mod init;
pub mod model;
pub mod onnx;
pub mod ops;
pub mod params;
pub mod pos_embed;
pub mod pth;
pub mod reference;
pub mod tensors;
pub mod vit;

pub use checkpoint::{
    load_model, load_model_on, load_model_with_kernels, load_model_with_options, MissingKeys,
};
pub use config::{DcptConfig, ModelConfig, PromptConfig, TrackerConfig};
/// The CPU's model name and the threads the fused kernels split their work over: what timings report beside them.
pub use dcpt_kernels::cpu::{detect::cpu_model, threads as cpu_threads};
pub use dcpt_kernels::{
    parse_device, run_on_device, Compute, ComputeError, ComputeRequest, Kernels, Machine,
    ModelOptions, Precision, PrecisionRequest, Workload,
};
pub use error::{ModelError, Result};
pub use head::BatchNormMode;
pub use model::{Dcpt, DcptOutput, ForwardOptions};
pub use params::Stage;
pub use vit::DropPathScales;
