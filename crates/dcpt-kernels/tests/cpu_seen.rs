//! The CPU a run was told it is on is the one detection reports. `.ci/run` runs the suite a second time
//! under `scripts/as-avx2-cpu` (AVX-512, VNNI, AVX512_BF16 and AMX hidden from CPUID) with
//! `DCPT_EXPECT_CPU=avx2`: this test is what shows that the second pass really ran every kernel in its
//! AVX2 form (ours, and the `gemm` crate's, which read the same CPUID), as on an AMD Zen 3.

use dcpt_kernels::compute::{Kernels, Machine, PrecisionRequest, Workload};
use dcpt_kernels::cpu::detect::{self, Isa};
use dcpt_kernels::cpu::int8::Int8Kernel;
use dcpt_kernels::Precision;

/// What the run expects: `avx2` is an AVX2 + FMA CPU with nothing above it (no AVX-512, VNNI, AVX512_BF16
/// or AMX), as `scripts/as-avx2-cpu` presents this one.
const EXPECT_ENV: &str = "DCPT_EXPECT_CPU";

#[test]
fn detection_reports_the_cpu_the_run_expects() {
    let Ok(expected) = std::env::var(EXPECT_ENV) else {
        eprintln!("skipped: {EXPECT_ENV} is not set (set in .ci/run's pass as an AVX2 CPU)");
        return;
    };
    assert_eq!(expected, "avx2", "{EXPECT_ENV}: only `avx2` is defined");
    assert_eq!(detect::cpu_isa(), Isa::Avx2, "the CPU's own tier");
    assert!(!detect::cpu_has_avx_vnni(), "AVX-VNNI is visible");
    assert!(!detect::cpu_has_avx512_vnni(), "AVX512-VNNI is visible");
    assert!(!detect::cpu_has_avx512_bf16(), "AVX512_BF16 is visible");
    assert!(!detect::amx_available(), "AMX is available");
    // What std reports is what the `gemm` crate and candle dispatch on.
    #[cfg(target_arch = "x86_64")]
    {
        assert!(!std::arch::is_x86_feature_detected!("avx512f"));
        assert!(std::arch::is_x86_feature_detected!("avx2"));
        assert!(std::arch::is_x86_feature_detected!("fma"));
    }
    assert_eq!(Int8Kernel::for_tier(detect::isa()), Int8Kernel::Avx2);
    assert!(detect::bf16_unit().is_err(), "a bf16 unit runs");
    let auto = PrecisionRequest::Auto.resolve(Workload::Inference, Kernels::Fused, Machine::here());
    assert_eq!(auto.unwrap(), Precision::Int8, "auto for inference");
}
