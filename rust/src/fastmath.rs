//! Branch-free elementary functions that the compiler can vectorise across lanes.
//!
//! libm's `sin` costs ~5 ns and blocks vectorisation; [`sin`] reduces by π with a two-part
//! Cody–Waite constant and evaluates an odd Taylor polynomial to degree 23 on [−π/2, π/2]
//! (truncation < 2e-18), so it agrees with libm to a few ulp. Arguments beyond ±1e6 (where the
//! reduction would lose digits) and non-finite ones fall back to libm, lane by lane, so a value never
//! depends on which other values share its vector.

/// Width of the lock-step blocks used by the simulation kernels: 32 trajectories are four AVX-512
/// (eight AVX2) vectors per state, enough independent work to hide the sine's latency chain.
pub const LANES: usize = 32;

/// One value per lane.
pub type Lanes = [f64; LANES];

const MAGIC_ROUND: f64 = 6_755_399_441_055_744.0; // 1.5·2^52: adding it rounds to an integer
const PI_HI: f64 = 3.141_592_653_468_251_228_34; // π's first 33 bits: k·PI_HI is exact for |k| < 2^20
const PI_LO: f64 = 1.215_420_101_301_238_449_86e-10;
const SIN_FAST_LIMIT: f64 = 1.0e6;

const fn inv_factorial(n: u32) -> f64 {
    let mut f = 1.0;
    let mut i = 2;
    while i <= n {
        f *= i as f64;
        i += 1;
    }
    1.0 / f
}

const S3: f64 = -inv_factorial(3);
const S5: f64 = inv_factorial(5);
const S7: f64 = -inv_factorial(7);
const S9: f64 = inv_factorial(9);
const S11: f64 = -inv_factorial(11);
const S13: f64 = inv_factorial(13);
const S15: f64 = -inv_factorial(15);
const S17: f64 = inv_factorial(17);
const S19: f64 = -inv_factorial(19);
const S21: f64 = inv_factorial(21);
const S23: f64 = -inv_factorial(23);

#[inline(always)]
fn sin_reduced(x: f64) -> f64 {
    let t = x * std::f64::consts::FRAC_1_PI + MAGIC_ROUND;
    let k = t - MAGIC_ROUND;
    let odd = t.to_bits() << 63; // parity of k, moved to the sign bit
    let r = (x - k * PI_HI) - k * PI_LO;
    let r2 = r * r;
    let p = S21 + r2 * S23;
    let p = S19 + r2 * p;
    let p = S17 + r2 * p;
    let p = S15 + r2 * p;
    let p = S13 + r2 * p;
    let p = S11 + r2 * p;
    let p = S9 + r2 * p;
    let p = S7 + r2 * p;
    let p = S5 + r2 * p;
    let p = S3 + r2 * p;
    let s = r + r * r2 * p;
    f64::from_bits(s.to_bits() ^ odd)
}

/// sin(x), accurate to a few ulp; vectorisable when inlined into a loop over lanes.
#[inline(always)]
pub fn sin(x: f64) -> f64 {
    if x.abs() < SIN_FAST_LIMIT {
        sin_reduced(x)
    } else {
        sin_libm(x)
    }
}

// Out of line and cold: an inlined `x.sin()` is the speculatable `llvm.sin`, which LLVM would then
// evaluate for every lane and blend, costing the libm call on the fast path too.
#[cold]
#[inline(never)]
fn sin_libm(x: f64) -> f64 {
    x.sin()
}

/// sin of every lane; the fast path runs as one vector loop, the rare fallback lane by lane.
#[inline(always)]
pub fn sin_lanes(x: &Lanes) -> Lanes {
    let mut out = [0.0; LANES];
    for l in 0..LANES {
        out[l] = sin_reduced(x[l]);
    }
    let mut any_slow = false;
    for l in 0..LANES {
        any_slow |= !(x[l].abs() < SIN_FAST_LIMIT);
    }
    if any_slow {
        for l in 0..LANES {
            if !(x[l].abs() < SIN_FAST_LIMIT) {
                out[l] = sin_libm(x[l]);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sin_matches_libm_to_a_few_ulp() {
        let mut worst: f64 = 0.0;
        let n = 200_000;
        for i in 0..=n {
            let x = -1000.0 + 2000.0 * (i as f64) / (n as f64);
            let err = (sin(x) - x.sin()).abs();
            worst = worst.max(err);
        }
        assert!(worst < 4e-16, "worst abs error {worst}");
    }

    #[test]
    fn sin_lanes_equals_scalar_and_handles_extremes() {
        let special = [0.0, -0.0, 1e-300, 3.0, -7.5, 2e6, f64::NAN, f64::INFINITY];
        let mut x: Lanes = [0.25; LANES];
        x[..special.len()].copy_from_slice(&special);
        let v = sin_lanes(&x);
        for l in 0..LANES {
            let s = sin(x[l]);
            assert!(v[l].to_bits() == s.to_bits() || (v[l].is_nan() && s.is_nan()));
        }
        assert_eq!(v[5], 2e6f64.sin());
        assert!(v[6].is_nan() && v[7].is_nan());
    }
}
