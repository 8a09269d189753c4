//! The calling thread's handling of subnormal floats (|x| < 1.2e-38).
//!
//! IEEE arithmetic keeps subnormals, as PyTorch does by default, and x86 cores compute with
//! them through a slow microcode path. A converged CT-graph policy produces many (squared
//! gradients of near-certain actions): a late MASK LC task's update ran about 30% longer with
//! them in one measurement. [`set_flush_denormals`] sets the SSE control bits that read subnormal inputs as zero
//! (DAZ) and flush subnormal results to zero (FTZ), for runs that choose speed over
//! IEEE-exact results below 1.2e-38 (`flush_denormals` in the run config).

/// MXCSR's flush-to-zero (bit 15) and denormals-are-zero (bit 6).
#[cfg(target_arch = "x86_64")]
const FTZ_DAZ: u32 = (1 << 15) | (1 << 6);

/// Whether this thread flushes subnormals (always false off x86-64).
pub fn flush_denormals() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        mxcsr() & FTZ_DAZ == FTZ_DAZ
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Sets whether this thread flushes subnormal inputs and results to zero; returns the
/// previous setting. A no-op off x86-64.
pub fn set_flush_denormals(on: bool) -> bool {
    let was = flush_denormals();
    #[cfg(target_arch = "x86_64")]
    {
        let csr = mxcsr();
        set_mxcsr(if on { csr | FTZ_DAZ } else { csr & !FTZ_DAZ });
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = on;
    was
}

#[cfg(target_arch = "x86_64")]
fn mxcsr() -> u32 {
    let mut csr = 0u32;
    // SAFETY: stmxcsr stores the 32-bit control register into `csr`; SSE is baseline on x86-64.
    unsafe {
        std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack, preserves_flags));
    }
    csr
}

#[cfg(target_arch = "x86_64")]
fn set_mxcsr(csr: u32) {
    // SAFETY: ldmxcsr loads a value read from the register with only the FTZ/DAZ bits changed,
    // both valid on every x86-64 CPU with SSE2 (DAZ since the Pentium 4).
    unsafe {
        std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack, readonly, preserves_flags));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flushing_turns_subnormal_results_into_zero_and_back() {
        let tiny = std::hint::black_box(1e-20f32);
        let was = set_flush_denormals(false);
        assert!(!flush_denormals());
        assert!(
            (std::hint::black_box(tiny) * tiny) > 0.0,
            "IEEE keeps the subnormal"
        );
        set_flush_denormals(true);
        if cfg!(target_arch = "x86_64") {
            assert!(flush_denormals());
            assert_eq!(std::hint::black_box(tiny) * tiny, 0.0, "flushed to zero");
        }
        set_flush_denormals(was);
    }
}
