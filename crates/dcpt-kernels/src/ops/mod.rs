//! The fused operations: one candle custom op per operation (linear, LayerNorm, attention, convolution,
//! BatchNorm+ReLU, GELU, PReLU, residual add, the sigmoid-gated mix and token add, the LayerNorm-fed GEMMs),
//! built on the slice routines of [`crate::cpu`]. Candle records an op's backward only when one of its inputs tracks a gradient, so the
//! same op serves inference and training: `cpu_fwd` is the fast kernel, `bwd` the hand-written gradient, and
//! a parameter that tracks no gradient (a frozen tensor) gets none computed.
//!
//! Inference-only epilogues — the GELU, PReLU, residual add and folded BatchNorm that an op applies to its
//! output while it is hot — have no backward. The wrappers here use them only when no input tracks a
//! gradient ([`gradient_flows`]) and otherwise run the op plain followed by the differentiable op.
//!
//! Which implementation a model runs is [`crate::Kernels`], chosen once ([`crate::Compute::resolve`]) when the
//! model is built; each layer branches on it in one place, between the fused op and its composed candle form
//! (the reference, and what non-CPU devices run), which sits beside the op in its file here.

mod attention;
mod batch_norm;
mod conv;
mod elementwise;
mod gate;
mod int8_linear;
mod layer_norm;
mod linear;
mod norm_linear;
mod storage;

pub use crate::cpu::activation::Activation;
pub use attention::{attention, attention_composed, attention_with, softmax_last_dim};
pub use batch_norm::{batch_norm_relu, channel_stats, fold_batch_norm, ChannelStats};
pub use conv::{conv2d, conv2d_bn_relu, conv2d_prelu, conv2d_unfolded, BatchNormInput};
pub use elementwise::{gelu, prelu, prelu_composed, residual_add};
pub use gate::{add_gated_tokens, sigmoid_mix};
pub use int8_linear::{
    int8_layer_norm_linear, int8_layer_norm_mlp_residual, int8_linear, int8_linear_residual,
    Int8Weight,
};
pub use layer_norm::layer_norm;
pub use linear::{
    linear, linear_composed, linear_residual, map_to_tokens, pointwise_tokens, tokens_to_map,
    LinearWeight, PackedWeight, TokenSide,
};
pub use norm_linear::{layer_norm_linear, layer_norm_mlp_residual, Norm};
pub use storage::{gradient_flows, sigmoid, values, with};
