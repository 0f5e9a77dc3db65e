//! Feedback laws: what turns the measured state of a block of trajectories into their inputs, one
//! step at a time. [`FeedbackLaw`] is the interface every loop runs ([`crate::closed_loop_model`],
//! [`crate::closed_loop_plant`], [`law_inputs`]); [`LinearFeedback`] is the LQR law and
//! [`OpenLoop`] replays given inputs (what a rollout runs). How a finished run is rated is
//! separate: [`crate::scoring`].

use rayon::prelude::*;

use crate::arguments::check_len;
pub use crate::batch::Block;
use crate::batch::{check_states, BlockOut};
use crate::error::{check_finite, check_shape, Error, Result};
use crate::koopman::KoopmanModel;
use crate::layers::{dense, Activation, Dense};
use crate::parallel;
use crate::simd::simd_dispatch;

/// Why a law's solve at one step did not reach its optimum.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SolverFailure {
    /// The QP solver stopped at its iteration limit.
    IterationLimit,
    /// The QP's constraints admit no point (hard input and rate bounds that contradict each other,
    /// e.g. after an applied input outside the input bounds).
    Infeasible,
    /// The time-varying QP's Hessian could not be factorised (not positive definite, not finite).
    Factorisation,
    /// The prediction or the solution was not finite (a measured state off the model's data, a
    /// nominal plan that diverged).
    NonFinite,
}

/// Counts of the steps whose solve failed, by why ([`SolverFailure`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SolverFailures {
    /// Steps that stopped at the QP's iteration limit.
    pub iteration_limit: u64,
    /// Steps whose QP was infeasible.
    pub infeasible: u64,
    /// Steps whose QP's Hessian could not be factorised.
    pub factorisation: u64,
    /// Steps with a non-finite prediction or solution.
    pub non_finite: u64,
}

impl SolverFailures {
    /// Counts `failure` once.
    pub fn count(&mut self, failure: SolverFailure) {
        match failure {
            SolverFailure::IterationLimit => self.iteration_limit += 1,
            SolverFailure::Infeasible => self.infeasible += 1,
            SolverFailure::Factorisation => self.factorisation += 1,
            SolverFailure::NonFinite => self.non_finite += 1,
        }
    }

    /// All failed steps.
    pub fn total(&self) -> u64 {
        self.iteration_limit + self.infeasible + self.factorisation + self.non_finite
    }
}

/// A feedback law on `L` trajectories stored lane-wise (`v[i][l]`: entry `i` of lane `l`).
pub trait FeedbackLaw: Sync {
    /// What the law keeps from one step to the next for one block (warm starts, the last input);
    /// `()` for a static law.
    type Memory: Send;

    /// Sizes this law was built for: (states, lifted states, inputs).
    fn sizes(&self) -> (usize, usize, usize);

    /// Fresh memory for `block` before its first step.
    fn memory(&self, block: Block) -> Self::Memory;

    /// u[..m] at step `step` from the measured state x[..n] and its lifting z[..p] = Φ(x) (in a
    /// loop on the model without correction, z is the propagated lifted state).
    fn apply<const L: usize, const FMA: bool>(
        &self,
        memory: &mut Self::Memory,
        block: Block,
        step: usize,
        x: &[[f64; L]],
        z: &[[f64; L]],
        u: &mut [[f64; L]],
    );

    /// Tells lane `lane` of `memory` that the input actually applied after its last step was
    /// `u[..m]` (a plant that saturated, an operator's override): a law that remembers its last
    /// input (rate bounds) takes this one instead. A static law ignores it.
    fn applied(&self, _memory: &mut Self::Memory, _lane: usize, _u: &[f64]) {}

    /// The steps of lane `lane` so far whose solve failed; none for a law that solves nothing.
    fn failures(&self, _memory: &Self::Memory, _lane: usize) -> SolverFailures {
        SolverFailures::default()
    }

    /// [`Error::Value`] naming `law` if it was built for a model of other sizes.
    fn check(&self, model: &KoopmanModel) -> Result<()> {
        let (n, p, m) = self.sizes();
        if (n, p, m) != (model.n_states(), model.n_lifted(), model.n_inputs()) {
            return Err(Error::value(
                "law",
                format!(
                    "built for {n} states, {p} lifted states and {m} inputs, the model has {}, {} and {}",
                    model.n_states(),
                    model.n_lifted(),
                    model.n_inputs()
                ),
            ));
        }
        Ok(())
    }
}

/// Writes each real lane's count of failed solves into `out` at the end of a block's run.
pub(crate) fn record_failures<F: FeedbackLaw>(law: &F, memory: &F::Memory, out: &mut BlockOut) {
    for (l, count) in out.solver_failures.iter_mut().enumerate() {
        *count = law.failures(memory, l).total();
    }
}

