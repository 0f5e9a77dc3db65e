//! The MPC as a [`FeedbackLaw`]: one plan per trajectory and step, each trajectory's memory (warm
//! start, last input, last plan, failed solves) kept between steps.

use super::condensed::CondensedMpc;
use super::ltv::LtvMpc;
use super::problem::{MpcWorkspace, PredictorState, Problem};
use crate::error::{Error, Result};
use crate::koopman::KoopmanModel;
use crate::law::{Block, FeedbackLaw, SolverFailure, SolverFailures};

/// What an [`MpcLaw`] keeps for one trajectory between steps, and the buffers its steps reuse.
#[derive(Debug, Clone, Default)]
pub struct MpcMemory {
    /// The last plan's active rows, and them shifted one step: the next warm start.
    active: Vec<usize>,
    warm: Vec<usize>,
    u_prev: Vec<f64>,
    /// The last plan (N m), the time-varying MPC's next nominal once shifted.
    plan: Vec<f64>,
    nominal: Vec<f64>,
    /// The steps whose solve failed.
    failures: SolverFailures,
    /// This lane's measured state and lifting.
    x: Vec<f64>,
    z: Vec<f64>,
    ws: MpcWorkspace,
}

/// The controller behind an [`MpcLaw`].
#[derive(Debug, Clone)]
pub(super) enum Engine {
    Fixed(Box<CondensedMpc>),
    TimeVarying(Box<LtvMpc>),
}

/// The MPC as a feedback law for a model with `n_states` states and `n_lifted` lifted states.
#[derive(Debug, Clone)]
pub struct MpcLaw {
    pub(super) engine: Engine,
    n_states: usize,
    n_lifted: usize,
    /// u₋₁ of a run's first step (rate bounds).
    pub(super) u_start: Vec<f64>,
}

impl MpcLaw {
    fn build(engine: Engine, model: &KoopmanModel, u_start: Vec<f64>) -> Result<Self> {
        let (p, m, want) = match &engine {
            Engine::Fixed(mpc) => {
                let (p, m, _) = mpc.sizes();
                let want = match mpc.predictor.state {
                    PredictorState::Lifted => model.n_lifted(),
                    PredictorState::Measured => model.n_states(),
                };
                (p, m, want)
            }
            Engine::TimeVarying(mpc) => {
                let (n, m) = mpc.sizes();
                (n, m, model.n_states())
            }
        };
        if p != want || m != model.n_inputs() {
            return Err(Error::value(
                "predictor",
                format!(
                    "has {p} states and {m} inputs, this model needs {want} and {}",
                    model.n_inputs()
                ),
            ));
        }
        if u_start.len() != m || u_start.iter().any(|v| !v.is_finite()) {
            return Err(Error::value(
                "u_start",
                format!("expected {m} finite values"),
            ));
        }
        let mut law = Self {
            engine,
            n_states: model.n_states(),
            n_lifted: model.n_lifted(),
            u_start,
        };
        // An input reference outside the input bounds is not an input the plant can have had:
        // the first step's rate bound would admit no input.
        let (u_min, u_max) = (law.problem().u_min.clone(), law.problem().u_max.clone());
        for (j, u) in law.u_start.iter_mut().enumerate() {
            *u = u.clamp(u_min[j], u_max[j]);
        }
        Ok(law)
    }

    /// The law of `mpc` for `model` (its predictor state must fit: Φ(x) for a lifted predictor,
    /// x for a measured one); `u_start` is the input before a run's first step (held within the
    /// input bounds).
    ///
    /// # Errors
    /// [`Error::Value`] naming `predictor` or `u_start` if the sizes do not fit.
    pub fn new(mpc: CondensedMpc, model: &KoopmanModel, u_start: Vec<f64>) -> Result<Self> {
        Self::build(Engine::Fixed(Box::new(mpc)), model, u_start)
    }

    /// The law of the time-varying `mpc` run in loops of `model` (the same states and inputs).
    ///
    /// # Errors
    /// As [`MpcLaw::new`].
    pub fn time_varying(mpc: LtvMpc, model: &KoopmanModel, u_start: Vec<f64>) -> Result<Self> {
        Self::build(Engine::TimeVarying(Box::new(mpc)), model, u_start)
    }

