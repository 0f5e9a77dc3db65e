//! The settings of an MPC checked once, the rows of its constraints, and the condensing of a
//! prediction Y = Ψ z₀ + Θ U + Ξ into one QP, solved at each step.

use nalgebra::{DMatrix, DVector};

use crate::error::{Error, Result};
use crate::law::{input_bounds, SolverFailure};
use crate::qp::{fit_vector, solve_in, QpFactor, QpFailure, QpWorkspace};

/// Where the predictor's initial state comes from at each step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PredictorState {
    /// z₀ = Φ(x), the lifting of the measured state (the Koopman predictor).
    Lifted,
    /// z₀ = x, the measured state itself (a predictor on the state, e.g. a linearisation).
    Measured,
}

/// z⁺ = A z + B u + c, y = C z + y₀; matrices C order.
#[derive(Debug, Clone, PartialEq)]
pub struct Predictor {
    /// A `(p, p)`.
    pub a: Vec<f64>,
    /// B `(p, m)`.
    pub b: Vec<f64>,
    /// c `(p,)`.
    pub c: Vec<f64>,
    /// C `(q, p)`.
    pub output: Vec<f64>,
    /// y₀ `(q,)`.
    pub output_offset: Vec<f64>,
    /// Sizes (p, m, q).
    pub sizes: (usize, usize, usize),
    /// What z₀ is.
    pub state: PredictorState,
}

/// The controller's settings; weights C order.
#[derive(Debug, Clone, PartialEq)]
pub struct MpcSettings {
    /// N ≥ 1.
    pub horizon: usize,
    /// Q `(q, q)`.
    pub q: Vec<f64>,
    /// R `(m, m)`.
    pub r: Vec<f64>,
    /// Terminal weight `(q, q)`.
    pub terminal: Vec<f64>,
    /// The input the R term is centred on `(m,)`.
    pub u_ref: Vec<f64>,
    /// Per-step input references (rows of m over the loop's time, the last held past its end;
    /// `None`: `u_ref` at every step): horizon step j of loop step k is centred on row k + j.
    pub u_path: Option<Vec<f64>>,
    /// Hard input bounds (`None`: unbounded).
    pub u_min: Option<Vec<f64>>,
    /// Hard input bounds (`None`: unbounded).
    pub u_max: Option<Vec<f64>>,
    /// Bounds on |uₖ − uₖ₋₁| (`None`: none).
    pub du_max: Option<Vec<f64>>,
    /// Soft output bounds `(q,)`, ±inf where an output is unbounded (`None`: none).
    pub y_min: Option<Vec<f64>>,
    /// Soft output bounds `(q,)`.
    pub y_max: Option<Vec<f64>>,
    /// ρ, the slacks' penalty (large: the bounds hold whenever they can).
    pub slack_weight: f64,
    /// The most active-set changes per QP.
    pub max_iterations: usize,
}

/// The reference yₖ follows: fixed, or a trajectory `(steps, q)` over the loop's time (step k of
/// the loop looks at rows k + 1 … k + N, the last row repeated past its end).
#[derive(Debug, Clone, PartialEq)]
pub enum Reference {
    /// One output `(q,)` for every step.
    Fixed(Vec<f64>),
    /// Rows of q outputs, C order.
    Trajectory(Vec<f64>),
}

/// Rows of the constraint matrix for one horizon step: input bounds, rate bounds, soft bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct RowKind {
    pub(super) step: usize,
    pub(super) what: RowWhat,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum RowWhat {
    /// uₖⱼ ≥ u_min, or −uₖⱼ ≥ −u_max (`upper`).
    Input { j: usize, upper: bool },
    /// uₖⱼ − uₖ₋₁ⱼ ≥ −du, or the reverse (`upper`).
    Rate { j: usize, upper: bool },
    /// yₖᵢ + sᵢ ≥ y_min, or −yₖᵢ + sᵢ ≥ −y_max (`upper`); `slack` is sᵢ's index.
    Output { i: usize, slack: usize, upper: bool },
    /// sᵢ ≥ 0.
    Slack { slack: usize },
}

/// The settings checked once, with everything of the QP that does not depend on the predictor.
#[derive(Debug, Clone)]
pub(super) struct Problem {
    /// With `y_min`/`y_max` filled in (±inf where an output is unbounded).
    pub(super) settings: MpcSettings,
    pub(super) m: usize,
    pub(super) q: usize,
    /// Q̄ `(N q, N q)` (Q, the terminal weight last) and R̄ `(N m, N m)`.
    pub(super) q_bar: DMatrix<f64>,
    pub(super) r_bar: DMatrix<f64>,
    /// The outputs with a soft bound, one slack each.
    pub(super) soft: Vec<usize>,
    pub(super) rows: Vec<RowKind>,
    /// Per row, the same row one horizon step earlier (None for step 0): the warm start's shift.
    pub(super) shift: Vec<Option<usize>>,
    pub(super) u_min: Vec<f64>,
    pub(super) u_max: Vec<f64>,
    pub(super) reference: Reference,
}

