//! Which SIMD code paths the kernels take, and one process-wide switch that
//! forces the portable ones.
//!
//! The five-point solver (`geometry::relpose_5pt`) and the renderer's band
//! loop (`sim::render`) have a second compilation or implementation for the
//! CPU: AVX2/FMA on x86-64 (chosen at run time by CPUID), NEON and `fmadd` on
//! aarch64 (baseline there, so no check). Both paths are tested against each
//! other; this switch exists so that a measurement (`examples/kernel_counts`)
//! can run the same binary on either path. It is one relaxed atomic load per
//! kernel call and is never set by the service.

use std::sync::atomic::{AtomicBool, Ordering};

static FORCE_PORTABLE: AtomicBool = AtomicBool::new(false);

/// Makes the kernels take their portable paths (`true`) or the CPU's own
/// (`false`, the default) from the next call on.
pub fn force_portable(on: bool) {
    FORCE_PORTABLE.store(on, Ordering::Relaxed);
}

/// Whether [`force_portable`] is on.
#[inline(always)]
pub fn portable_forced() -> bool {
    FORCE_PORTABLE.load(Ordering::Relaxed)
}

/// The accelerated path the dispatching kernels take on this CPU, for logs
/// and reports: `"avx2+fma"`, `"neon"` or `"portable"` (also when forced).
pub fn active_path() -> &'static str {
    if portable_forced() {
        return "portable";
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        return "avx2+fma";
    }
    #[cfg(target_arch = "aarch64")]
    return "neon";
    #[cfg(not(target_arch = "aarch64"))]
    "portable"
}

#[cfg(test)]
mod tests {
    use super::*;

    // The switch itself is not toggled here: the other tests of this binary
    // run in parallel and compare the dispatched path against the portable
    // one, which a forced switch would quietly make the same path.
    #[test]
    fn the_active_path_is_the_cpus_own() {
        assert!(!portable_forced());
        #[cfg(target_arch = "aarch64")]
        assert_eq!(active_path(), "neon");
        #[cfg(target_arch = "x86_64")]
        assert_eq!(
            active_path() == "avx2+fma",
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
        );
    }
}
