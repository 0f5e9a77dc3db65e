//! State feedback through a learned lifting, and the closed loops: on the model itself
//! ([`closed_loop_model`]: the rollout with u = u_ref − G (z − Φ(x_ref)), saturated) and on the true
//! plant ([`closed_loop_plant`]: the feedback computed from Φ of the (optionally noisy) measured
//! state and applied to the nonlinear system, integrated with RK4 and a zero-order hold).

use rand_distr::{Distribution, StandardNormal};

use crate::batch::{check_states, run_batch, BlockKernel, BlockOut, InputSource, Layout, ModelJob};
use crate::checks::{check_len, noise_std};
use crate::error::{check_finite, check_shape, Error, Result};
use crate::integrate::{rk4_step, PlantOptions};
use crate::koopman::KoopmanModel;
use crate::layers::{dense, Activation, Dense, Workspace};
use crate::parallel::{self, stream_rng, Stream};
use crate::rollout::{Rollout, RolloutOptions};
use crate::systems::System;

/// State feedback u = clamp(u_ref − G (z − z_ref), u_min, u_max) with z_ref = Φ(x_ref).
#[derive(Debug, Clone, PartialEq)]
pub struct Feedback {
    /// Weight −G and bias u_ref + G z_ref, so the feedback is one dense layer.
    law: Dense,
    u_min: Vec<f64>,
    u_max: Vec<f64>,
}

impl Feedback {
    /// Feedback for `model` from the gain G `(n_inputs, n_lifted)`, the reference state and input,
    /// and optional per-input bounds (`None`: unbounded).
    ///
    /// # Errors
    /// [`Error::Shape`] / [`Error::Value`] naming `gain`, `x_ref`, `u_ref`, `u_min` or `u_max`.
    pub fn new(
        model: &KoopmanModel,
        gain: &[f64],
        gain_shape: &[usize],
        x_ref: &[f64],
        u_ref: &[f64],
        u_min: Option<&[f64]>,
        u_max: Option<&[f64]>,
    ) -> Result<Self> {
        let (m, p) = (model.n_inputs(), model.n_lifted());
        check_shape(
            "gain",
            gain_shape,
            &[Some(m), Some(p)],
            &["n_inputs", "n_lifted"],
        )?;
        check_len("gain", gain, gain_shape)?;
        check_finite("gain", gain, gain_shape)?;
        check_shape(
            "x_ref",
            &[x_ref.len()],
            &[Some(model.n_states())],
            &["n_states"],
        )?;
        check_finite("x_ref", x_ref, &[x_ref.len()])?;
        check_shape("u_ref", &[u_ref.len()], &[Some(m)], &["n_inputs"])?;
        check_finite("u_ref", u_ref, &[m])?;
        let bound = |what: &'static str, v: Option<&[f64]>, default: f64| -> Result<Vec<f64>> {
            match v {
                None => Ok(vec![default; m]),
                Some(v) => {
                    check_shape(what, &[v.len()], &[Some(m)], &["n_inputs"])?;
                    if let Some(bad) = v.iter().find(|b| b.is_nan()) {
                        return Err(Error::value(what, format!("must not be NaN, got {bad}")));
                    }
                    Ok(v.to_vec())
                }
            }
        };
        let u_min = bound("u_min", u_min, f64::NEG_INFINITY)?;
        let u_max = bound("u_max", u_max, f64::INFINITY)?;
        if let Some(j) = (0..m).find(|j| u_min[*j] > u_max[*j]) {
            return Err(Error::value(
                "u_min",
                format!(
                    "u_min[{j}] = {} exceeds u_max[{j}] = {}",
                    u_min[j], u_max[j]
                ),
            ));
        }
        let z_ref = model.lift_one(x_ref)?;
        let neg_gain: Vec<f64> = gain.iter().map(|g| -g).collect();
        let bias: Vec<f64> = (0..m)
            .map(|j| u_ref[j] + (0..p).map(|i| gain[j * p + i] * z_ref[i]).sum::<f64>())
            .collect();
        if !bias.iter().all(|b| b.is_finite()) {
            return Err(Error::value(
                "x_ref",
                "Φ(x_ref) is not finite for this model",
            ));
        }
        Ok(Self {
            law: Dense::new("gain", &neg_gain, gain_shape, &bias)?,
            u_min,
            u_max,
        })
    }

    /// u[..m] from z[..p].
    #[inline(always)]
    pub(crate) fn apply<const L: usize, const FMA: bool>(
        &self,
        z: &[[f64; L]],
        u: &mut [[f64; L]],
    ) {
        dense::<L, FMA>(&self.law, Activation::Identity, z, u);
        for (j, uj) in u[..self.u_min.len()].iter_mut().enumerate() {
            let (lo, hi) = (self.u_min[j], self.u_max[j]);
            for v in uj.iter_mut() {
                // NaN passes through: both comparisons are false.
                *v = if *v < lo {
                    lo
                } else if *v > hi {
                    hi
                } else {
                    *v
                };
            }
        }
    }
}

