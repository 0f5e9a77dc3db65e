//! The closed loops of a [`FeedbackLaw`]: on the model itself ([`closed_loop_model`]: the rollout
//! with the law's inputs) and on the true plant ([`closed_loop_plant`]: the law applied to the
//! (optionally noisy) measured state and its lifting, the nonlinear system integrated with RK4 and
//! a zero-order hold).

use rand_distr::{Distribution, StandardNormal};

use crate::arguments::noise_std;
use crate::batch::{check_states, run_batch, BlockKernel, BlockOut, Layout, Rollout};
use crate::error::{Error, Result};
use crate::integrate::{rk4_step, PlantOptions};
use crate::koopman::KoopmanModel;
use crate::law::{record_failures, FeedbackLaw};
use crate::parallel::{stream_rng, Stream};
use crate::rollout::{ModelJob, RolloutOptions};
use crate::systems::System;

/// Runs `law` in a loop on the model itself for `n_steps` from `x0` `(batch, n_states)`.
///
/// # Errors
/// As [`rollout`](crate::rollout()); `law` must have been built for this model.
pub fn closed_loop_model<F: FeedbackLaw>(
    model: &KoopmanModel,
    law: &F,
    x0: &[f64],
    x0_shape: &[usize],
    n_steps: usize,
    opts: &RolloutOptions,
) -> Result<Rollout> {
    let batch = check_states("x0", model, x0, x0_shape)?;
    law.check(model)?;
    let layout = Layout {
        n: model.n_states(),
        m: model.n_inputs(),
        p: model.n_lifted(),
        n_steps,
    };
    let job = ModelJob {
        model,
        law,
        x0,
        layout,
        correct: opts.correct,
    };
    run_batch(&job, batch, layout, opts.return_lifted, true, opts.threads)
}

struct PlantJob<'a, S: System, F: FeedbackLaw> {
    model: &'a KoopmanModel,
    law: &'a F,
    sys: &'a S,
    x0: &'a [f64],
    layout: Layout,
    dt: f64,
    process_std: Vec<f64>,
    measurement_std: Vec<f64>,
    seed: u64,
}

impl<S: System, F: FeedbackLaw> BlockKernel for PlantJob<'_, S, F> {
    #[inline(always)]
    fn run<const L: usize, const FMA: bool>(&self, first: usize, out: &mut BlockOut) {
        let Layout { n, m, p, n_steps } = self.layout;
        let block = out.block(first);
        let lanes = block.lanes;
        let width = self.model.buffer_width();
        let mut ws = self.model.workspace::<L>();
        let mut memory = self.law.memory(block);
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
            self.law
                .apply::<L, FMA>(&mut memory, block, k, &measured, z, u);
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
        record_failures(self.law, &memory, out);
    }
}

/// Controls the true system `sys` with `law` through `model`, from `x0`
/// `(batch, n_states)` for `n_steps` of length `opts.dt`.
///
/// # Errors
/// As [`rollout`](crate::rollout()), plus [`Error::Value`] if `sys` and `model` differ in size, for `dt <= 0` or
/// bad noise variances.
pub fn closed_loop_plant<S: System, F: FeedbackLaw>(
    model: &KoopmanModel,
    law: &F,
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
    law.check(model)?;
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
        law,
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
