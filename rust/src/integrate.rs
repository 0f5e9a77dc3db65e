//! Classical RK4 with a zero-order-hold input, and batched simulation.
//!
//! One step, with u held constant over [t, t + dt]:
//! k1 = f(x, u), k2 = f(x + dt/2·k1, u), k3 = f(x + dt/2·k2, u), k4 = f(x + dt·k3, u),
//! x⁺ = x + dt/6·(k1 + 2k2 + 2k3 + k4), then x⁺ += w with w ~ N(0, diag(process_noise_var)).
//!
//! Shapes (C order, batch-major): x0 `(batch, n_states)`, u `(batch, n_steps, n_inputs)`,
//! output `(batch, n_steps + 1, n_states)` with index 0 = x0. Measurement noise, if asked for, is
//! added to the returned copy only and never fed back.
//!
//! The kernel advances [`LANES`] trajectories in lock-step (structure of arrays) so the sine and the
//! RK4 arithmetic run as vector instructions; the widest instruction set the CPU offers is picked at
//! run time (`crate::simd`). Lanes never interact and no fused multiply-add is used, so every path gives the same
//! bits, and a trajectory's result does not depend on its neighbours or on the thread count.

use std::mem::MaybeUninit;

use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;

use crate::arguments::{check_len, check_memory, check_x0_u, noise_std, output_len};
use crate::error::{check_finite, Error, Result};
use crate::fastmath::{Lanes, LANES};
use crate::parallel::{self, stream_rng, Stream};
use crate::simd::simd_dispatch;
use crate::systems::{System, STACK_STATES};

/// The base of every central difference in koopfast (Rust and Python alike): see
/// [`central_difference_step`].
pub const CENTRAL_DIFFERENCE_STEP: f64 = 1e-6;

/// The step h of a central difference (f(v + h) − f(v − h)) / 2h in the entry `v`:
/// `base` · max(1, |v|), relative for large entries and absolute near zero. With `base` =
/// [`CENTRAL_DIFFERENCE_STEP`], truncation O(h²) and rounding O(ε/h) are both about 1e-10–1e-12
/// relative on a smooth step map.
#[inline]
pub fn central_difference_step(v: f64, base: f64) -> f64 {
    base * v.abs().max(1.0)
}

/// One RK4 step of `sys` from `x` with input `u` held over `dt`; writes x(t + dt) into `out`.
#[inline]
pub fn rk4_step<S: System + ?Sized>(sys: &S, x: &[f64], u: &[f64], dt: f64, out: &mut [f64]) {
    let n = x.len();
    if n <= STACK_STATES {
        let mut scratch = [0.0; 5 * STACK_STATES];
        rk4_with(sys, x, u, dt, out, &mut scratch[..5 * n]);
    } else {
        rk4_with(sys, x, u, dt, out, &mut vec![0.0; 5 * n]);
    }
}

#[inline(always)]
fn rk4_with<S: System + ?Sized>(
    sys: &S,
    x: &[f64],
    u: &[f64],
    dt: f64,
    out: &mut [f64],
    scratch: &mut [f64],
) {
    let n = x.len();
    let (k1, rest) = scratch.split_at_mut(n);
    let (k2, rest) = rest.split_at_mut(n);
    let (k3, rest) = rest.split_at_mut(n);
    let (k4, tmp) = rest.split_at_mut(n);
    let half = 0.5 * dt;
    sys.deriv(x, u, k1);
    for s in 0..n {
        tmp[s] = x[s] + half * k1[s];
    }
    sys.deriv(tmp, u, k2);
    for s in 0..n {
        tmp[s] = x[s] + half * k2[s];
    }
    sys.deriv(tmp, u, k3);
    for s in 0..n {
        tmp[s] = x[s] + dt * k3[s];
    }
    sys.deriv(tmp, u, k4);
    let sixth = dt / 6.0;
    for s in 0..n {
        out[s] = x[s] + sixth * (k1[s] + 2.0 * k2[s] + 2.0 * k3[s] + k4[s]);
    }
}

/// Options of [`simulate`].
#[derive(Debug, Clone, PartialEq)]
pub struct PlantOptions {
    /// Step size (> 0); in a closed loop also the controller's sampling time (the model's Δt).
    pub dt: f64,
    /// Process-noise variance per state (length `n_states`), or one value for all, or empty for
    /// none; added to the state after every step and propagated.
    pub process_noise_var: Vec<f64>,
    /// Measurement-noise variance, same conventions; added to the returned copy only ([`simulate`])
    /// or to the state the controller sees ([`crate::closed_loop_plant`]).
    pub measurement_noise_var: Vec<f64>,
    /// Seed of the noise streams.
    pub seed: u64,
    /// Number of threads (`None`: all cores).
    pub threads: Option<usize>,
}

