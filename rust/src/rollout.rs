//! Batched rollouts of a [`KoopmanModel`] under given inputs: z ← K z + B u; with `correct`, z is
//! re-lifted from the predicted state every step (z ← K Φ(x̂) + B u, x̂ = P z), otherwise pure lifted
//! propagation; and [`lift`], Φ of a batch of states. The loop itself runs any
//! [`FeedbackLaw`]: here [`OpenLoop`] replays the given inputs; the closed loops are in
//! [`crate::control`], the block machinery in [`crate::batch`].

pub use crate::batch::Rollout;
use crate::batch::{run_batch, BlockKernel, BlockOut, Layout};
use crate::checks::{check_len, check_x0_u};
use crate::error::{check_finite, Result};
use crate::koopman::KoopmanModel;
use crate::law::{Block, FeedbackLaw, OpenLoop};

/// Options of [`rollout`] and [`closed_loop_model`](crate::closed_loop_model).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RolloutOptions {
    /// Re-lift from the predicted state every step (per-step correction).
    pub correct: bool,
    /// Also return the lifted states.
    pub return_lifted: bool,
    /// Number of threads (`None`: all cores).
    pub threads: Option<usize>,
}

/// The model driven by a feedback law (given inputs, for an open-loop rollout).
pub(crate) struct ModelJob<'a, F: FeedbackLaw> {
    pub(crate) model: &'a KoopmanModel,
    pub(crate) law: &'a F,
    pub(crate) x0: &'a [f64],
    pub(crate) layout: Layout,
    pub(crate) correct: bool,
}

impl<F: FeedbackLaw> BlockKernel for ModelJob<'_, F> {
    #[inline(always)]
    fn run<const L: usize, const FMA: bool>(&self, first: usize, out: &mut BlockOut) {
        let Layout { p, n_steps, .. } = self.layout;
        let block = Block {
            first,
            lanes: out.diverged.len(),
        };
        let lanes = block.lanes;
        let width = self.model.buffer_width();
        let mut ws = self.model.workspace::<L>();
        let mut x = vec![[0.0; L]; width];
        let mut zu = vec![[0.0; L]; width];
        let mut z_next = vec![[0.0; L]; width];
        let mut memory = self.law.memory(block);
        self.layout.load_x0(self.x0, first, lanes, &mut x);
        self.model.lift::<L, FMA>(&x, &mut zu, &mut ws);
        let mut live = 0;
        for l in 0..lanes {
            live += usize::from(self.layout.record_state(out, l, 0, &x));
        }
        self.layout.record_lifted(out, lanes, 0, &zu);
        for k in 0..n_steps {
            if live == 0 {
                break;
            }
            let (z, u) = zu.split_at_mut(p);
            self.law.apply::<L, FMA>(&mut memory, block, k, &x, z, u);
            self.layout.record_inputs(out, lanes, k, u);
            self.model.advance::<L, FMA>(&zu, &mut z_next);
            self.layout.record_lifted(out, lanes, k + 1, &z_next);
            self.model.project::<L, FMA>(&z_next, &mut x, &mut ws);
            live = 0;
            for l in 0..lanes {
                live += usize::from(self.layout.record_state(out, l, k + 1, &x));
            }
            if self.correct {
                self.model.lift::<L, FMA>(&x, &mut zu, &mut ws);
            } else {
                zu[..p].copy_from_slice(&z_next[..p]);
            }
        }
    }
}

/// Propagates `model` from `x0` `(batch, n_states)` under `u` `(batch, n_steps, n_inputs)`.
///
/// # Errors
/// [`Error::Shape`] for inconsistent shapes, [`Error::NonFinite`] for NaN/inf in `x0` or `u`,
/// [`Error::Value`] for `threads == Some(0)` or an output too large to allocate.
pub fn rollout(
    model: &KoopmanModel,
    x0: &[f64],
    x0_shape: &[usize],
    u: &[f64],
    u_shape: &[usize],
    opts: &RolloutOptions,
) -> Result<Rollout> {
    let (batch, n_steps) = check_x0_u(x0_shape, u_shape, model.n_states(), model.n_inputs())?;
    check_len("x0", x0, x0_shape)?;
    check_len("u", u, u_shape)?;
    check_finite("x0", x0, x0_shape)?;
    check_finite("u", u, u_shape)?;
    let layout = Layout {
        n: model.n_states(),
        m: model.n_inputs(),
        p: model.n_lifted(),
        n_steps,
    };
    let law = OpenLoop {
        inputs: u,
        n_steps,
        sizes: (layout.n, layout.p, layout.m),
    };
    let job = ModelJob {
        model,
        law: &law,
        x0,
        layout,
        correct: opts.correct,
    };
    run_batch(&job, batch, layout, opts.return_lifted, false, opts.threads)
}