impl Feedback {
    /// The inputs u `(batch, n_inputs)` at states x `(batch, n_states)` through `model`: what the
    /// controller applies at one measured state, or at each state of a batch. Each state is lifted
    /// on its own, so a result does not depend on the batch or the thread count.
    ///
    /// # Errors
    /// [`Error::Shape`] / [`Error::NonFinite`] naming `x`, [`Error::Value`] if `self` was built for
    /// another model or for `threads == Some(0)`.
    pub fn inputs(
        &self,
        model: &KoopmanModel,
        x: &[f64],
        x_shape: &[usize],
        threads: Option<usize>,
    ) -> Result<Vec<f64>> {
        use rayon::prelude::*;

        let batch = check_states("x", model, x, x_shape)?;
        check_feedback(model, self)?;
        let (n, m) = (model.n_states(), model.n_inputs());
        let mut u = vec![0.0; batch * m];
        parallel::run(threads, || {
            u.par_chunks_mut(m * 64)
                .zip(x.par_chunks(n * 64))
                .for_each(|(u_chunk, x_chunk)| {
                    let mut ws = Workspace::<1>::new(model);
                    let mut z = vec![[0.0; 1]; model.buffer_width()];
                    let mut uu = vec![[0.0; 1]; model.buffer_width()];
                    for (u_row, x_row) in u_chunk.chunks_mut(m).zip(x_chunk.chunks(n)) {
                        let xl: Vec<[f64; 1]> = x_row.iter().map(|v| [*v]).collect();
                        model.lift::<1, false>(&xl, &mut z, &mut ws);
                        self.apply::<1, false>(&z, &mut uu);
                        for (o, v) in u_row.iter_mut().zip(&uu) {
                            *o = v[0];
                        }
                    }
                });
        })?;
        Ok(u)
    }
}

/// Runs the feedback loop on the model itself for `n_steps` from `x0` `(batch, n_states)`.
///
/// # Errors
/// As [`rollout`]; `feedback` must have been built for this model.
pub fn closed_loop_model(
    model: &KoopmanModel,
    feedback: &Feedback,
    x0: &[f64],
    x0_shape: &[usize],
    n_steps: usize,
    opts: &RolloutOptions,
) -> Result<Rollout> {
    let batch = check_states("x0", model, x0, x0_shape)?;
    check_feedback(model, feedback)?;
    let layout = Layout {
        n: model.n_states(),
        m: model.n_inputs(),
        p: model.n_lifted(),
        n_steps,
    };
    let job = ModelJob {
        model,
        inputs: InputSource::Feedback(feedback),
        x0,
        layout,
        correct: opts.correct,
    };
    run_batch(&job, batch, layout, opts.return_lifted, true, opts.threads)
}

fn check_feedback(model: &KoopmanModel, feedback: &Feedback) -> Result<()> {
    if feedback.law.n_in() != model.n_lifted() || feedback.law.n_out() != model.n_inputs() {
        return Err(Error::value(
            "feedback",
            format!(
                "built for {} lifted states and {} inputs, the model has {} and {}",
                feedback.law.n_in(),
                feedback.law.n_out(),
                model.n_lifted(),
                model.n_inputs()
            ),
        ));
    }
    Ok(())
}

struct PlantJob<'a, S: System> {
    model: &'a KoopmanModel,
    feedback: &'a Feedback,
    sys: &'a S,
    x0: &'a [f64],
    layout: Layout,
    dt: f64,
    process_std: Vec<f64>,
    measurement_std: Vec<f64>,
    seed: u64,
}

