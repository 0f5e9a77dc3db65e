//! The one run-time dispatch to wider instruction sets. `simd_dispatch!` defines a function that
//! runs a kernel in the widest build this CPU supports: portable, AVX2 + FMA or AVX-512F + FMA.
//! The kernel is a generic function whose last const parameter, `WIDE`, is true in the two wide
//! builds; it may then use fused multiply-adds. A kernel that never asks (the RK4 kernel) gives the
//! same bits on every path, since the compiler never fuses on its own.
//!
//! A macro rather than a generic function over a kernel trait: measured, passing the kernel as a
//! trait object or struct through a generic wide wrapper made one-trajectory rollouts of the
//! 64-wide model 2× slower (docs/studies/performance.md), while plain functions with the kernel's own
//! arguments keep it inlined into the wide builds.

/// `simd_dispatch!(name, [generics], [generic args], (arg: Type, ...), kernel)` defines
/// `fn name<generics>(args)` calling `kernel::<generic args, WIDE>(args)` in the widest build.
macro_rules! simd_dispatch {
    ($name:ident, [$($g:tt)*], [$($ga:tt)*], ($($a:ident: $t:ty),*), $kernel:ident) => {
        fn $name<$($g)*>($($a: $t),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,fma")]
                fn avx512<$($g)*>($($a: $t),*) {
                    $kernel::<$($ga)*, true>($($a),*);
                }
                #[target_feature(enable = "avx2,fma")]
                fn avx2<$($g)*>($($a: $t),*) {
                    $kernel::<$($ga)*, true>($($a),*);
                }
                if std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU supports AVX-512F and FMA, checked just above.
                    return unsafe { avx512::<$($ga)*>($($a),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU supports AVX2 and FMA, checked just above.
                    return unsafe { avx2::<$($ga)*>($($a),*) };
                }
            }
            $kernel::<$($ga)*, false>($($a),*);
        }
    };
}

pub(crate) use simd_dispatch;