/// Φ(x) `(batch, n_lifted)` of states `x` `(batch, n_states)`, batched like a rollout (a zero-step
/// rollout's lifted state, so it is the same bits as the lifting inside every rollout).
///
/// # Errors
/// As [`rollout`].
pub fn lift(
    model: &KoopmanModel,
    x: &[f64],
    x_shape: &[usize],
    threads: Option<usize>,
) -> Result<Vec<f64>> {
    let batch = x_shape.first().copied().unwrap_or(0);
    let opts = RolloutOptions {
        correct: true,
        return_lifted: true,
        threads,
    };
    Ok(rollout(model, x, x_shape, &[], &[batch, 0, model.n_inputs()], &opts)?.lifted)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::closed_loop_plant;
    use crate::integrate::{simulate, PlantOptions};
    use crate::koopman::Lifting;
    use crate::law::LinearFeedback;
    use crate::layers::{Activation, Dense, Mlp};
    use crate::scoring::{score, Scoring};
    use crate::systems::Pendulum;

    fn linear(k: &[f64], b: &[f64]) -> KoopmanModel {
        KoopmanModel::new(
            Lifting::Linear,
            k,
            &[2, 2],
            b,
            &[2, 1],
            &[0.0; 2],
            &[0.0; 2],
            &[1.0; 2],
        )
        .unwrap()
    }

    fn rldk() -> KoopmanModel {
        let w1: Vec<f64> = (0..16).map(|i| (f64::from(i) * 0.7).sin()).collect();
        let w2: Vec<f64> = (0..24).map(|i| (f64::from(i) * 0.3).cos() * 0.3).collect();
        let psi = Mlp::new(
            "encoder",
            vec![
                Dense::new("l0", &w1, &[8, 2], &[0.1; 8]).unwrap(),
                Dense::new("l1", &w2, &[3, 8], &[0.0; 3]).unwrap(),
            ],
            Activation::Tanh,
        )
        .unwrap();
        let p = 5;
        let k: Vec<f64> = (0..p * p)
            .map(|i| {
                if i % (p + 1) == 0 {
                    0.98
                } else {
                    0.01 * ((i as f64).sin())
                }
            })
            .collect();
        let b: Vec<f64> = (0..p).map(|i| 0.01 * (i as f64 + 1.0)).collect();
        KoopmanModel::new(
            Lifting::Rldk { psi: vec![psi] },
            &k,
            &[p, p],
            &b,
            &[p, 1],
            &[0.0; 2],
            &[0.0; 2],
            &[1.0; 2],
        )
        .unwrap()
    }

    fn inputs(batch: usize, steps: usize) -> (Vec<f64>, Vec<f64>) {
        let x0 = (0..batch * 2).map(|i| ((i as f64) * 0.37).sin()).collect();
        let u = (0..batch * steps)
            .map(|i| ((i as f64) * 0.11).cos())
            .collect();
        (x0, u)
    }

    #[test]
    fn a_linear_model_iterates_k_and_b() {
        let model = linear(&[0.9, 0.1, -0.2, 0.95], &[0.0, 0.5]);
        let (x0, u) = inputs(3, 20);
        for correct in [false, true] {
            let out = rollout(
                &model,
                &x0,
                &[3, 2],
                &u,
                &[3, 20, 1],
                &RolloutOptions {
                    correct,
                    ..Default::default()
                },
            )
            .unwrap();
            for t in 0..3 {
                let mut x = [x0[2 * t], x0[2 * t + 1]];
                for k in 0..20 {
                    let uk = u[t * 20 + k];
                    x = [
                        0.9 * x[0] + 0.1 * x[1],
                        -0.2 * x[0] + 0.95 * x[1] + 0.5 * uk,
                    ];
                    let got = &out.states[(t * 21 + k + 1) * 2..][..2];
                    assert!((got[0] - x[0]).abs() < 1e-14 && (got[1] - x[1]).abs() < 1e-14);
                }
            }
        }
    }

    #[test]
    fn results_do_not_depend_on_threads_or_blocks() {
        let model = rldk();
        let (x0, u) = inputs(70, 50);
        let run = |batch: usize, threads| {
            rollout(
                &model,
                &x0[..batch * 2],
                &[batch, 2],
                &u[..batch * 50],
                &[batch, 50, 1],
                &RolloutOptions {
                    correct: true,
                    return_lifted: true,
                    threads,
                },
            )
            .unwrap()
        };
        let (one, two, small) = (run(70, Some(1)), run(70, Some(2)), run(5, None));
        assert_eq!(one, two);
        assert_eq!(&small.states[..], &one.states[..small.states.len()]);
        assert_eq!(&small.lifted[..], &one.lifted[..small.lifted.len()]);
    }

    #[test]
    fn divergence_is_reported_per_trajectory() {
        let model = linear(&[1e200, 0.0, 0.0, 0.5], &[0.0, 1.0]);
        let mut x0 = vec![0.0; 80];
        x0[10] = 1.0; // trajectory 5 overflows at step 2
        let u = vec![0.0; 40 * 5];
        let out = rollout(
            &model,
            &x0,
            &[40, 2],
            &u,
            &[40, 5, 1],
            &RolloutOptions::default(),
        )
        .unwrap();
        assert_eq!(out.diverged_step[5], Some(2));
        assert!(out
            .diverged_step
            .iter()
            .enumerate()
            .all(|(i, d)| i == 5 || d.is_none()));
        assert!(out.states[5 * 12 + 4..6 * 12].iter().all(|v| v.is_nan()));
        assert!(out.states[..5 * 12].iter().all(|v| v.is_finite()));
    }

    #[test]
    fn zero_feedback_on_the_plant_is_the_plain_simulation() {
        let model = rldk();
        let sys = Pendulum::default();
        let feedback =
            LinearFeedback::new(&model, &[0.0; 5], &[1, 5], &[0.0; 2], &[0.0], None, None).unwrap();
        let (x0, _) = inputs(40, 0);
        let opts = PlantOptions {
            dt: 0.01,
            process_noise_var: vec![1e-4],
            measurement_noise_var: vec![],
            seed: 3,
            threads: None,
        };
        let looped = closed_loop_plant(&model, &feedback, &sys, &x0, &[40, 2], 100, &opts).unwrap();
        let plain = simulate(&sys, &x0, &[40, 2], &vec![0.0; 4000], &[40, 100, 1], &opts).unwrap();
        assert_eq!(looped.states, plain.states);
        assert!(looped.inputs.iter().all(|u| *u == 0.0));
    }

    #[test]
    fn scores_count_cost_and_settling() {
        let result = Rollout {
            states: vec![1.0, 0.0, 0.5, 0.0, 0.01, 0.0, 0.02, 0.0],
            lifted: vec![],
            inputs: vec![2.0, 1.0, 0.0],
            diverged_step: vec![None],
            batch: 1,
            n_steps: 3,
        };
        let scoring = Scoring {
            state_weight: vec![1.0, 0.0, 0.0, 1.0],
            input_weight: vec![1.0],
            x_ref: vec![0.0; 2],
            u_ref: vec![0.0],
            settle_tol: 0.05,
        };
        let s = score(&result, 2, 1, &scoring, None).unwrap();
        assert_eq!(s.settled_step, vec![Some(2)]);
        assert!((s.cost[0] - (1.0 + 0.25 + 0.0001 + 4.0 + 1.0)).abs() < 1e-15);
        let bad = Scoring {
            settle_tol: 0.0,
            ..scoring
        };
        assert!(score(&result, 2, 1, &bad, None)
            .unwrap_err()
            .to_string()
            .contains("settle_tol"));
    }

    #[test]
    fn bad_feedback_is_named() {
        let model = rldk();
        let err = LinearFeedback::new(&model, &[0.0; 4], &[1, 4], &[0.0; 2], &[0.0], None, None)
            .unwrap_err();
        assert!(err.to_string().starts_with("gain: expected shape"), "{err}");
        let err = LinearFeedback::new(
            &model,
            &[0.0; 5],
            &[1, 5],
            &[0.0; 2],
            &[0.0],
            Some(&[1.0]),
            Some(&[-1.0]),
        )
        .unwrap_err();
        assert!(err.to_string().contains("exceeds u_max"), "{err}");
        let err = LinearFeedback::new(
            &model,
            &[0.0; 5],
            &[1, 5],
            &[f64::NAN, 0.0],
            &[0.0],
            None,
            None,
        )
        .unwrap_err();
        assert!(err.to_string().starts_with("x_ref"), "{err}");
    }
}
