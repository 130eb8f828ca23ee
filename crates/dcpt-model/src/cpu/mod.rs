//! Slice-level CPU routines: plain slices in, plain slices out, no tensors.

pub mod amx;
