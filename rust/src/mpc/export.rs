//! A condensed MPC's numbers for a code generator ([`crate::export`]): everything one step of
//! [`super::Problem::plan_in`] and the QP solve read, and what the law keeps between steps.

use super::as_law::{Engine, MpcLaw};
use super::problem::{PredictorState, Reference, RowWhat};
use crate::error::{Error, Result};
use crate::export::Tables;

/// Codes of the constraint rows' kinds in the `rows` table.
pub const ROW_INPUT: f64 = 0.0;
/// A rate bound's row.
pub const ROW_RATE: f64 = 1.0;
/// A soft output bound's row.
pub const ROW_OUTPUT: f64 = 2.0;
/// A slack's sign row.
pub const ROW_SLACK: f64 = 3.0;

fn matrix(m: &nalgebra::DMatrix<f64>) -> (Vec<usize>, Vec<f64>) {
    let (r, c) = m.shape();
    (
        vec![r, c],
        (0..r)
            .flat_map(|i| (0..c).map(move |j| m[(i, j)]))
            .collect(),
    )
}

impl MpcLaw {
    /// The numbers of this MPC (a time-invariant predictor, condensed once):
    ///
    /// - settings `predictor` (`lifted`: z₀ = Φ(x), `measured`: z₀ = x), `horizon`, `n_inputs`
    ///   (m), `n_outputs` (q), `n_predictor` (p), `n_vars` (N m inputs and a slack per soft
    ///   bound), `max_iterations`, `slack_weight`, `reference` (`fixed` or `trajectory`);
    /// - arrays `j0` (the QP's J₀ = L⁻ᵀ), `theta_t_q_psi` (ΘᵀQ̄Ψ), `theta_t_q` (ΘᵀQ̄), `psi`
    ///   (Ψ), `theta` (Θ), `xi` (Ξ), `r` (R), `u_ref`, `u_path` (rows; absent: `u_ref` at every
    ///   step), `references` (rows), `u_min`, `u_max`, `du_max` (inf: none), `y_min`, `y_max`,
    ///   `soft` (the bounded outputs), `rows` (per constraint row: kind code `ROW_*`, horizon
    ///   step, input or output index, slack index, 1 for an upper bound), `row_amax` (the largest
    ///   |entry| of each row, for the violation test's scale), `shift` (the warm start's map, −1
    ///   for a row that leaves) and `u_start`.
    ///
    /// # Errors
    /// [`Error::Value`] naming `controller` for a time-varying MPC (its QP is built anew at every
    /// step from a linearisation, so it has no fixed numbers to bake).
    pub fn tables(&self) -> Result<Tables> {
        let Engine::Fixed(mpc) = &self.engine else {
            return Err(Error::value(
                "controller",
                "a time-varying MPC (the corrected, exact and local predictors) linearises and condenses a new QP \
                 at every step; only the lifted and linearised predictors have fixed matrices to export",
            ));
        };
        let (problem, qp) = (&mpc.problem, &mpc.qp);
        let (p, m, q) = mpc.sizes();
        let s = &problem.settings;
        let mut t = Tables::default();
        let state = match mpc.predictor.state {
            PredictorState::Lifted => "lifted",
            PredictorState::Measured => "measured",
        };
        t.setting("predictor", state);
        t.setting("horizon", s.horizon);
        t.setting("n_inputs", m);
        t.setting("n_outputs", q);
        t.setting("n_predictor", p);
        t.setting("n_vars", problem.n_vars());
        t.setting("max_iterations", s.max_iterations);
        t.setting("slack_weight", format!("{:e}", s.slack_weight));
        for (name, mat) in [
            ("j0", qp.factor.j0()),
            ("theta_t_q_psi", &qp.theta_t_q_psi),
            ("theta_t_q", &qp.theta_t_q),
            ("psi", &qp.psi),
            ("theta", &qp.theta),
        ] {
            let (shape, values) = matrix(mat);
            t.array(name, &shape, values);
        }
        t.array("xi", &[qp.xi.len()], qp.xi.as_slice().to_vec());
        t.array("r", &[m, m], s.r.clone());
        t.array("u_ref", &[m], s.u_ref.clone());
        if let Some(path) = &s.u_path {
            t.array("u_path", &[path.len() / m, m], path.clone());
        }
        let (kind, refs) = match &problem.reference {
            Reference::Fixed(r) => ("fixed", r),
            Reference::Trajectory(r) => ("trajectory", r),
        };
        t.setting("reference", kind);
        t.array("references", &[refs.len() / q, q], refs.clone());
        t.array("u_min", &[m], problem.u_min.clone());
        t.array("u_max", &[m], problem.u_max.clone());
        let du = s.du_max.clone().unwrap_or_else(|| vec![f64::INFINITY; m]);
        t.array("du_max", &[m], du);
        let none = || vec![f64::NAN; q];
        t.array("y_min", &[q], s.y_min.clone().unwrap_or_else(none));
        t.array("y_max", &[q], s.y_max.clone().unwrap_or_else(none));
        let soft: Vec<f64> = problem.soft.iter().map(|i| *i as f64).collect();
        t.array("soft", &[soft.len()], soft);
        let mut rows = Vec::with_capacity(problem.rows.len() * 5);
        for kind in &problem.rows {
            let step = kind.step as f64;
            let (code, index, slack, upper) = match kind.what {
                RowWhat::Input { j, upper } => (ROW_INPUT, j, 0, upper),
                RowWhat::Rate { j, upper } => (ROW_RATE, j, 0, upper),
                RowWhat::Output { i, slack, upper } => (ROW_OUTPUT, i, slack, upper),
                RowWhat::Slack { slack } => (ROW_SLACK, 0, slack, false),
            };
            rows.extend([
                code,
                step,
                index as f64,
                slack as f64,
                f64::from(u8::from(upper)),
            ]);
        }
        t.array("rows", &[problem.rows.len(), 5], rows);
        let amax: Vec<f64> = (0..problem.rows.len())
            .map(|i| qp.constraints_t.column(i).amax())
            .collect();
        t.array("row_amax", &[amax.len()], amax);
        let shift: Vec<f64> = problem
            .shift
            .iter()
            .map(|s| s.map_or(-1.0, |i| i as f64))
            .collect();
        t.array("shift", &[shift.len()], shift);
        t.array("u_start", &[m], self.u_start.clone());
        Ok(t)
    }
}
