//! The one run-time dispatch to wider instruction sets: a kernel is compiled three times (portable,
//! AVX2 + FMA, AVX-512F + FMA) and the widest the CPU supports runs. A kernel sees `WIDE = true` in
//! the wide builds and may then use fused multiply-adds; one that never asks (the RK4 kernel) gives
//! the same bits on every path, since the compiler never fuses on its own.

/// A computation compiled for each instruction set.
pub(crate) trait Kernel {
    /// Runs the computation; `WIDE` is true in the AVX2 and AVX-512 builds.
    fn run<const WIDE: bool>(&mut self);
}

/// Runs `kernel` in the widest build this CPU supports.
#[inline(always)]
pub(crate) fn dispatch<K: Kernel>(kernel: &mut K) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX-512F and FMA, checked just above.
            return unsafe { run_avx512(kernel) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX2 and FMA, checked just above.
            return unsafe { run_avx2(kernel) };
        }
    }
    kernel.run::<false>();
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
fn run_avx512<K: Kernel>(kernel: &mut K) {
    kernel.run::<true>();
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn run_avx2<K: Kernel>(kernel: &mut K) {
    kernel.run::<true>();
}
