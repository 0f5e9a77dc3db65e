//! Scores of closed loops: the quadratic cost and the settling step of each trajectory.

use rayon::prelude::*;

use crate::batch::Rollout;
use crate::error::{check_shape, Error, Result};
use crate::parallel;

/// How [`score`] rates a closed loop.
#[derive(Debug, Clone, PartialEq)]
pub struct Scoring {
    /// State weight W `(n, n)`, C order.
    pub state_weight: Vec<f64>,
    /// Input weight R `(m, m)`, C order.
    pub input_weight: Vec<f64>,
    /// Reference state.
    pub x_ref: Vec<f64>,
    /// Reference input.
    pub u_ref: Vec<f64>,
    /// Settled means every |x_i − x_ref,i| < `settle_tol` from then to the end.
    pub settle_tol: f64,
}

/// Per-trajectory scores of a closed loop.
#[derive(Debug, Clone, PartialEq)]
pub struct Scores {
    /// Σ_k [(x_k − x_ref)ᵀ W (x_k − x_ref) + (u_k − u_ref)ᵀ R (u_k − u_ref)] over the applied
    /// inputs (not multiplied by Δt); +inf for a diverged trajectory.
    pub cost: Vec<f64>,
    /// First step from which the state stays within tolerance to the end; `None` if it ends
    /// outside (or diverged).
    pub settled_step: Vec<Option<usize>>,
}

/// Cost and settling step of each trajectory of a closed-loop result with `n` states, `m` inputs.
///
/// # Errors
/// [`Error::Value`] / [`Error::Shape`] naming the scoring field whose size or value is wrong.
pub fn score(
    result: &Rollout,
    n: usize,
    m: usize,
    scoring: &Scoring,
    threads: Option<usize>,
) -> Result<Scores> {
    check_shape(
        "state_weight",
        &[scoring.state_weight.len()],
        &[Some(n * n)],
        &["n_states * n_states"],
    )?;
    check_shape(
        "input_weight",
        &[scoring.input_weight.len()],
        &[Some(m * m)],
        &["n_inputs * n_inputs"],
    )?;
    check_shape("x_ref", &[scoring.x_ref.len()], &[Some(n)], &["n_states"])?;
    check_shape("u_ref", &[scoring.u_ref.len()], &[Some(m)], &["n_inputs"])?;
    if !(scoring.settle_tol > 0.0) {
        return Err(Error::value(
            "settle_tol",
            format!("must be > 0, got {}", scoring.settle_tol),
        ));
    }
    let steps = result.n_steps;
    if result.inputs.len() != result.batch * steps * m
        || result.states.len() != result.batch * (steps + 1) * n
    {
        return Err(Error::value(
            "result",
            "is not a closed-loop result of this size",
        ));
    }
    let quadratic = |w: &[f64], e: &[f64]| -> f64 {
        let k = e.len();
        (0..k)
            .map(|i| e[i] * (0..k).map(|j| w[i * k + j] * e[j]).sum::<f64>())
            .sum()
    };
    let one = |b: usize| -> (f64, Option<usize>) {
        if result.diverged_step[b].is_some() {
            return (f64::INFINITY, None);
        }
        let xs = &result.states[b * (steps + 1) * n..(b + 1) * (steps + 1) * n];
        let us = &result.inputs[b * steps * m..(b + 1) * steps * m];
        let (mut ex, mut eu) = (vec![0.0; n], vec![0.0; m]);
        let mut cost = 0.0;
        let mut settled = Some(0);
        for k in 0..=steps {
            for s in 0..n {
                ex[s] = xs[k * n + s] - scoring.x_ref[s];
            }
            if ex.iter().any(|e| !(e.abs() < scoring.settle_tol)) {
                settled = (k < steps).then_some(k + 1);
            }
            if k < steps {
                for j in 0..m {
                    eu[j] = us[k * m + j] - scoring.u_ref[j];
                }
                cost +=
                    quadratic(&scoring.state_weight, &ex) + quadratic(&scoring.input_weight, &eu);
            }
        }
        (cost, settled)
    };
    let scored: Vec<(f64, Option<usize>)> = parallel::run(threads, || {
        (0..result.batch).into_par_iter().map(one).collect()
    })?;
    let (cost, settled_step) = scored.into_iter().unzip();
    Ok(Scores { cost, settled_step })
}
