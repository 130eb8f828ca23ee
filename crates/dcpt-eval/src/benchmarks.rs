//! Benchmark datasets as they ship (SPEC §8). The reader lives in [`dcpt_data::benchmarks`], the one reader of
//! these layouts that `dcpt data check`, `dcpt eval` and `dcpt score` share; this module re-exports it and adds
//! how each benchmark is scored.

pub use dcpt_data::benchmarks::*;

use crate::measures::DatasetKind;

/// pytracking's dataset kind for a benchmark: `uav` for the UAV benchmarks, the general rules for the rest.
pub fn dataset_kind(kind: BenchmarkKind) -> DatasetKind {
    if kind.is_uav_kind() {
        DatasetKind::Uav
    } else {
        DatasetKind::Other
    }
}
