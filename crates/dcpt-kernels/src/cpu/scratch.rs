//! Memory the multi-threaded routines share: a pointer that rayon tasks may write through in disjoint parts,
//! and this thread's reusable GEMM operands.

use std::cell::Cell;

use super::amx::pack::PackedA;
use super::detect::Backend;

/// A raw pointer that rayon tasks may share, for outputs that tasks write in disjoint, interleaved parts (the
/// heads of an attention write alternating column blocks of one row-major buffer).
pub(crate) struct SendPtr<T>(pub(crate) *mut T);

// Derived `Clone`/`Copy` would ask `T: Copy`; the pointer is copyable whatever it points at.
impl<T> Clone for SendPtr<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for SendPtr<T> {}

// SAFETY: users guarantee that concurrent tasks write disjoint elements.
unsafe impl<T> Send for SendPtr<T> {}
unsafe impl<T> Sync for SendPtr<T> {}

impl<T> SendPtr<T> {
    /// Through a method so that closures capture the wrapper, not the bare pointer field.
    pub(crate) fn get(self) -> *mut T {
        self.0
    }
}

/// The reusable left-hand operands, one per role, so that nested users on one thread never share one.
#[derive(Debug, Clone, Copy)]
pub(crate) enum ScratchSlot {
    /// The GEMM's A, converted to bf16 as it is packed.
    GemmInput,
    /// A convolution's patch matrix (im2row), up to a few MiB for the corner head's first layer.
    Patches,
    /// The LayerNorm rows that feed a GEMM.
    NormedRows,
    /// The MLP's hidden activations, fc1's output written as fc2's input.
    Hidden,
}

const SLOTS: usize = 4;

/// Runs `f` on this thread's operands for `slots` on `backend`, kept across calls so that they are not
/// allocated, zeroed and faulted in at every call (each is fully written by its producer before it is read).
/// Each is taken out of its cell while in use: a call re-entered on this thread (a rayon task stolen while a
/// GEMM waits) gets fresh, empty ones.
pub(crate) fn with_packed_scratch<const N: usize, R>(
    backend: Backend,
    slots: [ScratchSlot; N],
    f: impl FnOnce(&mut [PackedA; N]) -> R,
) -> R {
    thread_local! {
        static SCRATCH: [[Cell<Option<PackedA>>; 2]; SLOTS] = const {
            [const { [const { Cell::new(None) }, const { Cell::new(None) }] }; SLOTS]
        };
    }
    let index = |slot: ScratchSlot| -> (usize, usize) {
        let b = match backend {
            Backend::Bf16 => 0,
            Backend::Fp32 => 1,
        };
        (slot as usize, b)
    };
    let mut operands = slots.map(|slot| {
        let (s, b) = index(slot);
        SCRATCH
            .with(|cells| cells[s][b].take())
            .unwrap_or_else(|| PackedA::empty(backend))
    });
    let result = f(&mut operands);
    for (slot, operand) in slots.into_iter().zip(operands) {
        let (s, b) = index(slot);
        SCRATCH.with(|cells| cells[s][b].set(Some(operand)));
    }
    result
}
