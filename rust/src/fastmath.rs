//! Branch-free elementary functions that the compiler can vectorise across lanes.
//!
//! libm's `sin` costs ~5 ns and blocks vectorisation; [`sin`] reduces by π with a two-part
//! Cody–Waite constant and evaluates an odd Taylor polynomial to degree 23 on [−π/2, π/2]
//! (truncation < 2e-18), so it agrees with libm to a few ulp. Arguments beyond ±1e6 (where the
//! reduction would lose digits) and non-finite ones fall back to libm, lane by lane, so a value never
//! depends on which other values share its vector. [`tanh`] and [`expm1_nonpositive`] (the MLP
//! activations) share one exp kernel; torch's tanh is ~1.3 ns, libm's ~9 ns, this one vectorises.
// Constants carry their full decimal expansions.
#![allow(clippy::excessive_precision)]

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
/// (A per-lane [`sin`] in a loop stays scalar: its branch keeps LLVM from vectorising it.)
#[inline(always)]
pub fn sin_lanes<const L: usize>(x: &[f64; L]) -> [f64; L] {
    let mut out = [0.0; L];
    for l in 0..L {
        out[l] = sin_reduced(x[l]);
    }
    let mut any_slow = false;
    for l in 0..L {
        any_slow |= !(x[l].abs() < SIN_FAST_LIMIT);
    }
    if any_slow {
        for l in 0..L {
            if !(x[l].abs() < SIN_FAST_LIMIT) {
                out[l] = sin_libm(x[l]);
            }
        }
    }
    out
}

const LN2_HI: f64 = 6.931_471_803_691_238_164_90e-1; // ln 2's first 32 bits: k·LN2_HI is exact for |k| < 2^20
const LN2_LO: f64 = 1.908_214_929_270_587_700_02e-10;
/// Beyond this |x| tanh(x) rounds to ±1 and expm1 to −1 (for x < 0).
const SATURATION: f64 = 40.0;

const E2: f64 = inv_factorial(2);
const E3: f64 = inv_factorial(3);
const E4: f64 = inv_factorial(4);
const E5: f64 = inv_factorial(5);
const E6: f64 = inv_factorial(6);
const E7: f64 = inv_factorial(7);
const E8: f64 = inv_factorial(8);
const E9: f64 = inv_factorial(9);
const E10: f64 = inv_factorial(10);
const E11: f64 = inv_factorial(11);
const E12: f64 = inv_factorial(12);
const E13: f64 = inv_factorial(13);

/// eˣ − 1 for |x| ≤ 40 (NaN stays NaN), a few ulp from libm; branch-free.
///
/// x = k·ln2 + r with |r| ≤ ln2/2, eʳ − 1 by its Taylor series to degree 13 (truncation < 5e-18),
/// then eˣ − 1 = 2ᵏ(eʳ − 1) + (2ᵏ − 1), exact in the last step for k = 0 so small x keep full
/// relative precision.
#[inline(always)]
fn expm1_bounded(x: f64) -> f64 {
    let t = x * std::f64::consts::LOG2_E + MAGIC_ROUND;
    let k = t - MAGIC_ROUND;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    let p = E12 + r * E13;
    let p = E11 + r * p;
    let p = E10 + r * p;
    let p = E9 + r * p;
    let p = E8 + r * p;
    let p = E7 + r * p;
    let p = E6 + r * p;
    let p = E5 + r * p;
    let p = E4 + r * p;
    let p = E3 + r * p;
    let p = E2 + r * p;
    let em1 = r + r * r * p;
    // t's low mantissa bits hold k; 2^k is built from the exponent field.
    let ki = t.to_bits().wrapping_sub(MAGIC_ROUND.to_bits()) as i64;
    let scale = f64::from_bits((ki.wrapping_add(1023) as u64) << 52);
    scale * em1 + (scale - 1.0)
}

/// tanh(x), within a few ulp of libm for every finite x, NaN for NaN; vectorisable.
#[inline(always)]
pub fn tanh(x: f64) -> f64 {
    let a2 = 2.0 * x.abs();
    // Written so that NaN passes through (a comparison with NaN is false).
    let a2 = if a2 > SATURATION { SATURATION } else { a2 };
    let e = expm1_bounded(a2);
    (e / (e + 2.0)).copysign(x)
}

/// eˣ − 1 for x ≤ 0 (the negative branch of ELU/SELU); x < −40 gives −1 to double precision.
#[inline(always)]
pub fn expm1_nonpositive(x: f64) -> f64 {
    let x = x.clamp(-SATURATION, 0.0); // NaN stays NaN
    expm1_bounded(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tanh_and_expm1_match_libm() {
        let (mut worst_tanh, mut worst_expm1): (f64, f64) = (0.0, 0.0);
        let n = 400_000;
        for i in 0..=n {
            let x = -25.0 + 50.0 * f64::from(i) / f64::from(n);
            let want = x.tanh();
            worst_tanh = worst_tanh.max((tanh(x) - want).abs() / want.abs().max(f64::MIN_POSITIVE));
            if x <= 0.0 {
                let want = x.exp_m1();
                worst_expm1 = worst_expm1
                    .max((expm1_nonpositive(x) - want).abs() / want.abs().max(f64::MIN_POSITIVE));
            }
        }
        assert!(worst_tanh < 1e-15, "tanh worst relative error {worst_tanh}");
        assert!(
            worst_expm1 < 1e-15,
            "expm1 worst relative error {worst_expm1}"
        );
        for x in [
            1e-300,
            -1e-310,
            1e-8,
            0.3,
            19.0,
            30.0,
            1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ] {
            let rel = (tanh(x) - x.tanh()).abs() / x.tanh().abs();
            assert!(rel < 1e-15, "tanh({x}) = {} vs {}", tanh(x), x.tanh());
        }
        assert!(tanh(f64::NAN).is_nan() && expm1_nonpositive(f64::NAN).is_nan());
        assert_eq!(tanh(-0.0).to_bits(), (-0.0f64).to_bits());
        assert_eq!(expm1_nonpositive(-1e3), -1.0);
        assert_eq!(expm1_nonpositive(f64::NEG_INFINITY), -1.0);
    }

    #[test]
    fn sin_matches_libm_to_a_few_ulp() {
        let mut worst: f64 = 0.0;
        let n = 200_000;
        for i in 0..=n {
            let x = -1000.0 + 2000.0 * f64::from(i) / f64::from(n);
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
