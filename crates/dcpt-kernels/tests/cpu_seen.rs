//! The CPU a run was told it is on is the one detection reports. `.ci/run` runs the suite again where it can:
//! under `scripts/as-avx2-cpu` (AVX-512, VNNI, AVX512_BF16 and AMX hidden from CPUID) with
//! `DCPT_EXPECT_CPU=avx2` (and `as-cpu avx2-vnni`, AVX-VNNI kept, with `avx2-vnni`), under `scripts/as-cpu avx512` (AVX-512 without VNNI, BF16 or AMX) and
//! `avx512-vnni` (with VNNI) with `DCPT_EXPECT_CPU` set to the same, and under `scripts/as-amx-cpu` (AMX-TILE, AMX-BF16 and AMX-INT8 shown, the
//! tiles emulated) with `DCPT_EXPECT_CPU=amx`. This test is what shows that such a pass really ran every
//! kernel in the form it was meant to: AVX2 (ours, and the `gemm` crate's, which read the same CPUID), as on
//! an AMD Zen 3; AVX-512 with the AVX-512BW (or VNNI) int8 form and no bf16 unit, as on an Intel Skylake-SP
//! (Cascade Lake); or AMX tiles
//! for bf16 and int8, as on an Intel Sapphire Rapids.

use dcpt_kernels::compute::{Kernels, Machine, PrecisionRequest, Workload};
use dcpt_kernels::cpu::detect::{self, Bf16Unit, Isa};
use dcpt_kernels::cpu::int8::Int8Kernel;
use dcpt_kernels::Precision;

/// What the run expects: `avx2` is an AVX2 + FMA CPU with nothing above it (no AVX-512, VNNI, AVX512_BF16
/// or AMX), as `scripts/as-avx2-cpu` presents this one (`avx2-vnni`: the same with AVX-VNNI); `avx512` an AVX-512 CPU without VNNI, AVX512_BF16
/// or AMX, as `scripts/as-cpu avx512` does (`avx512-vnni`: the same with AVX512-VNNI); `amx` an AVX-512 CPU whose AMX tiles run (bf16 and int8), as
/// `scripts/as-amx-cpu` does.
const EXPECT_ENV: &str = "DCPT_EXPECT_CPU";

#[test]
fn detection_reports_the_cpu_the_run_expects() {
    let Ok(expected) = std::env::var(EXPECT_ENV) else {
        eprintln!("skipped: {EXPECT_ENV} is not set (set in .ci/run's passes as another CPU)");
        return;
    };
    let auto =
        || PrecisionRequest::Auto.resolve(Workload::Inference, Kernels::Fused, Machine::here());
    match expected.as_str() {
        "avx2" | "avx2-vnni" => {
            let vnni = expected == "avx2-vnni";
            assert_eq!(detect::cpu_isa(), Isa::Avx2, "the CPU's own tier");
            assert_eq!(detect::cpu_has_avx_vnni(), vnni, "AVX-VNNI");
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
            let form = if vnni {
                Int8Kernel::AvxVnni
            } else {
                Int8Kernel::Avx2
            };
            assert_eq!(Int8Kernel::for_tier(detect::isa()), form);
            assert!(detect::bf16_unit().is_err(), "a bf16 unit runs");
            assert_eq!(auto().unwrap(), Precision::Int8, "auto for inference");
        }
        "avx512" | "avx512-vnni" => {
            let vnni = expected == "avx512-vnni";
            assert_eq!(detect::cpu_isa(), Isa::Avx512, "the CPU's own tier");
            assert!(!detect::cpu_has_avx_vnni(), "AVX-VNNI is visible");
            assert_eq!(detect::cpu_has_avx512_vnni(), vnni, "AVX512-VNNI");
            assert!(!detect::cpu_has_avx512_bf16(), "AVX512_BF16 is visible");
            assert!(!detect::amx_available(), "AMX is available");
            #[cfg(target_arch = "x86_64")]
            {
                assert!(std::arch::is_x86_feature_detected!("avx512f"));
                assert!(std::arch::is_x86_feature_detected!("avx512bw"));
                assert_eq!(std::arch::is_x86_feature_detected!("avx512vnni"), vnni);
                assert!(!std::arch::is_x86_feature_detected!("avx512bf16"));
            }
            let form = if vnni {
                Int8Kernel::Avx512Vnni
            } else {
                Int8Kernel::Avx512Bw
            };
            assert_eq!(Int8Kernel::for_tier(detect::isa()), form);
            assert!(detect::bf16_unit().is_err(), "a bf16 unit runs");
            assert_eq!(auto().unwrap(), Precision::Int8, "auto for inference");
        }
        "amx" => {
            assert_eq!(detect::cpu_isa(), Isa::Amx, "the CPU's own tier");
            assert_eq!(detect::isa(), Isa::Amx, "the tier, capped");
            assert!(
                detect::amx_available(),
                "AMX tiles do not run: {:?}",
                detect::amx_unavailable_reason()
            );
            assert!(detect::cpu_has_amx_int8(), "AMX-INT8 is not visible");
            assert_eq!(detect::bf16_unit(), Ok(Bf16Unit::AmxTiles));
            assert_eq!(Int8Kernel::for_tier(detect::isa()), Int8Kernel::AmxInt8);
            assert_eq!(auto().unwrap(), Precision::Bf16, "auto for inference");
        }
        other => {
            panic!("{EXPECT_ENV}={other:?}: expected avx2, avx2-vnni, avx512, avx512-vnni or amx")
        }
    }
}