    fn problem(&self) -> &Problem {
        match &self.engine {
            Engine::Fixed(mpc) => &mpc.problem,
            Engine::TimeVarying(mpc) => &mpc.problem,
        }
    }

    /// One lane's step: the plan from its measured state `lane.x` and lifting `lane.z`, in
    /// `lane.ws`.
    fn plan_lane(
        &self,
        lane: &mut MpcMemory,
        step: usize,
    ) -> std::result::Result<(), SolverFailure> {
        let MpcMemory {
            active,
            warm,
            u_prev,
            plan,
            nominal,
            x,
            z,
            ws,
            ..
        } = lane;
        self.problem().shifted_into(active, warm);
        match &self.engine {
            Engine::Fixed(mpc) => {
                let z0 = match mpc.predictor.state {
                    PredictorState::Lifted => z,
                    PredictorState::Measured => x,
                };
                mpc.plan_in(z0, step, u_prev, warm, ws)
            }
            Engine::TimeVarying(mpc) => {
                let m = self.u_start.len();
                nominal.clear();
                if plan.is_empty() {
                    nominal.extend(mpc.first_nominal());
                } else {
                    // The previous plan one step on, its last input held.
                    nominal.extend_from_slice(&plan[m..]);
                    nominal.extend_from_within(nominal.len() - m..);
                }
                mpc.plan_in(x, step, u_prev, nominal, warm, ws)
            }
        }
    }
}

impl FeedbackLaw for MpcLaw {
    type Memory = Vec<MpcMemory>;

    fn sizes(&self) -> (usize, usize, usize) {
        (self.n_states, self.n_lifted, self.u_start.len())
    }

    fn memory(&self, block: Block) -> Vec<MpcMemory> {
        (0..block.lanes)
            .map(|_| MpcMemory {
                // Capacities for the largest plan and active set, so no step grows them.
                active: Vec::with_capacity(self.problem().n_vars()),
                warm: Vec::with_capacity(self.problem().n_vars()),
                plan: Vec::with_capacity(self.problem().n_u()),
                nominal: Vec::with_capacity(self.problem().n_u()),
                u_prev: self.u_start.clone(),
                x: vec![0.0; self.n_states],
                z: vec![0.0; self.n_lifted],
                ..MpcMemory::default()
            })
            .collect()
    }

    fn applied(&self, memory: &mut Vec<MpcMemory>, lane: usize, u: &[f64]) {
        memory[lane].u_prev.copy_from_slice(u);
    }

    fn failures(&self, memory: &Vec<MpcMemory>, lane: usize) -> SolverFailures {
        memory[lane].failures
    }

    fn apply<const L: usize, const FMA: bool>(
        &self,
        memory: &mut Vec<MpcMemory>,
        block: Block,
        step: usize,
        x: &[[f64; L]],
        z: &[[f64; L]],
        u: &mut [[f64; L]],
    ) {
        let m = self.u_start.len();
        let problem = self.problem();
        let n_u = problem.n_u();
        for l in 0..L.min(block.lanes) {
            let lane = &mut memory[l];
            for (v, row) in lane.x.iter_mut().zip(x) {
                *v = row[l];
            }
            for (v, row) in lane.z.iter_mut().zip(z) {
                *v = row[l];
            }
            let planned = self.plan_lane(lane, step);
            match planned {
                Ok(()) => {
                    lane.active.clear();
                    lane.active.extend_from_slice(lane.ws.qp.active());
                    lane.plan.clear();
                    lane.plan.extend_from_slice(lane.ws.plan(n_u));
                }
                // No plan: counted (unless the loop's state itself diverged, which the loop
                // reports), and the last input (u_start at a run's first step) held, within the
                // input bounds (an applied input outside them is not repeated).
                Err(failure) => {
                    if lane.x.iter().all(|v| v.is_finite()) {
                        lane.failures.count(failure);
                    }
                    lane.active.clear();
                    lane.plan.clear();
                }
            }
            for j in 0..m {
                let wanted = if planned.is_ok() {
                    lane.plan[j]
                } else {
                    lane.u_prev[j]
                };
                let input = wanted.clamp(problem.u_min[j], problem.u_max[j]);
                u[j][l] = input;
                lane.u_prev[j] = input;
            }
        }
        for l in block.lanes.min(L)..L {
            for j in 0..m {
                u[j][l] = u[j][0];
            }
        }
    }
}
