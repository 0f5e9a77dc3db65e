//! The block machinery shared by rollouts and closed loops: their output ([`Rollout`]) and its
//! layout, the per-block kernels' interface, and the parallel run over blocks of [`LANES`] trajectories (batches of at least
//! `LANES`) or one by one (smaller batches). Both block sizes sum in the same order, so results are
//! bit-identical for any thread count and block layout. On x86-64 with AVX2/AVX-512 and FMA the
//! kernels use fused multiply-adds (one rounding fewer per term than the portable path, so results
//! can differ from it in the last bits).

use rayon::prelude::*;

use crate::arguments::{check_len, check_memory, output_len};
use crate::error::{check_finite, check_shape, Result};
use crate::fastmath::LANES;
use crate::koopman::KoopmanModel;
use crate::parallel;
use crate::simd::simd_dispatch;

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
    /// Per trajectory, the closed loop's steps whose law's solve failed (all zero elsewhere).
    pub solver_failures: Vec<u64>,
    /// Number of trajectories.
    pub batch: usize,
    /// Number of steps.
    pub n_steps: usize,
}

/// Which trajectories a block holds: `lanes` of them from trajectory `first` on (lanes past
/// `lanes`, up to the block width, are padding that repeats trajectory `first`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Block {
    /// Index of the block's first trajectory.
    pub first: usize,
    /// Number of real trajectories in the block.
    pub lanes: usize,
}

impl Block {
    /// The trajectory lane `l` stands for (padding lanes repeat the first).
    #[inline(always)]
    pub fn trajectory(&self, l: usize) -> usize {
        self.first + if l < self.lanes { l } else { 0 }
    }
}

/// The output chunks of one block of trajectories.
pub(crate) struct BlockOut<'a> {
    pub(crate) states: &'a mut [f64],
    pub(crate) lifted: &'a mut [f64],
    pub(crate) inputs: &'a mut [f64],
    pub(crate) diverged: &'a mut [Option<usize>],
    pub(crate) solver_failures: &'a mut [u64],
}

impl BlockOut<'_> {
    /// The trajectories of this block, the first being trajectory `first`.
    pub(crate) fn block(&self, first: usize) -> Block {
        Block {
            first,
            lanes: self.diverged.len(),
        }
    }
}

/// Sizes shared by every block of one call.
#[derive(Clone, Copy)]
pub(crate) struct Layout {
    pub(crate) n: usize,
    pub(crate) m: usize,
    pub(crate) p: usize,
    pub(crate) n_steps: usize,
}

impl Layout {
    /// Records state `k` of lane `l` unless the lane has diverged; marks it diverged (its rows stay
    /// NaN) when the state is non-finite. Returns whether the lane is still live.
    #[inline(always)]
    pub(crate) fn record_state<const L: usize>(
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
    pub(crate) fn record_lifted<const L: usize>(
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
    pub(crate) fn record_inputs<const L: usize>(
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
    pub(crate) fn load_x0<const L: usize>(
        &self,
        x0: &[f64],
        first: usize,
        lanes: usize,
        x: &mut [[f64; L]],
    ) {
        for l in 0..L {
            let t = first + if l < lanes { l } else { 0 };
            for s in 0..self.n {
                x[s][l] = x0[t * self.n + s];
            }
        }
    }
}

pub(crate) trait BlockKernel: Sync {
    fn run<const L: usize, const FMA: bool>(&self, first: usize, out: &mut BlockOut);
}

/// One block of a job, in the build `WIDE` asks for.
#[inline(always)]
fn run_job<J: BlockKernel, const L: usize, const WIDE: bool>(
    job: &J,
    first: usize,
    out: &mut BlockOut,
) {
    job.run::<L, WIDE>(first, out);
}

simd_dispatch!(run_block, [J: BlockKernel, const L: usize], [J, L], (job: &J, first: usize, out: &mut BlockOut), run_job);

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
pub(crate) fn run_batch<J: BlockKernel>(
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
    let what = || {
        format!(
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
        )
    };
    check_memory(batch as u128 * per_traj, what)?;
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
    let mut solver_failures = vec![0; batch];
    let lanes = if batch >= LANES { LANES } else { 1 };
    let n_blocks = batch.div_ceil(lanes);
    let per = |w: usize| lanes * w;
    let blocks: Vec<BlockOut> = chunks(&mut states, per((n_steps + 1) * n), n_blocks)
        .into_iter()
        .zip(chunks(&mut lifted_out, per((n_steps + 1) * p), n_blocks))
        .zip(chunks(&mut inputs_out, per(n_steps * m), n_blocks))
        .zip(diverged_step.chunks_mut(lanes))
        .zip(solver_failures.chunks_mut(lanes))
        .map(
            |((((states, lifted), inputs), diverged), solver_failures)| BlockOut {
                states,
                lifted,
                inputs,
                diverged,
                solver_failures,
            },
        )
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
        solver_failures,
        batch,
        n_steps,
    })
}

/// Checks a batch of states `(batch, n_states)` named `what`; returns the batch size.
pub(crate) fn check_states(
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