impl PlantOptions {
    /// Noise-free options with step `dt`.
    pub fn new(dt: f64) -> Self {
        Self {
            dt,
            process_noise_var: vec![],
            measurement_noise_var: vec![],
            seed: 0,
            threads: None,
        }
    }
}

/// Output of [`simulate`].
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectories {
    /// States `(batch, n_steps + 1, n_states)`, C order; NaN from a trajectory's divergence on.
    pub states: Vec<f64>,
    /// Per trajectory, the first step whose state was non-finite, if any.
    pub diverged_step: Vec<Option<usize>>,
    /// Number of trajectories.
    pub batch: usize,
    /// Number of steps.
    pub n_steps: usize,
    /// State dimension.
    pub n_states: usize,
}

/// Simulates a batch of trajectories of `sys` with RK4 and a zero-order-hold input.
///
/// `x0` is `(batch, n_states)` and `u` is `(batch, n_steps, n_inputs)`, both C order. A trajectory
/// that becomes non-finite is reported in [`Trajectories::diverged_step`] and filled with NaN from
/// that step on; the rest of the batch is unaffected.
///
/// # Errors
/// [`Error::Shape`] for inconsistent shapes, [`Error::NonFinite`] for NaN/inf in `x0` or `u`,
/// [`Error::Value`] for `dt <= 0`, bad noise variances or `threads == Some(0)`.
pub fn simulate<S: System>(
    sys: &S,
    x0: &[f64],
    x0_shape: &[usize],
    u: &[f64],
    u_shape: &[usize],
    opts: &PlantOptions,
) -> Result<Trajectories> {
    let (n, m) = (sys.n_states(), sys.n_inputs());
    if !(SUPPORTED_DIMS.0.contains(&n) && SUPPORTED_DIMS.1.contains(&m)) {
        return Err(Error::value(
            "system",
            format!(
                "{} states and {} inputs: the simulation kernel supports 1-4 states and 1-2 inputs",
                n, m
            ),
        ));
    }
    let (batch, n_steps) = check_x0_u(x0_shape, u_shape, n, m)?;
    check_len("x0", x0, x0_shape)?;
    check_len("u", u, u_shape)?;
    if !(opts.dt.is_finite() && opts.dt > 0.0) {
        return Err(Error::value(
            "dt",
            format!("must be finite and > 0, got {}", opts.dt),
        ));
    }
    let process_std = noise_std("process_noise_var", &opts.process_noise_var, n)?;
    let measurement_std = noise_std("measurement_noise_var", &opts.measurement_noise_var, n)?;
    check_finite("x0", x0, x0_shape)?;
    check_finite("u", u, u_shape)?;

    let per_traj = (n_steps + 1) * n;
    check_memory(batch as u128 * (n_steps as u128 + 1) * n as u128, || {
        format!("{batch} × {} × {n} states", n_steps + 1)
    })?;
    let len = output_len(&[batch, n_steps + 1, n])?;
    let mut states: Vec<f64> = Vec::with_capacity(len);
    let mut diverged_step = vec![None; batch];
    let job = Block {
        x0,
        u,
        n,
        m,
        n_steps,
        dt: opts.dt,
        process_std: &process_std,
        measurement_std: &measurement_std,
        seed: opts.seed,
    };
    parallel::run(opts.threads, || {
        states.spare_capacity_mut()[..len]
            .par_chunks_mut(LANES * per_traj)
            .zip(diverged_step.par_chunks_mut(LANES))
            .enumerate()
            .for_each(|(b, (out, div))| run_block(sys, &job, b * LANES, out, div));
    })?;
    // SAFETY: every block wrote every element of its chunk (values, or NaN after divergence).
    unsafe { states.set_len(len) };
    Ok(Trajectories {
        states,
        diverged_step,
        batch,
        n_steps,
        n_states: n,
    })
}

struct Block<'a> {
    x0: &'a [f64],
    u: &'a [f64],
    n: usize,
    m: usize,
    n_steps: usize,
    dt: f64,
    process_std: &'a [f64],
    measurement_std: &'a [f64],
    seed: u64,
}

fn run_block<S: System>(
    sys: &S,
    job: &Block,
    first: usize,
    out: &mut [MaybeUninit<f64>],
    div: &mut [Option<usize>],
) {
    // Fixed state and input sizes keep the lane arrays in registers; the built-in systems have
    // 2 or 4 states and one input, the rest of the table costs only code size.
    macro_rules! dims {
        ($(($n:literal, $m:literal)),*) => {
            match (job.n, job.m) {
                $(($n, $m) => run_block_dispatch::<S, $n, $m>(sys, job, first, out, div),)*
                (n, m) => unreachable!("no kernel for {n} states and {m} inputs; see SUPPORTED_DIMS"),
            }
        };
    }
    dims!(
        (1, 1),
        (2, 1),
        (3, 1),
        (4, 1),
        (1, 2),
        (2, 2),
        (3, 2),
        (4, 2)
    );
}