/// The QP of one prediction Y = Ψ z₀ + Θ U + Ξ: fixed for a time-invariant predictor, formed at
/// every step for a time-varying one.
#[derive(Debug, Clone)]
pub(super) struct Qp {
    pub(super) factor: QpFactor,
    /// ΘᵀQ̄ `(N m, N q)` and ΘᵀQ̄Ψ `(N m, p)`.
    pub(super) theta_t_q: DMatrix<f64>,
    pub(super) theta_t_q_psi: DMatrix<f64>,
    /// Ψ `(N q, p)`, Θ `(N q, N m)` and Ξ `(N q)`.
    pub(super) psi: DMatrix<f64>,
    pub(super) theta: DMatrix<f64>,
    pub(super) xi: DVector<f64>,
    /// The constraint rows as columns, Aᵀ `(n_vars, rows)`: what the solver reads.
    pub(super) constraints_t: DMatrix<f64>,
}

/// The buffers of one trajectory's steps ([`Problem::plan_in`]), kept between steps so a loop's
/// steps allocate nothing once the first has sized them; after a plan it holds the plan.
#[derive(Debug, Clone, Default)]
pub struct MpcWorkspace {
    z0: DVector<f64>,
    /// The outputs under U = 0.
    free: DVector<f64>,
    /// The references R, then R − Ξ.
    refs: DVector<f64>,
    u_refs: DVector<f64>,
    g: DVector<f64>,
    b: DVector<f64>,
    pub(super) qp: QpWorkspace,
}

impl MpcWorkspace {
    /// The last plan's inputs U `(N m)`.
    pub(super) fn plan(&self, n_u: usize) -> &[f64] {
        &self.qp.x().as_slice()[..n_u]
    }
}

pub(super) fn matrix(
    what: &'static str,
    data: &[f64],
    rows: usize,
    cols: usize,
) -> Result<DMatrix<f64>> {
    if data.len() != rows * cols || data.iter().any(|v| !v.is_finite()) {
        return Err(Error::value(
            what,
            format!("expected {rows}×{cols} finite values, got {}", data.len()),
        ));
    }
    Ok(DMatrix::from_row_slice(rows, cols, data))
}

pub(super) fn symmetric_psd(
    what: &'static str,
    data: &[f64],
    size: usize,
    definite: bool,
) -> Result<DMatrix<f64>> {
    let w = matrix(what, data, size, size)?;
    if (&w - w.transpose()).amax() > 1e-9 * (1.0 + w.amax()) {
        return Err(Error::value(what, "must be symmetric"));
    }
    let low = w.symmetric_eigenvalues().min();
    if low < -1e-12 * (1.0 + w.amax()) || (definite && low <= 0.0) {
        return Err(Error::value(
            what,
            format!(
                "must be positive {}definite, has eigenvalue {low:e}",
                if definite { "" } else { "semi-" }
            ),
        ));
    }
    Ok(w)
}

/// Rows of `width` values, non-empty and finite.
pub(super) fn check_rows(what: &'static str, rows: &[f64], width: usize) -> Result<()> {
    if rows.is_empty() || rows.len() % width != 0 {
        return Err(Error::value(
            what,
            format!("expected rows of {width} values, got {} values", rows.len()),
        ));
    }
    if rows.iter().any(|v| !v.is_finite()) {
        return Err(Error::value(what, "must be finite"));
    }
    Ok(())
}

/// Row `i` of `rows` (rows of `width`), the last one past the end.
pub(super) fn row_at(rows: &[f64], width: usize, i: usize) -> &[f64] {
    let i = i.min(rows.len() / width - 1);
    &rows[i * width..(i + 1) * width]
}

