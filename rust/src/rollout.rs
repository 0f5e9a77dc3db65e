//! Batched rollouts of a [`KoopmanModel`], open loop or under state feedback, and closed loops on
//! the true plant.
//!
//! - [`rollout`]: z ← K z + B u with the given inputs; with `correct`, z is re-lifted from the
//!   predicted state every step (z ← K Φ(x̂) + B u, x̂ = P z), otherwise pure lifted propagation.
//! - [`closed_loop_model`]: the same propagation with u = u_ref − G (z − Φ(x_ref)), saturated.
//! - [`closed_loop_plant`]: the feedback computed from Φ of the (optionally noisy) measured state and
//!   applied to the true nonlinear system, integrated with RK4 and a zero-order hold.
//!
//! Trajectories run in blocks of [`LANES`] (batches of at least `LANES`) or one by one (smaller
//! batches); both sum in the same order, so results are bit-identical for any thread count and block
//! layout. On x86-64 with AVX2/AVX-512 and FMA the kernels use fused multiply-adds (one rounding
//! fewer per term than the portable path, so results can differ from it in the last bits).

use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;

use crate::error::{check_finite, check_shape, Error, Result};
use crate::fastmath::LANES;
use crate::integrate::{
    check_len, check_memory, check_x0_u, noise_std, output_len, rk4_step, PlantOptions,
};
use crate::koopman::{dense, Activation, Dense, KoopmanModel, Workspace};
use crate::parallel::{self, stream_rng, Stream};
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
    fn apply<const L: usize, const FMA: bool>(&self, z: &[[f64; L]], u: &mut [[f64; L]]) {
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

/// Options of [`rollout`] and [`closed_loop_model`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RolloutOptions {
    /// Re-lift from the predicted state every step (per-step correction).
    pub correct: bool,
    /// Also return the lifted states.
    pub return_lifted: bool,
    /// Number of threads (`None`: all cores).
    pub threads: Option<usize>,
}

/// Output of the rollout and closed-loop functions (all C order, batch-major).
#[derive(Debug, Clone, PartialEq)]
pub struct Rollout {
    /// States `(batch, n_steps + 1, n_states)`; NaN from a trajectory's divergence on.
    pub states: Vec<f64>,
    /// Lifted states `(batch, n_steps + 1, n_lifted)` if requested (before any re-lift), else empty.
    pub lifted: Vec<f64>,
    /// Applied inputs `(batch, n_steps, n_inputs)` for closed loops, else empty.
    pub inputs: Vec<f64>,
    /// Per trajectory, the first step whose state was non-finite, if any.
    pub diverged_step: Vec<Option<usize>>,
    /// Number of trajectories.
    pub batch: usize,
    /// Number of steps.
    pub n_steps: usize,
}

enum InputSource<'a> {
    OpenLoop(&'a [f64]),
    Feedback(&'a Feedback),
}

/// The output chunks of one block of trajectories.
struct BlockOut<'a> {
    states: &'a mut [f64],
    lifted: &'a mut [f64],
    inputs: &'a mut [f64],
    diverged: &'a mut [Option<usize>],
}

/// Sizes shared by every block of one call.
#[derive(Clone, Copy)]
struct Layout {
    n: usize,
    m: usize,
    p: usize,
    n_steps: usize,
}

impl Layout {
    /// Records state `k` of lane `l` unless the lane has diverged; marks it diverged (its rows stay
    /// NaN) when the state is non-finite. Returns whether the lane is still live.
    #[inline(always)]
    fn record_state<const L: usize>(
        &self,
        out: &mut BlockOut,
        l: usize,
        k: usize,
        x: &[[f64; L]],
    ) -> bool {
        if out.diverged[l].is_some() {
            return false;
        }
        if (0..self.n).any(|s| !x[s][l].is_finite()) {
            out.diverged[l] = Some(k);
            return false;
        }
        let row = &mut out.states[(l * (self.n_steps + 1) + k) * self.n..][..self.n];
        for (s, r) in row.iter_mut().enumerate() {
            *r = x[s][l];
        }
        true
    }