/// State and input sizes the lock-step kernel is compiled for.
pub const SUPPORTED_DIMS: (
    std::ops::RangeInclusive<usize>,
    std::ops::RangeInclusive<usize>,
) = (1..=4, 1..=2);

/// One block in the build `WIDE` asks for; the RK4 arithmetic never fuses, so every build gives
/// the same bits.
#[inline(always)]
fn run_sim<S: System, const N: usize, const M: usize, const WIDE: bool>(
    sys: &S,
    job: &Block,
    first: usize,
    out: &mut [MaybeUninit<f64>],
    div: &mut [Option<usize>],
) {
    run_block_impl::<S, N, M>(sys, job, first, out, div);
}

simd_dispatch!(
    run_block_dispatch,
    [S: System, const N: usize, const M: usize],
    [S, N, M],
    (sys: &S, job: &Block, first: usize, out: &mut [MaybeUninit<f64>], div: &mut [Option<usize>]),
    run_sim
);

#[inline(always)]
fn axpy_lanes<const N: usize>(x: &[Lanes; N], a: f64, y: &[Lanes; N]) -> [Lanes; N] {
    let mut out = [[0.0; LANES]; N];
    for s in 0..N {
        for l in 0..LANES {
            out[s][l] = x[s][l] + a * y[s][l];
        }
    }
    out
}

