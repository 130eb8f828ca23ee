//! What this CPU and process can run, probed once: the instruction-set tier of our own SIMD routines
//! ([`isa`], with the `DCPT_CPU` cap), the unit the bf16 GEMMs run on ([`bf16_unit`]: AMX tiles, with the
//! `DCPT_NO_AMX` cap and the Linux tile permission, else the AVX-512 BF16 dot products), and the [`Backend`]
//! that the GEMMs run on. Nothing else in the crate asks the machine; [`crate::compute::Compute::resolve`] turns
//! these answers into the one choice a model is built with.

use std::sync::OnceLock;

static AMX: OnceLock<std::result::Result<(), String>> = OnceLock::new();
static BF16: OnceLock<std::result::Result<Bf16Unit, String>> = OnceLock::new();

fn amx_probe() -> &'static std::result::Result<(), String> {
    AMX.get_or_init(probe)
}

/// Set (to anything but `0`), AMX counts as unavailable in this process: the bf16 GEMMs run on the AVX-512
/// BF16 dot products where the CPU has them (as on a Zen 4), and otherwise `auto` takes fp32 and `bf16` is
/// refused, as on a CPU without either.
pub const DISABLE_ENV: &str = "DCPT_NO_AMX";

/// What runs the bf16 GEMMs (bf16 operands in the tile layouts of `cpu::amx`, f32 accumulation). The layouts,
/// packers and epilogues are the same for both; only the micro-kernel of one output block differs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bf16Unit {
    /// AMX tiles (`tdpbf16ps`): Sapphire Rapids and later.
    AmxTiles,
    /// AVX-512 BF16 dot products (`vdpbf16ps` on 512-bit registers): Cooper Lake, Zen 4 and later, or an
    /// AMX CPU capped below AMX.
    Avx512Bf16,
}

impl Bf16Unit {
    pub fn name(self) -> &'static str {
        match self {
            Bf16Unit::AmxTiles => "amx",
            Bf16Unit::Avx512Bf16 => "avx512-bf16",
        }
    }
}

/// The unit this process runs bf16 GEMMs on: AMX tiles where they may run ([`amx_available`]), else the
/// AVX-512 BF16 dot products where the tier (after `DCPT_CPU`) is at least avx512 and the CPU has them, else
/// why neither can run. Probed once per process.
pub fn bf16_unit() -> std::result::Result<Bf16Unit, &'static str> {
    BF16.get_or_init(|| match amx_probe() {
        Ok(()) => Ok(Bf16Unit::AmxTiles),
        #[cfg(target_arch = "x86_64")]
        Err(_) if has_avx512_bf16() => Ok(Bf16Unit::Avx512Bf16),
        Err(amx) => Err(format!(
            "no AMX ({amx}) and no AVX-512 BF16 dot products ({})",
            if cpu_has_avx512_bf16() {
                format!("{CPU_CAP_ENV} caps this process at the {} tier", isa())
            } else {
                "the CPU has no AVX512_BF16".to_string()
            }
        )),
    })
    .as_ref()
    .copied()
    .map_err(String::as_str)
}

/// Whether this process can run the bf16 GEMMs ([`bf16_unit`]): on AMX tiles or on the AVX-512 BF16 dot
/// products.
pub fn available() -> bool {
    bf16_unit().is_ok()
}

/// Why [`available`] is false (`None` where the bf16 GEMMs run).
pub fn unavailable_reason() -> Option<&'static str> {
    bf16_unit().err()
}

/// Whether this process can run AMX bf16 tiles: the CPU has AMX-TILE and AMX-BF16, Linux granted the tile
/// state, [`DISABLE_ENV`] is not set and `DCPT_CPU` does not cap below amx. Probed once per process; the
/// first call asks the kernel for the permission.
pub fn amx_available() -> bool {
    amx_probe().is_ok()
}

/// The CPU's name as its maker gives it (CPUID's brand string, e.g. `AMD EPYC 7B13` or `Intel(R) Xeon(R)
/// Platinum 8481C CPU @ 2.70GHz`), so that timings and results can say what produced them; `None` where the
/// CPU gives none (or on other architectures).
pub fn cpu_model() -> Option<String> {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::__cpuid;
        // `cpuid` is a safe function in current Rust and an unsafe one in older releases.
        #[allow(unused_unsafe)]
        let max_extended = unsafe { __cpuid(0x8000_0000) }.eax;
        if max_extended < 0x8000_0004 {
            return None;
        }
        let mut bytes = Vec::with_capacity(48);
        for leaf in 0x8000_0002u32..=0x8000_0004 {
            #[allow(unused_unsafe)]
            let r = unsafe { __cpuid(leaf) };
            for word in [r.eax, r.ebx, r.ecx, r.edx] {
                bytes.extend_from_slice(&word.to_le_bytes());
            }
        }
        let text = String::from_utf8_lossy(&bytes);
        let name = text.trim_matches(|c: char| c == '\0' || c.is_whitespace());
        (!name.is_empty()).then(|| name.split_whitespace().collect::<Vec<_>>().join(" "))
    }
    #[cfg(not(target_arch = "x86_64"))]
    None
}

