//! What this CPU and process can run, probed once: AMX tiles (with the `DCPT_NO_AMX` cap and the Linux tile
//! permission), the AVX-512 BF16 converter, and the [`Backend`] that the GEMMs run on. Nothing else in the
//! crate asks the machine; [`crate::compute::Compute::resolve`] turns these answers into the one choice a
//! model is built with.

use std::sync::OnceLock;

static DETECTED: OnceLock<std::result::Result<(), String>> = OnceLock::new();

fn detect() -> &'static std::result::Result<(), String> {
    DETECTED.get_or_init(probe)
}

/// Set (to anything but `0`), AMX counts as unavailable in this process: `auto` takes fp32 and `bf16` is
/// refused, as on a CPU without AMX (to run the fallback on one with it, or to rule bf16 out).
pub const DISABLE_ENV: &str = "DCPT_NO_AMX";

/// Whether this process can run AMX bf16 tiles: the CPU has AMX-TILE and AMX-BF16, Linux granted the tile
/// state and [`DISABLE_ENV`] is not set. Probed once per process; the first call asks the kernel for the
/// permission.
pub fn available() -> bool {
    detect().is_ok()
}

/// Why [`available`] is false (`None` where AMX runs).
pub fn unavailable_reason() -> Option<&'static str> {
    detect().as_ref().err().map(String::as_str)
}

fn probe() -> std::result::Result<(), String> {
    if std::env::var_os(DISABLE_ENV).is_some_and(|v| v != "0") {
        return Err(format!("{DISABLE_ENV} is set"));
    }
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    {
        use std::arch::x86_64::{__cpuid, __cpuid_count};
        // `cpuid` is a safe function in current Rust and an unsafe one in older releases.
        #[allow(unused_unsafe)]
        let max_leaf = unsafe { __cpuid(0) }.eax;
        if max_leaf < 7 {
            return Err(format!(
                "the CPU has no CPUID leaf 7 (highest leaf {max_leaf}), so no AMX"
            ));
        }
        #[allow(unused_unsafe)]
        let edx = unsafe { __cpuid_count(7, 0) }.edx;
        if edx & (1 << 24) == 0 {
            return Err("the CPU has no AMX-TILE (CPUID.(EAX=7,ECX=0):EDX bit 24)".into());
        }
        if edx & (1 << 22) == 0 {
            return Err("the CPU has no AMX-BF16 (CPUID.(EAX=7,ECX=0):EDX bit 22)".into());
        }
        // Linux hands out the 8 KiB tile-data state only on request, once per process; without it the first
        // tile instruction dies with SIGILL.
        const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
        const XFEATURE_XTILEDATA: libc::c_long = 18;
        // SAFETY: arch_prctl with these arguments only changes this process's permitted XSAVE features.
        let rc = unsafe {
            libc::syscall(
                libc::SYS_arch_prctl,
                ARCH_REQ_XCOMP_PERM,
                XFEATURE_XTILEDATA,
            )
        };
        if rc != 0 {
            return Err(format!(
                "Linux refused the AMX tile state (arch_prctl(ARCH_REQ_XCOMP_PERM, XTILEDATA): {})",
                std::io::Error::last_os_error()
            ));
        }
        Ok(())
    }
    #[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
    Err("AMX tiles are only used on x86-64 Linux".into())
}

/// Which engine runs the GEMMs. It follows from the resolved precision ([`crate::Precision::backend`]), so it
/// is chosen once, with the rest of the [`crate::Compute`]; weights and activations are packed with it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// bf16 inputs, f32 accumulation, on AMX tiles.
    AmxBf16,
    /// f32 throughout, on AVX-512/AVX2 through the `gemm` crate (today's path).
    Fp32,
}

impl Backend {
    pub fn name(self) -> &'static str {
        match self {
            Backend::AmxBf16 => "amx-bf16",
            Backend::Fp32 => "fp32",
        }
    }
}

/// Whether the AVX-512 BF16 converter (with the byte/word and 256-bit forms its masked tails use) is there.
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx512_bf16() -> bool {
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| {
        std::arch::is_x86_feature_detected!("avx512bf16")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vl")
    })
}