    #[inline(always)]
    fn record_lifted<const L: usize>(
        &self,
        out: &mut BlockOut,
        lanes: usize,
        k: usize,
        z: &[[f64; L]],
    ) {
        if out.lifted.is_empty() {
            return;
        }
        for l in (0..lanes).filter(|l| out.diverged[*l].is_none()) {
            let row = &mut out.lifted[(l * (self.n_steps + 1) + k) * self.p..][..self.p];
            for (i, r) in row.iter_mut().enumerate() {
                *r = z[i][l];
            }
        }
    }

    #[inline(always)]
    fn record_inputs<const L: usize>(
        &self,
        out: &mut BlockOut,
        lanes: usize,
        k: usize,
        u: &[[f64; L]],
    ) {
        if out.inputs.is_empty() {
            return;
        }
        for l in (0..lanes).filter(|l| out.diverged[*l].is_none()) {
            let row = &mut out.inputs[(l * self.n_steps + k) * self.m..][..self.m];
            for (j, r) in row.iter_mut().enumerate() {
                *r = u[j][l];
            }
        }
    }

    /// Lane-wise initial states of the block starting at trajectory `first`; padding lanes repeat
    /// the block's first trajectory (finite, never written out).
    fn load_x0<const L: usize>(&self, x0: &[f64], first: usize, lanes: usize, x: &mut [[f64; L]]) {
        for l in 0..L {
            let t = first + if l < lanes { l } else { 0 };
            for s in 0..self.n {
                x[s][l] = x0[t * self.n + s];
            }
        }
    }
}

trait BlockKernel: Sync {
    fn run<const L: usize, const FMA: bool>(&self, first: usize, out: &mut BlockOut);
}

struct ModelJob<'a> {
    model: &'a KoopmanModel,
    inputs: InputSource<'a>,
    x0: &'a [f64],
    layout: Layout,
    correct: bool,
}

impl BlockKernel for ModelJob<'_> {
    #[inline(always)]
    fn run<const L: usize, const FMA: bool>(&self, first: usize, out: &mut BlockOut) {
        let Layout { m, p, n_steps, .. } = self.layout;
        let lanes = out.diverged.len();
        let width = self.model.buffer_width();
        let mut ws = Workspace::<L>::new(self.model);
        let mut x = vec![[0.0; L]; width];
        let mut zu = vec![[0.0; L]; width];
        let mut z_next = vec![[0.0; L]; width];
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
            match self.inputs {
                InputSource::OpenLoop(inputs) => {
                    for l in 0..L {
                        let t = first + if l < lanes { l } else { 0 };
                        for j in 0..m {
                            u[j][l] = inputs[(t * n_steps + k) * m + j];
                        }
                    }
                }
                InputSource::Feedback(fb) => {
                    fb.apply::<L, FMA>(z, u);
                    self.layout.record_inputs(out, lanes, k, u);
                }
            }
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

fn run_block<J: BlockKernel, const L: usize>(job: &J, first: usize, out: &mut BlockOut) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX-512F and FMA, checked just above.
            return unsafe { run_block_avx512::<J, L>(job, first, out) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX2 and FMA, checked just above.
            return unsafe { run_block_avx2::<J, L>(job, first, out) };
        }
    }
    job.run::<L, false>(first, out);
}

/// The kernel compiled for a wider instruction set with FMA; called only after a CPU-feature check.
macro_rules! block_with_feature {
    ($name:ident, $feature:literal) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $feature)]
        fn $name<J: BlockKernel, const L: usize>(job: &J, first: usize, out: &mut BlockOut) {
            job.run::<L, true>(first, out)
        }
    };
}
block_with_feature!(run_block_avx512, "avx512f,fma");
block_with_feature!(run_block_avx2, "avx2,fma");

