//! The time-varying MPC of a nonlinear one-step model, linearised at every step: a learned
//! corrected map (its exact Jacobian) or a built-in plant's RK4 step (central differences).

use nalgebra::{DMatrix, DVector};

use super::problem::{MpcSettings, MpcWorkspace, Problem, Reference};
use crate::error::{Error, Result};
use crate::integrate::{central_difference_step, rk4_step, CENTRAL_DIFFERENCE_STEP};
use crate::koopman::KoopmanModel;
use crate::law::SolverFailure;
use crate::systems::AnySystem;

/// A one-step model x⁺ = f(x, u) that the time-varying MPC linearises.
#[derive(Debug, Clone)]
pub enum StepModel {
    /// The corrected map x⁺ = [K Φ(x) + B u]_state + x_eq a model is trained for, with the exact
    /// Jacobian of its lifting ([`KoopmanModel::lift_jacobian`]).
    Corrected {
        /// The model.
        model: Box<KoopmanModel>,
        /// The state rows of K `(n, p)` and of B `(n, m)`.
        k_state: DMatrix<f64>,
        /// See `k_state`.
        b_state: DMatrix<f64>,
        /// The state rows of c `(n)` plus x_eq: x⁺ = K_x Φ(x) + B_x u + `shift`.
        shift: DVector<f64>,
    },
    /// One RK4 step of length `dt` of a built-in plant (the exact model), with Jacobians by
    /// central differences.
    Plant {
        /// The plant.
        system: AnySystem,
        /// The step.
        dt: f64,
    },
}

impl StepModel {
    /// The corrected map of `model`.
    ///
    /// # Errors
    /// [`Error::Value`] naming `predictor` for an autoencoder (its state is decoded, not z[..n]).
    pub fn corrected(model: &KoopmanModel) -> Result<Self> {
        if !model.reads_state() {
            return Err(Error::value(
                "predictor",
                "the corrected map needs a model whose state is z[:n] + x_eq (not an autoencoder)",
            ));
        }
        let (n, p, m) = (model.n_states(), model.n_lifted(), model.n_inputs());
        let (k, b) = model.dynamics();
        Ok(Self::Corrected {
            model: Box::new(model.clone()),
            k_state: DMatrix::from_row_slice(n, p, &k[..n * p]),
            b_state: DMatrix::from_row_slice(n, m, &b[..n * m]),
            shift: DVector::from_column_slice(&model.offset()[..n])
                + DVector::from_column_slice(model.x_eq()),
        })
    }

    /// One RK4 step of `system`.
    ///
    /// # Errors
    /// [`Error::Value`] naming `dt` unless it is finite and > 0.
    pub fn plant(system: AnySystem, dt: f64) -> Result<Self> {
        if !(dt.is_finite() && dt > 0.0) {
            return Err(Error::value(
                "dt",
                format!("must be finite and > 0, got {dt}"),
            ));
        }
        Ok(Self::Plant { system, dt })
    }

    /// (states, inputs).
    pub fn sizes(&self) -> (usize, usize) {
        match self {
            Self::Corrected { model, .. } => (model.n_states(), model.n_inputs()),
            Self::Plant { system, .. } => {
                let s = system.as_dyn();
                (s.n_states(), s.n_inputs())
            }
        }
    }

    fn plant_step(system: &AnySystem, dt: f64, x: &[f64], u: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; x.len()];
        rk4_step(system.as_dyn(), x, u, dt, &mut out);
        out
    }

    /// f(x, u) and its Jacobians A = ∂f/∂x `(n, n)`, B = ∂f/∂u `(n, m)`.
    pub fn linearise(&self, x: &[f64], u: &[f64]) -> (DVector<f64>, DMatrix<f64>, DMatrix<f64>) {
        match self {
            Self::Corrected {
                model,
                k_state,
                b_state,
                shift,
            } => {
                let n = x.len();
                // x has n_states entries by construction: the loops check the law's sizes.
                let (z, jac) = model.lift_jacobian(x).expect("state of the model's size");
                let next = k_state * DVector::from_column_slice(&z)
                    + b_state * DVector::from_column_slice(u)
                    + shift;
                let a = k_state * DMatrix::from_row_slice(z.len(), n, &jac);
                (next, a, b_state.clone())
            }
            Self::Plant { system, dt } => {
                let (n, m) = (x.len(), u.len());
                let next = DVector::from_vec(Self::plant_step(system, *dt, x, u));
                let mut a = DMatrix::zeros(n, n);
                let mut b = DMatrix::zeros(n, m);
                let column = |v: &[f64], i: usize, on_x: bool| {
                    let h = central_difference_step(v[i], CENTRAL_DIFFERENCE_STEP);
                    let (mut hi, mut lo) = (v.to_vec(), v.to_vec());
                    hi[i] += h;
                    lo[i] -= h;
                    let (fh, fl) = if on_x {
                        (
                            Self::plant_step(system, *dt, &hi, u),
                            Self::plant_step(system, *dt, &lo, u),
                        )
                    } else {
                        (
                            Self::plant_step(system, *dt, x, &hi),
                            Self::plant_step(system, *dt, x, &lo),
                        )
                    };
                    DVector::from_iterator(
                        fh.len(),
                        (0..fh.len()).map(|r| (fh[r] - fl[r]) / (2.0 * h)),
                    )
                };
                for i in 0..n {
                    a.set_column(i, &column(x, i, true));
                }
                for j in 0..m {
                    b.set_column(j, &column(u, j, false));
                }
                (next, a, b)
            }
        }
    }
}

