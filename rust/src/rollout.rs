//! Batched rollouts of a [`KoopmanModel`] under given inputs: z ← K z + B u; with `correct`, z is
//! re-lifted from the predicted state every step (z ← K Φ(x̂) + B u, x̂ = P z), otherwise pure lifted
//! propagation; and [`lift`], Φ of a batch of states. The loop itself runs any
//! [`FeedbackLaw`]: here [`OpenLoop`] replays the given inputs; the closed loops are in
//! [`crate::loops`], the block machinery in [`crate::batch`].

pub use crate::batch::Rollout;
use rayon::prelude::*;

use crate::arguments::{check_len, check_memory, check_x0_u, output_len};
use crate::batch::{check_states, run_batch, BlockKernel, BlockOut, Layout};
use crate::error::{check_finite, Result};
use crate::fastmath::LANES;
use crate::koopman::KoopmanModel;
use crate::law::{record_failures, FeedbackLaw, OpenLoop};
use crate::parallel;
use crate::simd::simd_dispatch;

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
        let block = out.block(first);
        let lanes = block.lanes;
        let width = self.model.buffer_width();
        let mut ws = self.model.workspace::<L>();
        let mut x = vec![[0.0; L]; width];
        let mut zu = vec![[0.0; L]; width];
        let mut z_next = vec![[0.0; L]; width];
        let mut memory = self.law.memory(block);
        // A corrected rollout re-lifts from the predicted state, so where the state is z[..n] and no
        // lifted state is recorded, K's other rows are never read: advancing n rows of p is the
        // same prediction (same bits) for a fraction of the multiply.
        let advanced_rows = if self.correct && out.lifted.is_empty() && self.model.reads_state() {
            self.layout.n
        } else {
            p
        };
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
            self.model
                .advance::<L, FMA>(&zu, &mut z_next, advanced_rows);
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
        record_failures(self.law, &memory, out);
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

/// Φ(x) `(batch, n_lifted)` of states `x` `(batch, n_states)`, in the rollouts' blocks (`LANES`
/// states at a time for batches of at least `LANES`, else one by one) through the same
/// [`KoopmanModel::lift`], so it is the same bits as the lifting inside every rollout. Its own loop
/// rather than a zero-step rollout, which would also NaN-fill the output and record the states.
///
/// # Errors
/// [`Error::Shape`] for `x` not `(batch, n_states)`, [`Error::NonFinite`] for NaN/inf in it,
/// [`Error::Value`] for `threads == Some(0)` or an output too large to allocate.
pub fn lift(
    model: &KoopmanModel,
    x: &[f64],
    x_shape: &[usize],
    threads: Option<usize>,
) -> Result<Vec<f64>> {
    let batch = check_states("x", model, x, x_shape)?;
    let p = model.n_lifted();
    check_memory(batch as u128 * p as u128, || {
        format!("{batch} lifted states of {p}")
    })?;
    let mut z = vec![0.0; output_len(&[batch, p])?];
    let lanes = if batch >= LANES { LANES } else { 1 };
    parallel::run(threads, || {
        z.par_chunks_mut(lanes * p)
            .enumerate()
            .for_each(|(b, rows)| {
                if lanes == LANES {
                    lift_block::<LANES>(model, x, b * lanes, rows);
                } else {
                    lift_block::<1>(model, x, b * lanes, rows);
                }
            });
    })?;
    Ok(z)
}

/// Rows `rows` `(lanes, p)` of Φ of the states from `first` on, `L` at a time (padding lanes repeat
/// state `first` and are not written).
#[inline(always)]
fn lift_rows<const L: usize, const FMA: bool>(
    model: &KoopmanModel,
    x: &[f64],
    first: usize,
    rows: &mut [f64],
) {
    let layout = Layout {
        n: model.n_states(),
        m: model.n_inputs(),
        p: model.n_lifted(),
        n_steps: 0,
    };
    let p = layout.p;
    let lanes = rows.len() / p;
    let width = model.buffer_width();
    let mut xl = vec![[0.0; L]; width];
    let mut zl = vec![[0.0; L]; width];
    let mut ws = model.workspace::<L>();
    layout.load_x0(x, first, lanes, &mut xl);
    model.lift::<L, FMA>(&xl, &mut zl, &mut ws);
    for (l, row) in rows.chunks_exact_mut(p).enumerate() {
        for (i, r) in row.iter_mut().enumerate() {
            *r = zl[i][l];
        }
    }
}

simd_dispatch!(lift_block, [const L: usize], [L], (model: &KoopmanModel, x: &[f64], first: usize, rows: &mut [f64]), lift_rows);