/// `count` chunks of `size` values (all empty if `data` is).
fn chunks(data: &mut [f64], size: usize, count: usize) -> Vec<&mut [f64]> {
    if data.is_empty() {
        (0..count).map(|_| <&mut [f64]>::default()).collect()
    } else {
        data.chunks_mut(size).collect()
    }
}

/// Allocates the outputs (NaN-filled, so diverged rows need no extra pass) and runs `job` over
/// blocks in parallel.
fn run_batch<J: BlockKernel>(
    job: &J,
    batch: usize,
    layout: Layout,
    lifted: bool,
    inputs: bool,
    threads: Option<usize>,
) -> Result<Rollout> {
    let Layout { n, m, p, n_steps } = layout;
    let steps = n_steps as u128;
    let per_traj = (steps + 1) * n as u128
        + if lifted { (steps + 1) * p as u128 } else { 0 }
        + if inputs { steps * m as u128 } else { 0 };
    let what = format!(
        "{batch} trajectories × {} steps of {n} states{}{}",
        n_steps + 1,
        if lifted {
            format!(", {p} lifted")
        } else {
            String::new()
        },
        if inputs {
            format!(", {m} inputs")
        } else {
            String::new()
        },
    );
    check_memory(batch as u128 * per_traj, &what)?;
    let alloc = |wanted: bool, dims: &[usize]| -> Result<Vec<f64>> {
        Ok(if wanted {
            vec![f64::NAN; output_len(dims)?]
        } else {
            vec![]
        })
    };
    let mut states = alloc(true, &[batch, n_steps + 1, n])?;
    let mut lifted_out = alloc(lifted, &[batch, n_steps + 1, p])?;
    let mut inputs_out = alloc(inputs, &[batch, n_steps, m])?;
    let mut diverged_step = vec![None; batch];
    let lanes = if batch >= LANES { LANES } else { 1 };
    let n_blocks = batch.div_ceil(lanes);
    let per = |w: usize| lanes * w;
    let blocks: Vec<BlockOut> = chunks(&mut states, per((n_steps + 1) * n), n_blocks)
        .into_iter()
        .zip(chunks(&mut lifted_out, per((n_steps + 1) * p), n_blocks))
        .zip(chunks(&mut inputs_out, per(n_steps * m), n_blocks))
        .zip(diverged_step.chunks_mut(lanes))
        .map(|(((states, lifted), inputs), diverged)| BlockOut {
            states,
            lifted,
            inputs,
            diverged,
        })
        .collect();
    parallel::run(threads, || {
        blocks.into_par_iter().enumerate().for_each(|(b, mut out)| {
            if lanes == LANES {
                run_block::<J, LANES>(job, b * lanes, &mut out);
            } else {
                run_block::<J, 1>(job, b * lanes, &mut out);
            }
        });
    })?;
    Ok(Rollout {
        states,
        lifted: lifted_out,
        inputs: inputs_out,
        diverged_step,
        batch,
        n_steps,
    })
}

/// Checks a batch of states `(batch, n_states)` named `what`; returns the batch size.
fn check_states(
    what: &'static str,
    model: &KoopmanModel,
    x: &[f64],
    x_shape: &[usize],
) -> Result<usize> {
    check_shape(
        what,
        x_shape,
        &[None, Some(model.n_states())],
        &["batch", "n_states"],
    )?;
    check_len(what, x, x_shape)?;
    check_finite(what, x, x_shape)?;
    Ok(x_shape[0])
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
    let job = ModelJob {
        model,
        inputs: InputSource::OpenLoop(u),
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::integrate::simulate;
    use crate::koopman::{Lifting, Mlp};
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
            Feedback::new(&model, &[0.0; 5], &[1, 5], &[0.0; 2], &[0.0], None, None).unwrap();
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
        let err =
            Feedback::new(&model, &[0.0; 4], &[1, 4], &[0.0; 2], &[0.0], None, None).unwrap_err();
        assert!(err.to_string().starts_with("gain: expected shape"), "{err}");
        let err = Feedback::new(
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
        let err = Feedback::new(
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
