//! What a model's tensors are, by name: the entries a checkpoint holds and the naming rule that tells
//! parameters from BatchNorm buffers. Below both the checkpoint reader and the parameter rules, which use it.

use candle_core::DType;

/// What kind of tensor a checkpoint entry is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TensorKind {
    /// A learnable parameter (PyTorch `nn.Parameter`).
    Parameter,
    /// A BatchNorm buffer (`running_mean`, `running_var`, `num_batches_tracked`).
    Buffer,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: DType,
    pub kind: TensorKind,
}

impl TensorKind {
    /// The kind of the tensor named `name`, by PyTorch's naming of BatchNorm buffers.
    pub fn of(name: &str) -> Self {
        if name.ends_with(".running_mean")
            || name.ends_with(".running_var")
            || name.ends_with(".num_batches_tracked")
        {
            TensorKind::Buffer
        } else {
            TensorKind::Parameter
        }
    }
}
