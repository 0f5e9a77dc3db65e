//! The MPC of a time-invariant linear predictor: condensed and factorised once.

use nalgebra::{DMatrix, DVector};

use super::problem::{matrix, MpcSettings, MpcWorkspace, Predictor, Problem, Qp, Reference};
use crate::error::{Error, Result};
use crate::law::SolverFailure;

/// The condensed problem of an MPC on one time-invariant predictor: the Hessian is factorised
/// once, each step forms only the linear term and the bounds.
#[derive(Debug, Clone)]
pub struct CondensedMpc {
    pub(super) predictor: Predictor,
    pub(super) problem: Problem,
    pub(super) qp: Qp,
}

impl CondensedMpc {
    /// Condenses `predictor` over `settings.horizon` and factorises the Hessian.
    ///
    /// # Errors
    /// [`Error::Value`] naming the setting that is inconsistent (a horizon < 1, weights of the
    /// wrong size or not (semi)definite, bounds with min > max, a reference or `u_ref` rows of
    /// the wrong size).
    pub fn new(predictor: Predictor, settings: MpcSettings, reference: Reference) -> Result<Self> {
        let (p, m, q) = predictor.sizes;
        let a = matrix("A", &predictor.a, p, p)?;
        let b = matrix("B", &predictor.b, p, m)?;
        let out = matrix("C", &predictor.output, q, p)?;
        if predictor.c.len() != p || predictor.output_offset.len() != q {
            return Err(Error::value("predictor", "offsets of the wrong size"));
        }
        let c = DVector::from_column_slice(&predictor.c);
        let y0 = DVector::from_column_slice(&predictor.output_offset);
        let problem = Problem::new(settings, reference, m, q)?;
        let n_steps = problem.settings.horizon;

        // Ψ, Θ, Ξ: block k (outputs of step k + 1) = C Aᵏ⁺¹ z₀ + Σⱼ C Aᵏ⁻ʲ B uⱼ + C Σᵢ≤ₖ Aⁱ c + y₀.
        let mut psi = DMatrix::zeros(n_steps * q, p);
        let mut theta = DMatrix::zeros(n_steps * q, n_steps * m);
        let mut xi = DVector::zeros(n_steps * q);
        let mut a_pow = a.clone(); // Aᵏ⁺¹
        let mut c_sum = c.clone(); // Σᵢ≤ₖ Aⁱ c
        let mut c_a_pow_b = Vec::with_capacity(n_steps); // C Aʲ B, j = 0 … N − 1
        let mut a_j = DMatrix::identity(p, p);
        for _ in 0..n_steps {
            c_a_pow_b.push(&out * &a_j * &b);
            a_j = &a * &a_j;
        }
        for k in 0..n_steps {
            psi.view_mut((k * q, 0), (q, p)).copy_from(&(&out * &a_pow));
            xi.rows_mut(k * q, q).copy_from(&(&out * &c_sum + &y0));
            for j in 0..=k {
                theta
                    .view_mut((k * q, j * m), (q, m))
                    .copy_from(&c_a_pow_b[k - j]);
            }
            a_pow = &a * &a_pow;
            c_sum = &a * &c_sum + &c;
        }
        let qp = problem.condense(psi, theta, xi)?;
        Ok(Self {
            predictor,
            problem,
            qp,
        })
    }

    /// The predictor's sizes (p, m, q).
    pub fn sizes(&self) -> (usize, usize, usize) {
        self.predictor.sizes
    }

    /// The plan from predictor state `z0` at loop step `step` after input `u_prev`: the inputs
    /// U `(N m)` and the QP's active rows, warm-started from `warm` (rows of the previous step's
    /// plan), or why the QP gave none.
    pub fn plan(
        &self,
        z0: &[f64],
        step: usize,
        u_prev: &[f64],
        warm: &[usize],
    ) -> std::result::Result<(DVector<f64>, Vec<usize>), SolverFailure> {
        self.problem.plan(&self.qp, z0, step, u_prev, warm)
    }

    /// [`CondensedMpc::plan`] in the buffers of `ws` (no allocation once they are sized).
    pub(super) fn plan_in(
        &self,
        z0: &[f64],
        step: usize,
        u_prev: &[f64],
        warm: &[usize],
        ws: &mut MpcWorkspace,
    ) -> std::result::Result<(), SolverFailure> {
        self.problem.plan_in(&self.qp, z0, step, u_prev, warm, ws)
    }

    /// The predicted outputs Y `(N q)` of a plan from `z0`.
    pub fn predicted_outputs(&self, z0: &[f64], u: &DVector<f64>) -> DVector<f64> {
        &self.qp.psi * DVector::from_column_slice(z0) + &self.qp.theta * u + &self.qp.xi
    }
}