impl<S: System> BlockKernel for PlantJob<'_, S> {
    #[inline(always)]
    fn run<const L: usize, const FMA: bool>(&self, first: usize, out: &mut BlockOut) {
        let Layout { n, m, p, n_steps } = self.layout;
        let lanes = out.diverged.len();
        let width = self.model.buffer_width();
        let mut ws = Workspace::<L>::new(self.model);
        let mut x = vec![[0.0; L]; width];
        let mut measured = vec![[0.0; L]; width];
        let mut zu = vec![[0.0; L]; width];
        let mut process_rng: Vec<_> = (0..lanes)
            .map(|l| stream_rng(self.seed, first + l, Stream::ProcessNoise))
            .collect();
        let mut measure_rng: Vec<_> = (0..lanes)
            .map(|l| stream_rng(self.seed, first + l, Stream::MeasurementNoise))
            .collect();
        let (mut xs, mut us, mut next) = (vec![0.0; n], vec![0.0; m], vec![0.0; n]);
        self.layout.load_x0(self.x0, first, lanes, &mut x);
        let mut live = 0;
        for l in 0..lanes {
            live += usize::from(self.layout.record_state(out, l, 0, &x));
        }
        for k in 0..n_steps {
            if live == 0 {
                break;
            }
            measured[..n].copy_from_slice(&x[..n]);
            if !self.measurement_std.is_empty() {
                for (l, rng) in measure_rng.iter_mut().enumerate() {
                    for s in 0..n {
                        let w: f64 = StandardNormal.sample(rng);
                        measured[s][l] += self.measurement_std[s] * w;
                    }
                }
            }
            self.model.lift::<L, FMA>(&measured, &mut zu, &mut ws);
            let (z, u) = zu.split_at_mut(p);
            self.feedback.apply::<L, FMA>(z, u);
            self.layout.record_inputs(out, lanes, k, u);
            for l in (0..lanes).filter(|l| out.diverged[*l].is_none()) {
                for s in 0..n {
                    xs[s] = x[s][l];
                }
                for j in 0..m {
                    us[j] = u[j][l];
                }
                rk4_step(self.sys, &xs, &us, self.dt, &mut next);
                for s in 0..n {
                    x[s][l] = next[s];
                }
                if !self.process_std.is_empty() {
                    for s in 0..n {
                        let w: f64 = StandardNormal.sample(&mut process_rng[l]);
                        x[s][l] += self.process_std[s] * w;
                    }
                }
            }
            live = 0;
            for l in 0..lanes {
                live += usize::from(self.layout.record_state(out, l, k + 1, &x));
            }
        }
    }
}

/// Controls the true system `sys` with the feedback computed through `model`, from `x0`
/// `(batch, n_states)` for `n_steps` of length `opts.dt`.
///
/// # Errors
/// As [`rollout`], plus [`Error::Value`] if `sys` and `model` differ in size, for `dt <= 0` or
/// bad noise variances.
pub fn closed_loop_plant<S: System>(
    model: &KoopmanModel,
    feedback: &Feedback,
    sys: &S,
    x0: &[f64],
    x0_shape: &[usize],
    n_steps: usize,
    opts: &PlantOptions,
) -> Result<Rollout> {
    if sys.n_states() != model.n_states() || sys.n_inputs() != model.n_inputs() {
        return Err(Error::value(
            "system",
            format!(
                "{} has {} states and {} inputs, the model {} and {}",
                sys.name(),
                sys.n_states(),
                sys.n_inputs(),
                model.n_states(),
                model.n_inputs()
            ),
        ));
    }
    if sys.n_states() > 16 || sys.n_inputs() > 16 {
        return Err(Error::value(
            "system",
            "the closed loop supports up to 16 states and 16 inputs",
        ));
    }
    let batch = check_states("x0", model, x0, x0_shape)?;
    check_feedback(model, feedback)?;
    if !(opts.dt.is_finite() && opts.dt > 0.0) {
        return Err(Error::value(
            "dt",
            format!("must be finite and > 0, got {}", opts.dt),
        ));
    }
    let n = model.n_states();
    let process_std = noise_std("process_noise_var", &opts.process_noise_var, n)?;
    let measurement_std = noise_std("measurement_noise_var", &opts.measurement_noise_var, n)?;
    let layout = Layout {
        n,
        m: model.n_inputs(),
        p: model.n_lifted(),
        n_steps,
    };
    let job = PlantJob {
        model,
        feedback,
        sys,
        x0,
        layout,
        dt: opts.dt,
        process_std,
        measurement_std,
        seed: opts.seed,
    };
    run_batch(&job, batch, layout, false, true, opts.threads)
}
