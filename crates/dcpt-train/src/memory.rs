//! How the training process keeps its memory.
//!
//! A training step allocates and frees the same few hundred megabytes to gigabytes of activations, gradients and
//! bf16 packs every step. glibc's malloc serves large blocks with `mmap` and returns them (and the heap's free top)
//! to the kernel on `free`, so every step faults all of that memory in again: ~138 000 page faults per
//! paper-config foundation step at batch 2 (`perf stat -e page-faults`), each a kernel entry that zeroes a page,
//! and on a multi-threaded process often a TLB shoot-down across the cores. Keeping freed memory in the process
//! brought that to ~750 and made the bf16 step faster in seven of seven alternating runs of the `train_step`
//! bench (3145 → 2005 and 3252 → 2002 ms in the last two; fp32 gained less, and not in every run); peak RSS was
//! unchanged (2.86 GB either way). Memory stays mapped until the process ends, which for a training run is what
//! it needs anyway.

/// The malloc variables that, when the user set any of them, make [`keep_freed_memory`] leave glibc as
/// configured.
const USER_SETTINGS: [&str; 4] = [
    "MALLOC_MMAP_MAX_",
    "MALLOC_MMAP_THRESHOLD_",
    "MALLOC_TRIM_THRESHOLD_",
    "MALLOC_TOP_PAD_",
];

/// Tells glibc's malloc to serve every block from its heaps (no per-block `mmap`), never to trim them below
/// 2 GiB of free space, and to grow them 64 MiB at a time. Returns whether the settings were applied: not on
/// other C libraries, not where the user set glibc's `MALLOC_*` variables (theirs win), and not if glibc
/// refused one. Call it once, before the training loop.
pub fn keep_freed_memory() -> bool {
    if USER_SETTINGS.iter().any(|v| std::env::var_os(v).is_some()) {
        return false;
    }
    apply()
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn apply() -> bool {
    // SAFETY: mallopt only changes malloc's tunables; it is safe to call at any time from any thread.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0) == 1
            && libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX) == 1
            && libc::mallopt(libc::M_TOP_PAD, 64 << 20) == 1
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn apply() -> bool {
    false
}

#[cfg(test)]
mod tests {
    /// On glibc the settings are accepted, and the process still allocates, frees and reuses large blocks.
    #[test]
    fn settings_apply_on_glibc_and_allocation_still_works() {
        let applied = super::keep_freed_memory();
        if cfg!(all(target_os = "linux", target_env = "gnu"))
            && super::USER_SETTINGS
                .iter()
                .all(|v| std::env::var_os(v).is_none())
        {
            assert!(applied);
        }
        for round in 0..3u8 {
            let big = vec![round; 96 << 20];
            assert!(big.iter().all(|&b| b == round));
        }
    }
}