impl Problem {
    /// # Errors
    /// As [`CondensedMpc::new`].
    pub(super) fn new(
        settings: MpcSettings,
        reference: Reference,
        m: usize,
        q: usize,
    ) -> Result<Self> {
        let n_steps = settings.horizon;
        if n_steps == 0 {
            return Err(Error::value("horizon", "must be at least 1"));
        }
        let q_w = symmetric_psd("Q", &settings.q, q, false)?;
        let r_w = symmetric_psd("R", &settings.r, m, true)?;
        let p_w = symmetric_psd("terminal", &settings.terminal, q, false)?;
        if settings.u_ref.len() != m || settings.u_ref.iter().any(|v| !v.is_finite()) {
            return Err(Error::value("u_ref", format!("expected {m} finite values")));
        }
        if let Some(path) = &settings.u_path {
            check_rows("u_ref", path, m)?;
        }
        let (u_min, u_max) = input_bounds(m, settings.u_min.as_deref(), settings.u_max.as_deref())?;
        if let Some(du) = &settings.du_max {
            if du.len() != m || du.iter().any(|v| v.is_nan() || *v < 0.0) {
                return Err(Error::value(
                    "du_max",
                    format!("expected {m} values >= 0, got {du:?}"),
                ));
            }
        }
        let (y_min, y_max) = match (&settings.y_min, &settings.y_max) {
            (None, None) => (vec![f64::NEG_INFINITY; q], vec![f64::INFINITY; q]),
            (lo, hi) => {
                let lo = lo.clone().unwrap_or_else(|| vec![f64::NEG_INFINITY; q]);
                let hi = hi.clone().unwrap_or_else(|| vec![f64::INFINITY; q]);
                if lo.len() != q
                    || hi.len() != q
                    || (0..q).any(|i| lo[i].is_nan() || hi[i].is_nan() || lo[i] > hi[i])
                {
                    return Err(Error::value(
                        "y_min",
                        format!("expected {q} soft bounds with y_min <= y_max"),
                    ));
                }
                (lo, hi)
            }
        };
        if !(settings.slack_weight.is_finite() && settings.slack_weight > 0.0) {
            return Err(Error::value("slack_weight", "must be finite and > 0"));
        }
        match &reference {
            Reference::Fixed(r) if r.len() != q => {
                return Err(Error::value(
                    "reference",
                    format!("expected {q} outputs, got {}", r.len()),
                ))
            }
            Reference::Fixed(r) if r.iter().any(|v| !v.is_finite()) => {
                return Err(Error::value("reference", "must be finite"))
            }
            Reference::Trajectory(r) => check_rows("reference", r, q)?,
            Reference::Fixed(_) => {}
        }
        let mut q_bar = DMatrix::zeros(n_steps * q, n_steps * q);
        let mut r_bar = DMatrix::zeros(n_steps * m, n_steps * m);
        for k in 0..n_steps {
            let w = if k + 1 == n_steps { &p_w } else { &q_w };
            q_bar.view_mut((k * q, k * q), (q, q)).copy_from(w);
            r_bar.view_mut((k * m, k * m), (m, m)).copy_from(&r_w);
        }
        let soft: Vec<usize> = (0..q)
            .filter(|i| y_min[*i].is_finite() || y_max[*i].is_finite())
            .collect();
        let mut rows = Vec::new();
        for step in 0..n_steps {
            for j in 0..m {
                for upper in [false, true] {
                    let bound = if upper { u_max[j] } else { u_min[j] };
                    if bound.is_finite() {
                        rows.push(RowKind {
                            step,
                            what: RowWhat::Input { j, upper },
                        });
                    }
                }
            }
            if let Some(du) = &settings.du_max {
                for (j, d) in du.iter().enumerate() {
                    if d.is_finite() {
                        for upper in [false, true] {
                            rows.push(RowKind {
                                step,
                                what: RowWhat::Rate { j, upper },
                            });
                        }
                    }
                }
            }
            for (slack, &i) in soft.iter().enumerate() {
                for upper in [false, true] {
                    let bound = if upper { y_max[i] } else { y_min[i] };
                    if bound.is_finite() {
                        rows.push(RowKind {
                            step,
                            what: RowWhat::Output { i, slack, upper },
                        });
                    }
                }
            }
        }
        for slack in 0..soft.len() {
            rows.push(RowKind {
                step: n_steps,
                what: RowWhat::Slack { slack },
            });
        }
        let shift = rows
            .iter()
            .enumerate()
            .map(|(i, kind)| match kind.what {
                RowWhat::Slack { .. } => Some(i), // the slacks' rows belong to no step
                _ if kind.step == 0 => None,
                what => rows.iter().position(|r| {
                    *r == RowKind {
                        step: kind.step - 1,
                        what,
                    }
                }),
            })
            .collect();
        Ok(Self {
            settings: MpcSettings {
                y_min: Some(y_min),
                y_max: Some(y_max),
                ..settings
            },
            m,
            q,
            q_bar,
            r_bar,
            soft,
            rows,
            shift,
            u_min,
            u_max,
            reference,
        })
    }