#[inline(always)]
fn run_block_impl<S: System, const N: usize, const M: usize>(
    sys: &S,
    job: &Block,
    first: usize,
    out: &mut [MaybeUninit<f64>],
    div: &mut [Option<usize>],
) {
    let steps = job.n_steps;
    let lanes = div.len();
    let per_traj = (steps + 1) * N;
    let (half, sixth) = (0.5 * job.dt, job.dt / 6.0);
    // The block's inputs, transposed once to (step, input, lane) so each step reads one vector.
    let mut u_soa = vec![[0.0; LANES]; steps * M];
    for l in 0..lanes {
        let u_l = &job.u[(first + l) * steps * M..(first + l + 1) * steps * M];
        for (i, v) in u_l.iter().enumerate() {
            u_soa[i][l] = *v;
        }
    }
    let mut process_rng: Vec<_> = (0..lanes)
        .map(|l| stream_rng(job.seed, first + l, Stream::ProcessNoise))
        .collect();

    // The block's states in (step, state, lane) order; written out per trajectory at the end so
    // the step loop is pure vector arithmetic.
    let mut hist = vec![[0.0; LANES]; (steps + 1) * N];
    // Padding lanes of the last block start at 0 with u = 0 and are never written out.
    let mut x = [[0.0; LANES]; N];
    for l in 0..lanes {
        for s in 0..N {
            x[s][l] = job.x0[(first + l) * N + s];
        }
    }
    hist[..N].copy_from_slice(&x);
    let (mut k1, mut k2, mut k3, mut k4) = (
        [[0.0; LANES]; N],
        [[0.0; LANES]; N],
        [[0.0; LANES]; N],
        [[0.0; LANES]; N],
    );
    for k in 0..steps {
        let ub = &u_soa[k * M..(k + 1) * M];
        sys.deriv_lanes(&x, ub, &mut k1);
        sys.deriv_lanes(&axpy_lanes(&x, half, &k1), ub, &mut k2);
        sys.deriv_lanes(&axpy_lanes(&x, half, &k2), ub, &mut k3);
        sys.deriv_lanes(&axpy_lanes(&x, job.dt, &k3), ub, &mut k4);
        for s in 0..N {
            for l in 0..LANES {
                x[s][l] += sixth * (k1[s][l] + 2.0 * k2[s][l] + 2.0 * k3[s][l] + k4[s][l]);
            }
        }
        if !job.process_std.is_empty() {
            for l in 0..lanes {
                for s in 0..N {
                    let w: f64 = StandardNormal.sample(&mut process_rng[l]);
                    x[s][l] += job.process_std[s] * w;
                }
            }
        }
        hist[(k + 1) * N..(k + 2) * N].copy_from_slice(&x);
    }

    for l in 0..lanes {
        let traj = &mut out[l * per_traj..(l + 1) * per_traj];
        let mut measure_rng = stream_rng(job.seed, first + l, Stream::MeasurementNoise);
        for k in 0..=steps {
            let row = &mut traj[k * N..(k + 1) * N];
            let state = &hist[k * N..(k + 1) * N];
            if div[l].is_none() && state.iter().any(|v| !v[l].is_finite()) {
                div[l] = Some(k);
            }
            if div[l].is_some() {
                row.iter_mut().for_each(|r| *r = MaybeUninit::new(f64::NAN));
                continue;
            }
            for s in 0..N {
                let noise = match job.measurement_std {
                    [] => 0.0,
                    std => std[s] * Distribution::<f64>::sample(&StandardNormal, &mut measure_rng),
                };
                row[s] = MaybeUninit::new(state[s][l] + noise);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::systems::Pendulum;

    fn inputs(batch: usize, steps: usize) -> (Vec<f64>, Vec<f64>) {
        let x0 = (0..batch * 2)
            .map(|i| ((i as f64) * 0.37).sin() * 2.0)
            .collect();
        let u = (0..batch * steps)
            .map(|i| ((i as f64) * 0.11).cos())
            .collect();
        (x0, u)
    }

    #[test]
    fn results_do_not_depend_on_thread_count() {
        let (x0, u) = inputs(101, 30);
        let run = |threads| {
            let opts = PlantOptions {
                process_noise_var: vec![1e-3],
                measurement_noise_var: vec![1e-4, 2e-4],
                seed: 3,
                threads,
                ..PlantOptions::new(0.01)
            };
            simulate(
                &Pendulum::default(),
                &x0,
                &[101, 2],
                &u,
                &[101, 30, 1],
                &opts,
            )
            .unwrap()
            .states
        };
        let one = run(Some(1));
        assert_eq!(one, run(Some(2)));
        assert_eq!(one, run(Some(3)));
        assert_eq!(one, run(None));
    }

    #[test]
    fn bad_arguments_are_named() {
        let p = Pendulum::default();
        let (x0, u) = inputs(3, 4);
        let opts = PlantOptions::new(0.01);
        let err = simulate(&p, &x0, &[2, 3], &u, &[3, 4, 1], &opts).unwrap_err();
        assert!(matches!(err, Error::Shape { what: "x0", .. }), "{err}");
        let err = simulate(&p, &x0, &[3, 2], &u, &[3, 2, 2], &opts).unwrap_err();
        assert!(matches!(err, Error::Shape { what: "u", .. }), "{err}");
        let err = simulate(&p, &x0, &[3, 2], &u, &[3, 4, 1], &PlantOptions::new(-1.0)).unwrap_err();
        assert!(err.to_string().starts_with("dt:"), "{err}");
        let mut bad = x0.clone();
        bad[3] = f64::NAN;
        let err = simulate(&p, &bad, &[3, 2], &u, &[3, 4, 1], &opts).unwrap_err();
        assert!(
            matches!(err, Error::NonFinite { what: "x0", ref index, .. } if index == &vec![1, 1]),
            "{err}"
        );
        let err = simulate(
            &p,
            &x0,
            &[3, 2],
            &u,
            &[3, 4, 1],
            &PlantOptions {
                threads: Some(0),
                ..opts.clone()
            },
        )
        .unwrap_err();
        assert!(err.to_string().starts_with("threads:"), "{err}");
    }

    #[test]
    fn a_diverging_trajectory_is_isolated() {
        use crate::systems::Duffing;
        let d = Duffing::new(1.0, -1.0, 0.0).unwrap();
        let x0 = [0.1, 0.0, 50.0, 0.0, -0.2, 0.1];
        let u = vec![0.0; 3 * 400];
        let out = simulate(&d, &x0, &[3, 2], &u, &[3, 400, 1], &PlantOptions::new(0.05)).unwrap();
        assert_eq!(out.diverged_step[0], None);
        assert_eq!(out.diverged_step[2], None);
        let step = out.diverged_step[1].unwrap();
        assert!(out.states[401 * 2 + step * 2..802 * 2]
            .iter()
            .all(|v| v.is_nan()));
        assert!(out.states[..401 * 2].iter().all(|v| v.is_finite()));
    }

    #[test]
    fn rk4_step_matches_the_batch_kernel() {
        let p = Pendulum::default();
        let x0 = [1.0, -0.5, 0.3, 2.0, -1.9, 0.1];
        let u = [0.5, -1.0, 0.25];
        let traj = simulate(&p, &x0, &[3, 2], &u, &[3, 1, 1], &PlantOptions::new(0.01)).unwrap();
        for b in 0..3 {
            let mut out = [0.0; 2];
            rk4_step(&p, &x0[2 * b..2 * b + 2], &u[b..b + 1], 0.01, &mut out);
            assert_eq!(&traj.states[b * 4 + 2..b * 4 + 4], &out[..]);
        }
    }
}
