//! One module per command family; each exposes clap `Args` types and `run`-style functions.

pub mod common;
pub mod data;
pub mod eval;
pub mod model;
pub mod quickstart;
pub mod track;
pub mod track_io;
pub mod train;