    pub(super) fn n_u(&self) -> usize {
        self.settings.horizon * self.m
    }

    pub(super) fn n_vars(&self) -> usize {
        self.n_u() + self.soft.len()
    }

    /// The stacked reference r₁ … r_N seen at loop step `step`.
    #[cfg(test)]
    pub(super) fn references(&self, step: usize) -> DVector<f64> {
        let mut r = DVector::zeros(0);
        self.references_into(step, &mut r);
        r
    }

    /// [`Problem::references`] into `r`.
    fn references_into(&self, step: usize, r: &mut DVector<f64>) {
        let (q, n_steps) = (self.q, self.settings.horizon);
        fit_vector(r, n_steps * q);
        for k in 0..n_steps {
            let row: &[f64] = match &self.reference {
                Reference::Fixed(v) => v,
                Reference::Trajectory(v) => row_at(v, q, step + k + 1),
            };
            r.rows_mut(k * q, q).copy_from_slice(row);
        }
    }

    /// The stacked input references u_ref,₀ … u_ref,N−1 seen at loop step `step`, into `u`.
    pub(super) fn input_references_into(&self, step: usize, u: &mut DVector<f64>) {
        let (m, n_steps) = (self.m, self.settings.horizon);
        fit_vector(u, n_steps * m);
        for k in 0..n_steps {
            let row = match &self.settings.u_path {
                Some(path) => row_at(path, m, step + k),
                None => &self.settings.u_ref,
            };
            u.rows_mut(k * m, m).copy_from_slice(row);
        }
    }

    /// The QP of the prediction Ψ, Θ, Ξ.
    ///
    /// # Errors
    /// [`Error::Value`] if the Hessian is not positive definite (it is whenever R is).
    pub(super) fn condense(
        &self,
        psi: DMatrix<f64>,
        theta: DMatrix<f64>,
        xi: DVector<f64>,
    ) -> Result<Qp> {
        let (n_u, n_vars, q) = (self.n_u(), self.n_vars(), self.q);
        // ΘᵀQ̄ block by block: Q̄ is block diagonal.
        let mut theta_t_q = DMatrix::zeros(n_u, theta.nrows());
        for k in 0..self.settings.horizon {
            let block = self.q_bar.view((k * q, k * q), (q, q));
            theta_t_q
                .view_mut((0, k * q), (n_u, q))
                .copy_from(&(theta.rows(k * q, q).transpose() * block));
        }
        let theta_t_q_psi = &theta_t_q * &psi;
        let mut hessian = DMatrix::zeros(n_vars, n_vars);
        hessian
            .view_mut((0, 0), (n_u, n_u))
            .copy_from(&(&theta_t_q * &theta + &self.r_bar));
        for s in 0..self.soft.len() {
            hessian[(n_u + s, n_u + s)] = self.settings.slack_weight;
        }
        // Symmetrise against rounding before the Cholesky factorisation.
        let hessian = (&hessian + hessian.transpose()) * 0.5;
        let factor = QpFactor::new(&hessian)?;
        let m = self.m;
        let mut constraints = DMatrix::zeros(self.rows.len(), n_vars);
        for (row, kind) in self.rows.iter().enumerate() {
            let k = kind.step;
            match kind.what {
                RowWhat::Input { j, upper } => {
                    constraints[(row, k * m + j)] = if upper { -1.0 } else { 1.0 }
                }
                RowWhat::Rate { j, upper } => {
                    let sign = if upper { -1.0 } else { 1.0 };
                    constraints[(row, k * m + j)] = sign;
                    if k > 0 {
                        constraints[(row, (k - 1) * m + j)] = -sign;
                    }
                }
                RowWhat::Output { i, slack, upper } => {
                    let sign = if upper { -1.0 } else { 1.0 };
                    for col in 0..n_u {
                        constraints[(row, col)] = sign * theta[(k * q + i, col)];
                    }
                    constraints[(row, n_u + slack)] = 1.0;
                }
                RowWhat::Slack { slack } => constraints[(row, n_u + slack)] = 1.0,
            }
        }
        Ok(Qp {
            factor,
            theta_t_q,
            theta_t_q_psi,
            psi,
            theta,
            xi,
            constraints_t: constraints.transpose(),
        })
    }