/// Why [`amx_available`] is false (`None` where the tiles run).
pub fn amx_unavailable_reason() -> Option<&'static str> {
    amx_probe().as_ref().err().map(String::as_str)
}

/// Whether the CPU has AMX-TILE and AMX-BF16 (CPUID leaf 7), or which of them it lacks. Only the CPU: the
/// tile permission and the caps are [`probe`]'s.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn cpu_has_amx_bf16() -> std::result::Result<(), String> {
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
    Ok(())
}

fn probe() -> std::result::Result<(), String> {
    if std::env::var_os(DISABLE_ENV).is_some_and(|v| v != "0") {
        return Err(format!("{DISABLE_ENV} is set"));
    }
    if let Ok(Some(cap)) = cpu_cap() {
        if cap < Isa::Amx {
            return Err(format!(
                "{CPU_CAP_ENV}={} caps this process below AMX",
                cap.name()
            ));
        }
    }
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    {
        cpu_has_amx_bf16()?;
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
    /// bf16 inputs, f32 accumulation, on the [`bf16_unit`] (AMX tiles or AVX-512 BF16).
    Bf16,
    /// f32 throughout: dcpt's panel GEMM on the AVX2 and AVX-512 tiers (`amx::panels`), the `gemm`
    /// crate on the portable one.
    Fp32,
}

impl Backend {
    pub fn name(self) -> &'static str {
        match self {
            Backend::Bf16 => "bf16",
            Backend::Fp32 => "fp32",
        }
    }
}

/// Whether the AVX-512 BF16 instructions (the converter and `vdpbf16ps`, with the byte/word and 256-bit forms
/// their masked tails use) run at this process's tier.
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx512_bf16() -> bool {
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| isa() >= Isa::Avx512 && cpu_has_avx512_bf16())
}

/// Whether the CPU has AVX512_BF16 on top of the avx512 tier's F/BW/VL, whatever the cap.
pub fn cpu_has_avx512_bf16() -> bool {
    static HAS: OnceLock<bool> = OnceLock::new();
    #[cfg(target_arch = "x86_64")]
    return cpu_has_at(&HAS, Isa::Avx512, || {
        std::arch::is_x86_feature_detected!("avx512bf16")
    });
    #[cfg(not(target_arch = "x86_64"))]
    cpu_has_at(&HAS, Isa::Avx512, || false)
}

/// Whether the CPU has AVX-VNNI (`vpdpbusd` in the VEX encoding: Alder Lake and later, Sapphire Rapids, Zen 5).
/// Only the CPU: the int8 kernels compare their tier with the capped one themselves.
pub fn cpu_has_avx_vnni() -> bool {
    static HAS: OnceLock<bool> = OnceLock::new();
    #[cfg(target_arch = "x86_64")]
    return cpu_has_at(&HAS, Isa::Avx2, || {
        std::arch::is_x86_feature_detected!("avxvnni")
    });
    #[cfg(not(target_arch = "x86_64"))]
    cpu_has_at(&HAS, Isa::Avx2, || false)
}

/// Whether the CPU has AVX512-VNNI (`vpdpbusd` on 512-bit registers: Cascade Lake and later, Zen 4), on top
/// of the avx512 tier's F/BW/VL.
pub fn cpu_has_avx512_vnni() -> bool {
    static HAS: OnceLock<bool> = OnceLock::new();
    #[cfg(target_arch = "x86_64")]
    return cpu_has_at(&HAS, Isa::Avx512, || {
        std::arch::is_x86_feature_detected!("avx512vnni")
    });
    #[cfg(not(target_arch = "x86_64"))]
    cpu_has_at(&HAS, Isa::Avx512, || false)
}

/// Whether the CPU has AMX-INT8 (`tdpbusd`: CPUID.(EAX=7,ECX=0):EDX bit 25) on top of the amx tier, and
/// AVX512-VNNI (the int8 GEMM's rows and k left over from whole tiles), whatever the cap. Only the CPU: whether
/// the tiles may run is [`amx_available`].
pub fn cpu_has_amx_int8() -> bool {
    static HAS: OnceLock<bool> = OnceLock::new();
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    return cpu_has_at(&HAS, Isa::Amx, || {
        // `cpuid` is a safe function in current Rust and an unsafe one in older releases.
        #[allow(unused_unsafe)]
        let edx = unsafe { std::arch::x86_64::__cpuid_count(7, 0) }.edx;
        edx & (1 << 25) != 0 && cpu_has_avx512_vnni()
    });
    #[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
    cpu_has_at(&HAS, Isa::Amx, || false)
}

