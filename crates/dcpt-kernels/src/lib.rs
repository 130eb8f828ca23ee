//! The kernel layer of dcpt: the operations a vision transformer is built from — linear layers, LayerNorm,
//! attention, convolutions, BatchNorm and the element-wise ops — each as a candle op with a fast CPU forward
//! per number format (f32, bf16 on AMX tiles), its hand-written backward, and its composed candle form beside
//! it as the reference. It knows no model type.
//!
//! * [`compute`]: the one place that chooses. [`Compute::resolve`] turns what the caller asked for (device,
//!   kernels, precision) and what the machine can run ([`cpu::detect`]) into the [`Compute`] a model is built
//!   with; [`Precision::backend`] maps it to the engine the packed GEMMs run on.
//! * [`ops`]: one file per operation, the candle ops and their composed forms.
//! * [`cpu`]: the slice routines under them, split by concern (detection, bf16 conversion, GEMM views, the
//!   AMX tiles / packing / GEMM / attention, im2col, SIMD, scratch memory).
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use dcpt_kernels::{ops, Compute, ComputeRequest, Kernels, PrecisionRequest};
//!
//! // The CPU in f32: the parity path, on any machine.
//! let compute = Compute::resolve(&ComputeRequest {
//!     precision: PrecisionRequest::Fp32,
//!     ..Default::default()
//! })?;
//! assert_eq!(compute.kernels, Kernels::Fused);
//!
//! // A LayerNorm, fused and composed: the same values.
//! let x = Tensor::randn(0f32, 1.0, (4, 16), &Device::Cpu)?;
//! let (w, b) = (Tensor::ones(16, x.dtype(), x.device())?, Tensor::zeros(16, x.dtype(), x.device())?);
//! let fused = ops::layer_norm(&x, &w, &b, 1e-6)?;
//! let composed = candle_nn::ops::layer_norm_slow(&x, &w, &b, 1e-6)?;
//! let diff = (fused - composed)?.abs()?.max_all()?.to_scalar::<f32>()?;
//! assert!(diff < 1e-5);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod compute;
pub mod cpu;
pub mod ops;

pub use compute::{
    parse_device, run_on_device, Compute, ComputeError, ComputeRequest, Kernels, Machine,
    ModelOptions, Precision, PrecisionRequest, Workload,
};
pub use cpu::detect::Backend;