    /// The plan of `qp` from predictor state `z0` at loop step `step` after input `u_prev`,
    /// warm-started from `warm` (rows of the previous step's plan), in `ws`: then
    /// [`MpcWorkspace::plan`] holds the inputs U `(N m)` and its QP the active rows; or why the QP
    /// gave none.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn plan_in(
        &self,
        qp: &Qp,
        z0: &[f64],
        step: usize,
        u_prev: &[f64],
        warm: &[usize],
        ws: &mut MpcWorkspace,
    ) -> std::result::Result<(), SolverFailure> {
        let (n_u, q) = (self.n_u(), self.q);
        let MpcWorkspace {
            z0: z,
            free,
            refs,
            u_refs,
            g,
            b,
            qp: qp_ws,
        } = ws;
        fit_vector(z, z0.len());
        z.copy_from_slice(z0);
        fit_vector(free, qp.xi.len());
        // Outputs under U = 0: Ψ z₀ + Ξ.
        free.copy_from(&qp.xi);
        free.gemv(1.0, &qp.psi, z, 1.0);
        self.references_into(step, refs);
        self.input_references_into(step, u_refs);
        fit_vector(g, self.n_vars());
        {
            // g_U = ΘᵀQ̄Ψ z₀ + ΘᵀQ̄ (Ξ − R) − R̄ U_ref.
            let mut g_u = g.rows_mut(0, n_u);
            g_u.gemv(1.0, &qp.theta_t_q_psi, z, 0.0);
            *refs -= &qp.xi;
            g_u.gemv(-1.0, &qp.theta_t_q, refs, 1.0);
            g_u.gemv(-1.0, &self.r_bar, u_refs, 1.0);
        }
        for s in 0..self.soft.len() {
            g[n_u + s] = 0.5 * self.settings.slack_weight; // ½ρ(s² + s), the cost's half
        }
        let du = self.settings.du_max.as_deref();
        let (y_min, y_max) = (
            self.settings.y_min.as_deref().unwrap_or(&[]),
            self.settings.y_max.as_deref().unwrap_or(&[]),
        );
        fit_vector(b, self.rows.len());
        for (bi, kind) in b.iter_mut().zip(&self.rows) {
            *bi = match kind.what {
                RowWhat::Input { j, upper } => {
                    if upper {
                        -self.u_max[j]
                    } else {
                        self.u_min[j]
                    }
                }
                RowWhat::Rate { j, upper } => {
                    let d = du.map_or(f64::INFINITY, |d| d[j]);
                    let prev = if kind.step == 0 { u_prev[j] } else { 0.0 };
                    if upper {
                        -prev - d
                    } else {
                        prev - d
                    }
                }
                RowWhat::Output { i, upper, .. } => {
                    let y = free[kind.step * q + i];
                    if upper {
                        y - y_max[i]
                    } else {
                        y_min[i] - y
                    }
                }
                RowWhat::Slack { .. } => 0.0,
            };
        }
        if g.iter().any(|v| !v.is_finite()) || b.iter().any(|v| v.is_nan() || *v == f64::INFINITY) {
            // A prediction that overflowed (b's −inf rows are unbounded sides, not overflow).
            return Err(SolverFailure::NonFinite);
        }
        solve_in(
            &qp.factor,
            g,
            &qp.constraints_t,
            b,
            warm,
            self.settings.max_iterations,
            qp_ws,
        )
        // The problem builds g, A and b for its own factor: a size mismatch would be this code's.
        .expect("the QP's sizes are the problem's own")
        .map_err(|failure| match failure {
            QpFailure::IterationLimit => SolverFailure::IterationLimit,
            QpFailure::Infeasible => SolverFailure::Infeasible,
        })?;
        if ws.plan(n_u).iter().any(|v| !v.is_finite()) {
            return Err(SolverFailure::NonFinite);
        }
        Ok(())
    }

    /// [`Problem::plan_in`] in a workspace of its own: the plan U `(N m)` and the active rows.
    pub(super) fn plan(
        &self,
        qp: &Qp,
        z0: &[f64],
        step: usize,
        u_prev: &[f64],
        warm: &[usize],
    ) -> std::result::Result<(DVector<f64>, Vec<usize>), SolverFailure> {
        let mut ws = MpcWorkspace::default();
        self.plan_in(qp, z0, step, u_prev, warm, &mut ws)?;
        Ok((
            DVector::from_column_slice(ws.plan(self.n_u())),
            ws.qp.active().to_vec(),
        ))
    }

    /// The previous plan's active rows moved one step earlier (rows of step 0 leave; the slacks'
    /// rows stay): the warm start of the next step.
    pub(super) fn shifted_into(&self, active: &[usize], warm: &mut Vec<usize>) {
        warm.clear();
        warm.extend(active.iter().filter_map(|&row| self.shift[row]));
    }
}