/// Where an [`LtvMpc`] linearises its model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Linearisation {
    /// Along the previous plan shifted by one step: linear time-varying MPC, one QP per step
    /// (the real-time iteration).
    AlongPlan,
    /// Once, at the measured state and the last input, held over the horizon (the "local
    /// linearisation" MPC Korda & Mezić compare against).
    AtCurrent,
}

/// MPC on the linearisation of a [`StepModel`]. From the measured x₀ and the nominal inputs ū
/// (the shifted previous plan, or the last input held), the nominal states x̄ₖ₊₁ = f(x̄ₖ, ūₖ) and
/// Aₖ, Bₖ at (x̄ₖ, ūₖ) give xₖ ≈ x̄ₖ + Σⱼ Aₖ₋₁⋯Aⱼ₊₁ Bⱼ (uⱼ − ūⱼ) ([`Linearisation::AlongPlan`]);
/// with [`Linearisation::AtCurrent`] every Aₖ, Bₖ is the one at (x₀, u₋₁) and x̄ follows that
/// affine map. The outputs are the states.
#[derive(Debug, Clone)]
pub struct LtvMpc {
    pub(super) model: StepModel,
    pub(super) problem: Problem,
    pub(super) linearisation: Linearisation,
}

impl LtvMpc {
    /// The MPC of `model` (outputs: its states).
    ///
    /// # Errors
    /// As [`CondensedMpc::new`].
    pub fn new(
        model: StepModel,
        settings: MpcSettings,
        reference: Reference,
        linearisation: Linearisation,
    ) -> Result<Self> {
        let (n, m) = model.sizes();
        let problem = Problem::new(settings, reference, m, n)?;
        Ok(Self {
            model,
            problem,
            linearisation,
        })
    }

    /// (states, inputs).
    pub fn sizes(&self) -> (usize, usize) {
        self.model.sizes()
    }

    /// The nominal inputs of a run's first step: the input references.
    pub fn first_nominal(&self) -> Vec<f64> {
        let mut u = DVector::zeros(0);
        self.problem.input_references_into(0, &mut u);
        u.as_slice().to_vec()
    }

    /// The plan from the measured `x0` at loop step `step` after input `u_prev`, linearised along
    /// `nominal` (N m): the inputs U, the QP's active rows, or why there is no plan.
    pub fn plan(
        &self,
        x0: &[f64],
        step: usize,
        u_prev: &[f64],
        nominal: &[f64],
        warm: &[usize],
    ) -> std::result::Result<(DVector<f64>, Vec<usize>), SolverFailure> {
        let mut ws = MpcWorkspace::default();
        self.plan_in(x0, step, u_prev, nominal, warm, &mut ws)?;
        Ok((
            DVector::from_column_slice(ws.plan(self.problem.n_u())),
            ws.qp.active().to_vec(),
        ))
    }

    /// [`LtvMpc::plan`] with the QP solved in the buffers of `ws` (the linearisation and its
    /// condensing still allocate: they are new at every step).
    pub(super) fn plan_in(
        &self,
        x0: &[f64],
        step: usize,
        u_prev: &[f64],
        nominal: &[f64],
        warm: &[usize],
        ws: &mut MpcWorkspace,
    ) -> std::result::Result<(), SolverFailure> {
        let (n, m) = self.model.sizes();
        let n_steps = self.problem.settings.horizon;
        let mut x_bar = DVector::zeros(n_steps * n);
        let mut jacobians = Vec::with_capacity(n_steps);
        let mut x = x0.to_vec();
        let held = match self.linearisation {
            Linearisation::AtCurrent => Some(self.model.linearise(x0, u_prev)),
            Linearisation::AlongPlan => None,
        };
        for k in 0..n_steps {
            let (next, a, b) = match &held {
                // x̄ₖ₊₁ = f(x₀, u₋₁) + A (x̄ₖ − x₀), the nominal inputs being u₋₁.
                Some((f0, a, b)) => (
                    f0 + a * (DVector::from_column_slice(&x) - DVector::from_column_slice(x0)),
                    a.clone(),
                    b.clone(),
                ),
                None => self.model.linearise(&x, &nominal[k * m..(k + 1) * m]),
            };
            if next.iter().any(|v| !v.is_finite()) {
                return Err(SolverFailure::NonFinite);
            }
            x_bar.rows_mut(k * n, n).copy_from(&next);
            x = next.as_slice().to_vec();
            jacobians.push((a, b));
        }
        // Θ block (k, j) = Aₖ ⋯ Aⱼ₊₁ Bⱼ: the effect of uⱼ on the state after step k.
        let mut theta = DMatrix::zeros(n_steps * n, n_steps * m);
        for j in 0..n_steps {
            let mut block = jacobians[j].1.clone();
            theta.view_mut((j * n, j * m), (n, m)).copy_from(&block);
            for (k, (a, _)) in jacobians.iter().enumerate().skip(j + 1) {
                block = a * &block;
                theta.view_mut((k * n, j * m), (n, m)).copy_from(&block);
            }
        }
        let nominal = match self.linearisation {
            Linearisation::AtCurrent => DVector::from_fn(n_steps * m, |i, _| u_prev[i % m]),
            Linearisation::AlongPlan => DVector::from_column_slice(nominal),
        };
        let xi = &x_bar - &theta * nominal;
        let qp = self
            .problem
            .condense(DMatrix::zeros(n_steps * n, 0), theta, xi)
            .map_err(|_| SolverFailure::Factorisation)?;
        self.problem.plan_in(&qp, &[], step, u_prev, warm, ws)
    }
}