/// Clamps each input to its bounds; NaN passes through (both comparisons are false).
#[inline(always)]
pub(crate) fn saturate<const L: usize>(u: &mut [[f64; L]], u_min: &[f64], u_max: &[f64]) {
    for (j, uj) in u[..u_min.len()].iter_mut().enumerate() {
        let (lo, hi) = (u_min[j], u_max[j]);
        for v in uj.iter_mut() {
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

/// Per-input bounds `(u_min, u_max)` checked for size `m`, NaN and order (`None`: unbounded).
///
/// # Errors
/// [`Error::Shape`] / [`Error::Value`] naming `u_min` or `u_max`.
pub fn input_bounds(
    m: usize,
    u_min: Option<&[f64]>,
    u_max: Option<&[f64]>,
) -> Result<(Vec<f64>, Vec<f64>)> {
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
    Ok((u_min, u_max))
}

/// State feedback u = clamp(u_ref − G (z − z_ref), u_min, u_max) with z_ref = Φ(x_ref): the LQR law.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearFeedback {
    /// Weight −G and bias u_ref + G z_ref, so the feedback is one dense layer.
    law: Dense,
    n_states: usize,
    u_min: Vec<f64>,
    u_max: Vec<f64>,
}

impl LinearFeedback {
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
        let (u_min, u_max) = input_bounds(m, u_min, u_max)?;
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
            n_states: model.n_states(),
            u_min,
            u_max,
        })
    }
}

impl LinearFeedback {
    /// The law as one dense layer: weight −G `(m, p)` and bias u_ref + G z_ref.
    pub(crate) fn layer(&self) -> &Dense {
        &self.law
    }

    /// The input bounds (±inf where none).
    pub(crate) fn bounds(&self) -> (&[f64], &[f64]) {
        (&self.u_min, &self.u_max)
    }
}

impl FeedbackLaw for LinearFeedback {
    type Memory = ();

    fn sizes(&self) -> (usize, usize, usize) {
        (self.n_states, self.law.n_in(), self.law.n_out())
    }

    fn memory(&self, _block: Block) {}

    #[inline(always)]
    fn apply<const L: usize, const FMA: bool>(
        &self,
        _memory: &mut (),
        _block: Block,
        _step: usize,
        _x: &[[f64; L]],
        z: &[[f64; L]],
        u: &mut [[f64; L]],
    ) {
        dense::<L, FMA>(&self.law, Activation::Identity, z, u);
        saturate(u, &self.u_min, &self.u_max);
    }
}

/// Given inputs `(batch, n_steps, n_inputs)` replayed step by step: an open-loop rollout.
#[derive(Debug, Clone, Copy)]
pub struct OpenLoop<'a> {
    /// The inputs, C order.
    pub inputs: &'a [f64],
    /// Steps per trajectory.
    pub n_steps: usize,
    /// Sizes of the model they drive: (states, lifted states, inputs).
    pub sizes: (usize, usize, usize),
}

impl FeedbackLaw for OpenLoop<'_> {
    type Memory = ();

    fn sizes(&self) -> (usize, usize, usize) {
        self.sizes
    }

    fn memory(&self, _block: Block) {}

    #[inline(always)]
    fn apply<const L: usize, const FMA: bool>(
        &self,
        _memory: &mut (),
        block: Block,
        step: usize,
        _x: &[[f64; L]],
        _z: &[[f64; L]],
        u: &mut [[f64; L]],
    ) {
        let m = self.sizes.2;
        for l in 0..L {
            let t = block.trajectory(l);
            for j in 0..m {
                u[j][l] = self.inputs[(t * self.n_steps + step) * m + j];
            }
        }
    }
}

/// The inputs u `(batch, n_inputs)` that `law` gives at states x `(batch, n_states)` through
/// `model`, each as the first step of a run of its own (fresh memory): what a controller applies
/// at one measured state, or at each state of a batch. A result does not depend on the batch or
/// the thread count.
///
/// # Errors
/// [`Error::Shape`] / [`Error::NonFinite`] naming `x`, [`Error::Value`] if `law` was built for
/// another model or for `threads == Some(0)`.
pub fn law_inputs<F: FeedbackLaw>(
    law: &F,
    model: &KoopmanModel,
    x: &[f64],
    x_shape: &[usize],
    threads: Option<usize>,
) -> Result<Vec<f64>> {
    let batch = check_states("x", model, x, x_shape)?;
    let all: Vec<usize> = (0..batch).collect();
    LawRun::new(law, batch).inputs(law, model, x, x_shape, &all, 0, threads)
}

/// A law stepped from outside, one step at a time, for a loop whose plant runs elsewhere (a plant
/// in Python): each of the run's trajectories keeps its own memory between calls, as in the loops
/// here, so a law with memory (an MPC's warm start, its last input, the reference's time) sees
/// the same run it would see in [`crate::closed_loop_plant`].
#[derive(Debug)]
pub struct LawRun<F: FeedbackLaw> {
    memory: Vec<F::Memory>,
}

impl<F: FeedbackLaw> LawRun<F> {
    /// A run of `batch` trajectories, each before its first step.
    pub fn new(law: &F, batch: usize) -> Self {
        Self {
            memory: (0..batch)
                .map(|t| law.memory(Block { first: t, lanes: 1 }))
                .collect(),
        }
    }

    /// Number of trajectories.
    pub fn len(&self) -> usize {
        self.memory.len()
    }

    /// Whether the run has no trajectory.
    pub fn is_empty(&self) -> bool {
        self.memory.is_empty()
    }