/// A CPU feature that needs the CPU's own tier at least `tier`, probed once into `cell`.
fn cpu_has_at(cell: &OnceLock<bool>, tier: Isa, feature: impl FnOnce() -> bool) -> bool {
    *cell.get_or_init(|| cpu_isa() >= tier && feature())
}

/// Caps the instruction-set tier this process uses (`portable`, `avx2`, `avx512` or `amx`): a developer on an
/// AMX machine runs and times the AVX2 tier with `DCPT_CPU=avx2`, and the tests cover every tier the machine
/// has. A cap above what the CPU has changes nothing. It caps our own routines and the bf16 units (`avx512`
/// on an AMX CPU runs bf16 on the AVX-512 BF16 dot products, `avx2` runs no bf16); where f32 GEMMs run on
/// the `gemm` crate (the portable tier, attention's), it detects for itself, as candle's own kernels do, and the
/// int8 GEMM takes a VNNI form wherever the CPU has one. `scripts/as-avx2-cpu` hides the features from CPUID
/// itself, for all of these at once (and for other engines).
pub const CPU_CAP_ENV: &str = "DCPT_CPU";

/// The instruction-set tiers of our CPU routines, in order: each includes the ones before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Isa {
    /// What the compiler targets by default (SSE2 on x86-64): no run-time features.
    Portable,
    /// AVX2 with FMA (Intel Haswell and later, AMD Zen).
    Avx2,
    /// AVX-512 F/BW/VL (Skylake-SP and later, Zen 4).
    Avx512,
    /// AVX-512 plus AMX tiles (Sapphire Rapids and later); whether the tiles may run is [`amx_available`].
    Amx,
}

impl Isa {
    pub const ALL: [Isa; 4] = [Isa::Portable, Isa::Avx2, Isa::Avx512, Isa::Amx];

    pub fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
            Isa::Amx => "amx",
        }
    }

    pub fn parse(s: &str) -> std::result::Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|isa| isa.name() == s)
            .ok_or_else(|| {
                format!("{CPU_CAP_ENV}=`{s}` is not a tier: expected portable, avx2, avx512 or amx")
            })
    }
}

impl std::fmt::Display for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The cap [`CPU_CAP_ENV`] sets (`None` when unset or empty), or why its value is not a tier.
pub fn cpu_cap() -> std::result::Result<Option<Isa>, String> {
    match std::env::var(CPU_CAP_ENV) {
        Err(std::env::VarError::NotPresent) => Ok(None),
        Err(std::env::VarError::NotUnicode(v)) => Err(format!(
            "{CPU_CAP_ENV}={v:?} is not a tier: expected portable, avx2, avx512 or amx"
        )),
        Ok(v) if v.trim().is_empty() => Ok(None),
        Ok(v) => Isa::parse(v.trim()).map(Some),
    }
}

/// The highest tier the CPU itself has, ignoring the cap.
pub fn cpu_isa() -> Isa {
    static HAS: OnceLock<Isa> = OnceLock::new();
    *HAS.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx512f")
                && has!("avx512bw")
                && has!("avx512vl")
                && has!("avx2")
                && has!("fma")
            {
                // AMX's own probe (tile permission included) decides whether the tiles run; the tier only says
                // whether the CPU has them.
                #[cfg(target_os = "linux")]
                if cpu_has_amx_bf16().is_ok() {
                    return Isa::Amx;
                }
                return Isa::Avx512;
            }
            if has!("avx2") && has!("fma") {
                return Isa::Avx2;
            }
        }
        Isa::Portable
    })
}

/// The tier this process runs at: what the CPU has ([`cpu_isa`]), capped by [`CPU_CAP_ENV`]. An invalid cap is
/// ignored here and refused by [`check_cpu_cap`], which [`crate::Compute::resolve`] calls.
pub fn isa() -> Isa {
    static ISA: OnceLock<Isa> = OnceLock::new();
    *ISA.get_or_init(|| match cpu_cap() {
        Ok(Some(cap)) => cap.min(cpu_isa()),
        _ => cpu_isa(),
    })
}

/// Whether [`CPU_CAP_ENV`] holds a tier (or nothing); the error names the variable and the tiers.
pub fn check_cpu_cap() -> std::result::Result<(), String> {
    cpu_cap().map(|_| ())
}

#[cfg(test)]
mod cpu_model_tests {
    /// The brand string is the one Linux shows as `model name` (which it also reads from CPUID).
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    #[test]
    fn cpu_model_is_the_model_name_linux_shows() {
        let Ok(info) = std::fs::read_to_string("/proc/cpuinfo") else {
            return;
        };
        let Some(line) = info.lines().find(|l| l.starts_with("model name")) else {
            return;
        };
        let shown = line.split_once(':').map(|(_, v)| v).unwrap_or_default();
        let shown = shown.split_whitespace().collect::<Vec<_>>().join(" ");
        assert_eq!(super::cpu_model().as_deref(), Some(shown.as_str()));
    }
}
