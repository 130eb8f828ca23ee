#![allow(dead_code)]
use std::path::PathBuf;

use dcpt_model::DcptConfig;

pub fn config(name: &str) -> DcptConfig {
    let path = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs")).join(name);
    DcptConfig::from_toml_file(&path).unwrap_or_else(|e| panic!("{e}"))
}

// The tensor comparisons are the kernel crate's test helpers, shared rather than copied.
#[path = "../../../dcpt-kernels/tests/common/mod.rs"]
mod kernel_helpers;
// Not every test binary uses them.
#[allow(unused_imports)]
pub use kernel_helpers::*;