    /// Tells trajectory `trajectory` that the input applied after its last step was `u`
    /// ([`FeedbackLaw::applied`]).
    ///
    /// # Errors
    /// [`Error::Value`] naming `trajectory` outside the run, `u` of another size than the law's
    /// inputs or not finite.
    pub fn applied(&mut self, law: &F, trajectory: usize, u: &[f64]) -> Result<()> {
        let m = law.sizes().2;
        if trajectory >= self.memory.len() {
            return Err(Error::value(
                "trajectory",
                format!("{trajectory} is outside the run of {}", self.memory.len()),
            ));
        }
        check_shape("u", &[u.len()], &[Some(m)], &["n_inputs"])?;
        check_finite("u", u, &[m])?;
        law.applied(&mut self.memory[trajectory], 0, u);
        Ok(())
    }

    /// Per trajectory, its failed solves so far ([`FeedbackLaw::failures`]).
    pub fn failures(&self, law: &F) -> Vec<SolverFailures> {
        self.memory.iter().map(|m| law.failures(m, 0)).collect()
    }

    /// The failed solves so far, over every trajectory.
    pub fn failed(&self, law: &F) -> u64 {
        self.memory.iter().map(|m| law.failures(m, 0).total()).sum()
    }

    /// u `(len, n_inputs)` at step `step` for the run's trajectories `trajectories` at their
    /// measured states x `(len, n_states)`.
    ///
    /// # Errors
    /// As [`law_inputs`], and [`Error::Value`] naming `trajectories` for an index outside the run
    /// or one given twice.
    #[allow(clippy::too_many_arguments)]
    pub fn inputs(
        &mut self,
        law: &F,
        model: &KoopmanModel,
        x: &[f64],
        x_shape: &[usize],
        trajectories: &[usize],
        step: usize,
        threads: Option<usize>,
    ) -> Result<Vec<f64>> {
        let batch = check_states("x", model, x, x_shape)?;
        law.check(model)?;
        if trajectories.len() != batch {
            return Err(Error::value(
                "trajectories",
                format!(
                    "expected one index per state ({batch}), got {}",
                    trajectories.len()
                ),
            ));
        }
        let mut seen = vec![false; self.memory.len()];
        for &t in trajectories {
            if t >= seen.len() || std::mem::replace(&mut seen[t], true) {
                return Err(Error::value(
                    "trajectories",
                    format!("{t} is outside the run of {} or given twice", seen.len()),
                ));
            }
        }
        let (n, m) = (model.n_states(), model.n_inputs());
        // The memories of the trajectories asked for, in the order asked (each taken once).
        let mut slots: Vec<Option<&mut F::Memory>> = self.memory.iter_mut().map(Some).collect();
        let mut picked: Vec<(usize, &mut F::Memory)> = trajectories
            .iter()
            .map(|&t| (t, slots[t].take().expect("indices checked unique")))
            .collect();
        let mut u = vec![0.0; batch * m];
        let one = |t: usize, memory: &mut F::Memory, u_row: &mut [f64], x_row: &[f64]| {
            law_step(law, model, memory, t, step, x_row, u_row);
        };
        if batch == 1 {
            // One state (a session's usual call): no hand-off to a thread pool.
            if threads == Some(0) {
                return Err(Error::value(
                    "threads",
                    "must be >= 1 (or None for all cores)",
                ));
            }
            let (t, memory) = &mut picked[0];
            one(*t, memory, &mut u, x);
        } else {
            parallel::run(threads, || {
                picked
                    .par_iter_mut()
                    .zip(u.par_chunks_mut(m))
                    .zip(x.par_chunks(n))
                    .for_each(|(((t, memory), u_row), x_row)| one(*t, memory, u_row, x_row));
            })?;
        }
        Ok(u)
    }
}

/// One trajectory's step of `law` in the build `WIDE` asks for: u_row at x_row.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn law_step_kernel<F: FeedbackLaw, const WIDE: bool>(
    law: &F,
    model: &KoopmanModel,
    memory: &mut F::Memory,
    trajectory: usize,
    step: usize,
    x_row: &[f64],
    u_row: &mut [f64],
) {
    let mut ws = model.workspace::<1>();
    let mut z = vec![[0.0; 1]; model.buffer_width()];
    let mut u = vec![[0.0; 1]; model.buffer_width()];
    let x: Vec<[f64; 1]> = x_row.iter().map(|v| [*v]).collect();
    model.lift::<1, WIDE>(&x, &mut z, &mut ws);
    let block = Block {
        first: trajectory,
        lanes: 1,
    };
    law.apply::<1, WIDE>(memory, block, step, &x, &z, &mut u);
    for (o, v) in u_row.iter_mut().zip(&u) {
        *o = v[0];
    }
}

// The loops' one-trajectory blocks run in the same build, so a step here gives their bits.
simd_dispatch!(law_step, [F: FeedbackLaw], [F], (law: &F, model: &KoopmanModel, memory: &mut F::Memory, trajectory: usize, step: usize, x_row: &[f64], u_row: &mut [f64]), law_step_kernel);
