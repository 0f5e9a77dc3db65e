//! Model predictive control on a linear predictor, condensed into one dense QP per step.
//!
//! The predictor is z⁺ = A z + B u + c with output y = C z + y₀; over a horizon of N steps the
//! controller minimises
//!
//! Σₖ₌₁ᴺ (yₖ − rₖ)ᵀ Qₖ (yₖ − rₖ) + Σₖ₌₀ᴺ⁻¹ (uₖ − u_ref)ᵀ R (uₖ − u_ref) + ρ Σᵢ (sᵢ² + sᵢ),
//!
//! with Qₖ = Q and Q_N the terminal weight, subject to hard input bounds u_min ≤ uₖ ≤ u_max,
//! optional rate bounds |uₖ − uₖ₋₁| ≤ du_max (u₋₁ the input applied last), and soft output bounds
//! y_min − s ≤ yₖ ≤ y_max + s with one slack sᵢ ≥ 0 per bounded output, so the QP is always
//! feasible. Condensing eliminates the states: Y = Ψ z₀ + Θ U + Ξ, so the Hessian (ΘᵀQ̄Θ + R̄ for
//! U, ρ I for the slacks) is fixed and factorised once; each step only forms the linear term and
//! the bounds from z₀, the reference and u₋₁ and solves the QP ([`crate::qp`]), warm-started from
//! the previous step's active set shifted by one step. The first input is applied (receding
//! horizon). [`MpcLaw`] is this controller as a [`FeedbackLaw`].

use nalgebra::{DMatrix, DVector};

use crate::error::{Error, Result};
use crate::integrate::rk4_step;
use crate::koopman::KoopmanModel;
use crate::law::{input_bounds, Block, FeedbackLaw, SolverFailure, SolverFailures};
use crate::qp::{solve, QpFactor, QpFailure};
use crate::systems::AnySystem;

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
struct RowKind {
    step: usize,
    what: RowWhat,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RowWhat {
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
struct Problem {
    /// With `y_min`/`y_max` filled in (±inf where an output is unbounded).
    settings: MpcSettings,
    m: usize,
    q: usize,
    /// Q̄ `(N q, N q)` (Q, the terminal weight last) and R̄ `(N m, N m)`.
    q_bar: DMatrix<f64>,
    r_bar: DMatrix<f64>,
    /// The outputs with a soft bound, one slack each.
    soft: Vec<usize>,
    rows: Vec<RowKind>,
    /// Per row, the same row one horizon step earlier (None for step 0): the warm start's shift.
    shift: Vec<Option<usize>>,
    u_min: Vec<f64>,
    u_max: Vec<f64>,
    reference: Reference,
}

/// The QP of one prediction Y = Ψ z₀ + Θ U + Ξ: fixed for a time-invariant predictor, formed at
/// every step for a time-varying one.
#[derive(Debug, Clone)]
struct Qp {
    factor: QpFactor,
    /// ΘᵀQ̄ `(N m, N q)` and ΘᵀQ̄Ψ `(N m, p)`.
    theta_t_q: DMatrix<f64>,
    theta_t_q_psi: DMatrix<f64>,
    /// Ψ `(N q, p)`, Θ `(N q, N m)` and Ξ `(N q)`.
    psi: DMatrix<f64>,
    theta: DMatrix<f64>,
    xi: DVector<f64>,
    constraints: DMatrix<f64>,
}

fn matrix(what: &'static str, data: &[f64], rows: usize, cols: usize) -> Result<DMatrix<f64>> {
    if data.len() != rows * cols || data.iter().any(|v| !v.is_finite()) {
        return Err(Error::value(
            what,
            format!("expected {rows}×{cols} finite values, got {}", data.len()),
        ));
    }
    Ok(DMatrix::from_row_slice(rows, cols, data))
}

fn symmetric_psd(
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
fn check_rows(what: &'static str, rows: &[f64], width: usize) -> Result<()> {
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
fn row_at(rows: &[f64], width: usize, i: usize) -> &[f64] {
    let i = i.min(rows.len() / width - 1);
    &rows[i * width..(i + 1) * width]
}

impl Problem {
    /// # Errors
    /// As [`CondensedMpc::new`].
    fn new(settings: MpcSettings, reference: Reference, m: usize, q: usize) -> Result<Self> {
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
                return Err(Error::value("du_max", format!("expected {m} values >= 0")));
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

    fn n_u(&self) -> usize {
        self.settings.horizon * self.m
    }

    fn n_vars(&self) -> usize {
        self.n_u() + self.soft.len()
    }

    /// The stacked reference r₁ … r_N seen at loop step `step`.
    fn references(&self, step: usize) -> DVector<f64> {
        let (q, n_steps) = (self.q, self.settings.horizon);
        let mut r = DVector::zeros(n_steps * q);
        for k in 0..n_steps {
            let row: &[f64] = match &self.reference {
                Reference::Fixed(v) => v,
                Reference::Trajectory(v) => row_at(v, q, step + k + 1),
            };
            r.rows_mut(k * q, q).copy_from_slice(row);
        }
        r
    }

    /// The stacked input references u_ref,₀ … u_ref,N−1 seen at loop step `step`.
    fn input_references(&self, step: usize) -> DVector<f64> {
        let (m, n_steps) = (self.m, self.settings.horizon);
        let mut u = DVector::zeros(n_steps * m);
        for k in 0..n_steps {
            let row = match &self.settings.u_path {
                Some(path) => row_at(path, m, step + k),
                None => &self.settings.u_ref,
            };
            u.rows_mut(k * m, m).copy_from_slice(row);
        }
        u
    }

    /// The QP of the prediction Ψ, Θ, Ξ.
    ///
    /// # Errors
    /// [`Error::Value`] if the Hessian is not positive definite (it is whenever R is).
    fn condense(&self, psi: DMatrix<f64>, theta: DMatrix<f64>, xi: DVector<f64>) -> Result<Qp> {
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
            constraints,
        })
    }

    /// The plan of `qp` from predictor state `z0` at loop step `step` after input `u_prev`: the
    /// inputs U `(N m)` and the QP's active rows, warm-started from `warm` (rows of the previous
    /// step's plan), or why the QP gave none.
    fn plan(
        &self,
        qp: &Qp,
        z0: &[f64],
        step: usize,
        u_prev: &[f64],
        warm: &[usize],
    ) -> std::result::Result<(DVector<f64>, Vec<usize>), SolverFailure> {
        let (n_u, q) = (self.n_u(), self.q);
        let z0 = DVector::from_column_slice(z0);
        let free = &qp.psi * &z0 + &qp.xi; // outputs under U = 0
        let mut g = DVector::zeros(self.n_vars());
        let refs = self.references(step);
        g.rows_mut(0, n_u).copy_from(
            &(&qp.theta_t_q_psi * &z0 + &qp.theta_t_q * (&qp.xi - &refs)
                - &self.r_bar * self.input_references(step)),
        );
        for s in 0..self.soft.len() {
            g[n_u + s] = 0.5 * self.settings.slack_weight; // ½ρ(s² + s), the cost's half
        }
        let du = self.settings.du_max.as_deref();
        let (y_min, y_max) = (
            self.settings.y_min.as_deref().unwrap_or(&[]),
            self.settings.y_max.as_deref().unwrap_or(&[]),
        );
        let b = DVector::from_iterator(
            self.rows.len(),
            self.rows.iter().map(|kind| match kind.what {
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
            }),
        );
        if g.iter().any(|v| !v.is_finite()) || b.iter().any(|v| v.is_nan() || *v == f64::INFINITY) {
            // A prediction that overflowed (b's −inf rows are unbounded sides, not overflow).
            return Err(SolverFailure::NonFinite);
        }
        let solution = solve(
            &qp.factor,
            &g,
            &qp.constraints,
            &b,
            warm,
            self.settings.max_iterations,
        )
        // The problem builds g, A and b for its own factor: a size mismatch would be this code's.
        .expect("the QP's sizes are the problem's own")
        .map_err(|failure| match failure {
            QpFailure::IterationLimit => SolverFailure::IterationLimit,
            QpFailure::Infeasible => SolverFailure::Infeasible,
        })?;
        let plan = solution.x.rows(0, n_u).into_owned();
        if plan.iter().any(|v| !v.is_finite()) {
            return Err(SolverFailure::NonFinite);
        }
        Ok((plan, solution.active))
    }

    /// The previous plan's active rows moved one step earlier (rows of step 0 leave; the slacks'
    /// rows stay): the warm start of the next step.
    fn shifted(&self, active: &[usize]) -> Vec<usize> {
        active.iter().filter_map(|&row| self.shift[row]).collect()
    }
}

/// The condensed problem of an MPC on one time-invariant predictor: the Hessian is factorised
/// once, each step forms only the linear term and the bounds.
#[derive(Debug, Clone)]
pub struct CondensedMpc {
    predictor: Predictor,
    problem: Problem,
    qp: Qp,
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

    /// The predicted outputs Y `(N q)` of a plan from `z0`.
    pub fn predicted_outputs(&self, z0: &[f64], u: &DVector<f64>) -> DVector<f64> {
        &self.qp.psi * DVector::from_column_slice(z0) + &self.qp.theta * u + &self.qp.xi
    }
}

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
            } => {
                let n = x.len();
                // x has n_states entries by construction: the loops check the law's sizes.
                let (z, jac) = model.lift_jacobian(x).expect("state of the model's size");
                let next = k_state * DVector::from_column_slice(&z)
                    + b_state * DVector::from_column_slice(u)
                    + DVector::from_column_slice(model.x_eq());
                let a = k_state * DMatrix::from_row_slice(z.len(), n, &jac);
                (next, a, b_state.clone())
            }
            Self::Plant { system, dt } => {
                let (n, m) = (x.len(), u.len());
                let next = DVector::from_vec(Self::plant_step(system, *dt, x, u));
                let mut a = DMatrix::zeros(n, n);
                let mut b = DMatrix::zeros(n, m);
                // Central differences: truncation O(h²), rounding O(ε/h), both ≲ 1e-9 here.
                let column = |v: &[f64], i: usize, on_x: bool| {
                    let h = 1e-6 * (1.0 + v[i].abs());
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
    model: StepModel,
    problem: Problem,
    linearisation: Linearisation,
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
        self.problem.input_references(0).as_slice().to_vec()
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
        self.problem.plan(&qp, &[], step, u_prev, warm)
    }
}

/// What an [`MpcLaw`] keeps for one trajectory between steps.
#[derive(Debug, Clone, Default)]
pub struct MpcMemory {
    active: Vec<usize>,
    u_prev: Vec<f64>,
    /// The last plan (N m), the time-varying MPC's next nominal once shifted.
    plan: Vec<f64>,
    /// The steps whose solve failed.
    failures: SolverFailures,
}

/// The controller behind an [`MpcLaw`].
#[derive(Debug, Clone)]
enum Engine {
    Fixed(Box<CondensedMpc>),
    TimeVarying(Box<LtvMpc>),
}

/// The MPC as a feedback law for a model with `n_states` states and `n_lifted` lifted states.
#[derive(Debug, Clone)]
pub struct MpcLaw {
    engine: Engine,
    n_states: usize,
    n_lifted: usize,
    /// u₋₁ of a run's first step (rate bounds).
    u_start: Vec<f64>,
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

    /// One lane's step: the plan from `x` (measured) and `z` (its lifting).
    fn plan_lane(
        &self,
        lane: &MpcMemory,
        step: usize,
        x: &[f64],
        z: &[f64],
    ) -> std::result::Result<(DVector<f64>, Vec<usize>), SolverFailure> {
        let warm = self.problem().shifted(&lane.active);
        match &self.engine {
            Engine::Fixed(mpc) => {
                let z0 = match mpc.predictor.state {
                    PredictorState::Lifted => z,
                    PredictorState::Measured => x,
                };
                mpc.plan(z0, step, &lane.u_prev, &warm)
            }
            Engine::TimeVarying(mpc) => {
                let m = self.u_start.len();
                let nominal = if lane.plan.is_empty() {
                    mpc.first_nominal()
                } else {
                    // The previous plan one step on, its last input held.
                    let mut shifted = lane.plan[m..].to_vec();
                    shifted.extend_from_within(shifted.len() - m..);
                    shifted
                };
                mpc.plan(x, step, &lane.u_prev, &nominal, &warm)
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
                active: vec![],
                u_prev: self.u_start.clone(),
                plan: vec![],
                failures: SolverFailures::default(),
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
        for l in 0..L.min(block.lanes) {
            let xl: Vec<f64> = (0..self.n_states).map(|i| x[i][l]).collect();
            let zl: Vec<f64> = (0..self.n_lifted).map(|i| z[i][l]).collect();
            let lane = &mut memory[l];
            let input: Vec<f64> = match self.plan_lane(lane, step, &xl, &zl) {
                Ok((plan, active)) => {
                    lane.active = active;
                    lane.plan = plan.as_slice().to_vec();
                    (0..m)
                        .map(|j| plan[j].clamp(problem.u_min[j], problem.u_max[j]))
                        .collect()
                }
                // No plan: counted (unless the loop's state itself diverged, which the loop
                // reports), and the last input (u_start at a run's first step) held, within the
                // input bounds (an applied input outside them is not repeated).
                Err(failure) => {
                    if xl.iter().all(|v| v.is_finite()) {
                        lane.failures.count(failure);
                    }
                    lane.active.clear();
                    lane.plan.clear();
                    (0..m)
                        .map(|j| lane.u_prev[j].clamp(problem.u_min[j], problem.u_max[j]))
                        .collect()
                }
            };
            for j in 0..m {
                u[j][l] = input[j];
            }
            lane.u_prev = input;
        }
        for l in block.lanes.min(L)..L {
            for j in 0..m {
                u[j][l] = u[j][0];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::koopman::Lifting;
    use crate::layers::{Activation, Dense, Mlp};
    use crate::systems::Duffing;

    fn settings(horizon: usize, q: usize, m: usize) -> MpcSettings {
        let eye = |k: usize| DMatrix::<f64>::identity(k, k).as_slice().to_vec();
        MpcSettings {
            horizon,
            q: eye(q),
            r: eye(m).iter().map(|v| 0.5 * v).collect(),
            terminal: eye(q),
            u_ref: vec![0.0; m],
            u_path: None,
            u_min: None,
            u_max: None,
            du_max: None,
            y_min: None,
            y_max: None,
            slack_weight: 1e4,
            max_iterations: 500,
        }
    }

    fn row_major(m: &DMatrix<f64>) -> Vec<f64> {
        m.transpose().as_slice().to_vec()
    }

    /// A damped oscillator with a drift and two outputs.
    fn predictor() -> Predictor {
        let a = DMatrix::from_row_slice(3, 3, &[1.0, 0.1, 0.0, -0.2, 0.97, 0.05, 0.0, 0.0, 0.9]);
        let b = DMatrix::from_row_slice(3, 1, &[0.0, 0.1, 0.05]);
        let c = DMatrix::from_row_slice(2, 3, &[1.0, 0.0, 0.0, 0.0, 0.5, 1.0]);
        Predictor {
            a: row_major(&a),
            b: row_major(&b),
            c: vec![0.01, -0.02, 0.0],
            output: row_major(&c),
            output_offset: vec![0.3, -0.1],
            sizes: (3, 1, 2),
            state: PredictorState::Measured,
        }
    }

    #[test]
    fn the_condensed_prediction_is_the_simulated_one() {
        let pr = predictor();
        let mpc = CondensedMpc::new(
            pr.clone(),
            settings(7, 2, 1),
            Reference::Fixed(vec![0.0; 2]),
        )
        .unwrap();
        let (a, b, c) = (
            DMatrix::from_row_slice(3, 3, &pr.a),
            DMatrix::from_row_slice(3, 1, &pr.b),
            DMatrix::from_row_slice(2, 3, &pr.output),
        );
        let u = DVector::from_fn(7, |k, _| (k as f64 * 0.7).sin());
        let z0 = [0.4, -0.3, 0.2];
        let want_all = mpc.predicted_outputs(&z0, &u);
        let mut z = DVector::from_column_slice(&z0);
        for k in 0..7 {
            z = &a * &z + &b * u[k] + DVector::from_column_slice(&pr.c);
            let y = &c * &z + DVector::from_column_slice(&pr.output_offset);
            assert!((y - want_all.rows(2 * k, 2)).amax() < 1e-13, "step {k}");
        }
    }

    #[test]
    fn without_bounds_and_with_the_riccati_terminal_weight_it_is_lqr() {
        // Output = state, no drift: the first input of every horizon is the LQR input −G z₀.
        let mut pr = predictor();
        pr.output = row_major(&DMatrix::identity(3, 3));
        pr.output_offset = vec![0.0; 3];
        pr.c = vec![0.0; 3];
        pr.sizes = (3, 1, 3);
        let (a, b) = (
            DMatrix::from_row_slice(3, 3, &pr.a),
            DMatrix::from_row_slice(3, 1, &pr.b),
        );
        let (q, r) = (
            DMatrix::<f64>::identity(3, 3),
            DMatrix::from_element(1, 1, 0.5),
        );
        let mut p = q.clone();
        for _ in 0..20_000 {
            let gain =
                (&r + b.transpose() * &p * &b).try_inverse().unwrap() * b.transpose() * &p * &a;
            p = &q + a.transpose() * &p * &a - a.transpose() * &p * &b * &gain;
        }
        let gain = (&r + b.transpose() * &p * &b).try_inverse().unwrap() * b.transpose() * &p * &a;
        for horizon in [1, 5, 30] {
            let mut s = settings(horizon, 3, 1);
            s.terminal = row_major(&p);
            let mpc = CondensedMpc::new(pr.clone(), s, Reference::Fixed(vec![0.0; 3])).unwrap();
            let z0 = [0.5, -0.2, 0.1];
            let (plan, active) = mpc.plan(&z0, 0, &[0.0], &[]).unwrap();
            let want = -(&gain * DVector::from_column_slice(&z0))[0];
            assert!(
                (plan[0] - want).abs() < 1e-9,
                "horizon {horizon}: {} against {want}",
                plan[0]
            );
            assert!(active.is_empty());
        }
    }

    #[test]
    fn input_rate_and_soft_output_bounds_hold() {
        let mut s = settings(10, 2, 1);
        s.u_min = Some(vec![-0.2]);
        s.u_max = Some(vec![0.3]);
        s.du_max = Some(vec![0.05]);
        // An output bound the inputs cannot keep at once: the slack takes the rest, no failure.
        s.y_min = Some(vec![-0.05, f64::NEG_INFINITY]);
        s.y_max = Some(vec![0.05, f64::INFINITY]);
        let mpc = CondensedMpc::new(predictor(), s, Reference::Fixed(vec![1.0, 0.0])).unwrap();
        let (plan, _) = mpc.plan(&[0.4, 0.0, 0.0], 0, &[0.1], &[]).unwrap();
        let mut prev = 0.1;
        for k in 0..10 {
            assert!(
                plan[k] >= -0.2 - 1e-12 && plan[k] <= 0.3 + 1e-12,
                "u[{k}] = {}",
                plan[k]
            );
            assert!((plan[k] - prev).abs() <= 0.05 + 1e-12, "step {k}");
            prev = plan[k];
        }
        // Feasible output bounds are kept exactly (the slack's linear penalty makes it exact):
        // from the origin, with no output offset, tracking 1.0 within y₀ ≤ 0.05.
        let mut s = settings(10, 2, 1);
        s.y_max = Some(vec![0.05, f64::INFINITY]);
        let mut pr = predictor();
        pr.output_offset = vec![0.0, 0.0];
        let mpc = CondensedMpc::new(pr, s, Reference::Fixed(vec![1.0, 0.0])).unwrap();
        let (plan, _) = mpc.plan(&[0.0, 0.0, 0.0], 0, &[0.0], &[]).unwrap();
        let y = mpc.predicted_outputs(&[0.0, 0.0, 0.0], &plan);
        for k in 0..10 {
            assert!(y[2 * k] <= 0.05 + 1e-6, "y[{k}] = {}", y[2 * k]);
        }
    }

    #[test]
    fn a_trajectory_reference_is_read_ahead_and_held_at_its_end() {
        let rows = vec![0.0, 0.0, 1.0, 0.0, 2.0, 0.0];
        let mpc =
            CondensedMpc::new(predictor(), settings(3, 2, 1), Reference::Trajectory(rows)).unwrap();
        let r = mpc.problem.references(0);
        assert_eq!(r.as_slice(), &[1.0, 0.0, 2.0, 0.0, 2.0, 0.0]);
        assert_eq!(
            mpc.problem.references(5).as_slice(),
            &[2.0, 0.0, 2.0, 0.0, 2.0, 0.0]
        );
    }

    #[test]
    fn bad_settings_are_named() {
        let name = |s: MpcSettings, r: Reference| match CondensedMpc::new(predictor(), s, r) {
            Err(Error::Value { what, .. }) => what,
            other => panic!("expected an error, got {other:?}"),
        };
        let fixed = || Reference::Fixed(vec![0.0; 2]);
        assert_eq!(name(settings(0, 2, 1), fixed()), "horizon");
        let mut s = settings(3, 2, 1);
        s.u_min = Some(vec![1.0]);
        s.u_max = Some(vec![0.0]);
        assert_eq!(name(s, fixed()), "u_min");
        assert_eq!(
            name(settings(3, 2, 1), Reference::Fixed(vec![0.0; 3])),
            "reference"
        );
        let mut s = settings(3, 2, 1);
        s.r = vec![-1.0];
        assert_eq!(name(s, fixed()), "R");
    }

    fn linear_model(pr: &Predictor) -> KoopmanModel {
        let (p, m, _) = pr.sizes;
        KoopmanModel::new(
            Lifting::Linear,
            &pr.a,
            &[p, p],
            &pr.b,
            &[p, m],
            &vec![0.0; p],
            &vec![0.0; p],
            &vec![1.0; p],
        )
        .unwrap()
    }

    #[test]
    fn the_time_varying_mpc_of_a_linear_model_is_the_linear_mpc() {
        let mut pr = predictor();
        pr.c = vec![0.0; 3];
        pr.output = row_major(&DMatrix::identity(3, 3));
        pr.output_offset = vec![0.0; 3];
        pr.sizes = (3, 1, 3);
        let mut s = settings(12, 3, 1);
        s.u_min = Some(vec![-0.3]);
        s.u_max = Some(vec![0.3]);
        s.du_max = Some(vec![0.1]);
        s.y_max = Some(vec![0.45, f64::INFINITY, f64::INFINITY]);
        s.u_path = Some(vec![0.1, 0.0, -0.1]);
        let reference = Reference::Trajectory(vec![0.5, 0.0, 0.0, 0.8, 0.1, 0.0]);
        let fixed = CondensedMpc::new(pr.clone(), s.clone(), reference.clone()).unwrap();
        let model = linear_model(&pr);
        let ltv = LtvMpc::new(
            StepModel::corrected(&model).unwrap(),
            s.clone(),
            reference.clone(),
            Linearisation::AlongPlan,
        )
        .unwrap();
        let z0 = [0.4, -0.3, 0.2];
        let (want, active) = fixed.plan(&z0, 1, &[0.05], &[]).unwrap();
        assert!(!active.is_empty(), "the bounds should bind");
        // Any nominal: the linearisation of a linear map is the map.
        let nominal: Vec<f64> = (0..12_u32).map(|k| f64::from(k).sin() * 0.2).collect();
        let (got, _) = ltv.plan(&z0, 1, &[0.05], &nominal, &[]).unwrap();
        assert!((&got - &want).amax() < 1e-9, "{got} against {want}");
        let local = LtvMpc::new(
            StepModel::corrected(&model).unwrap(),
            s,
            reference,
            Linearisation::AtCurrent,
        )
        .unwrap();
        let (got, _) = local.plan(&z0, 1, &[0.05], &nominal, &[]).unwrap();
        assert!((&got - &want).amax() < 1e-9, "{got} against {want}");
    }

    #[test]
    fn the_corrected_linearisation_is_the_derivative_of_the_step() {
        let net = Mlp::new(
            "psi",
            vec![
                Dense::new(
                    "l0",
                    &[0.9, -0.4, 0.3, 1.1, -0.7, 0.2],
                    &[3, 2],
                    &[0.1, 0.0, -0.2],
                )
                .unwrap(),
                Dense::new(
                    "l1",
                    &[0.5, -0.3, 0.8, 0.2, 0.6, -0.9],
                    &[2, 3],
                    &[0.0, 0.1],
                )
                .unwrap(),
            ],
            Activation::Tanh,
        )
        .unwrap();
        let k: Vec<f64> = (0..16_u32)
            .map(|i| 0.3 * (f64::from(i) * 0.7).sin())
            .collect();
        let model = KoopmanModel::new(
            Lifting::Rldk {
                psi: vec![net],
                fixed: None,
            },
            &k,
            &[4, 4],
            &[0.0, 0.1, 0.2, -0.1],
            &[4, 1],
            &[0.2, -0.1],
            &[0.0, 0.1],
            &[1.2, 0.8],
        )
        .unwrap();
        let step = StepModel::corrected(&model).unwrap();
        let (x, u) = ([0.7, -0.4], [0.3]);
        let (next, a, b) = step.linearise(&x, &u);
        let h = 1e-6;
        for j in 0..2 {
            let (mut hi, mut lo) = (x, x);
            hi[j] += h;
            lo[j] -= h;
            let fd = (step.linearise(&hi, &u).0 - step.linearise(&lo, &u).0) / (2.0 * h);
            assert!((fd - a.column(j)).amax() < 1e-8, "column {j}");
        }
        let fd =
            (step.linearise(&x, &[u[0] + h]).0 - step.linearise(&x, &[u[0] - h]).0) / (2.0 * h);
        assert!((fd - b.column(0)).amax() < 1e-8);
        // The step itself is the model's one-step prediction [K Φ(x) + B u]_state + x_eq.
        let z = model.lift_one(&x).unwrap();
        for i in 0..2 {
            let want: f64 = (0..4).map(|c| k[i * 4 + c] * z[c]).sum::<f64>()
                + [0.0, 0.1][i] * u[0]
                + model.x_eq()[i];
            assert!((next[i] - want).abs() < 1e-14);
        }
    }

    #[test]
    fn the_plant_linearisation_of_a_linear_plant_is_its_rk4_matrix() {
        // Duffing with β = 0: ẋ = M x + N u, whose RK4 step is exactly linear.
        let sys = Duffing::new(2.0, 0.0, 0.3).unwrap();
        let dt = 0.05;
        let step = StepModel::plant(AnySystem::Duffing(sys), dt).unwrap();
        let (_, a, b) = step.linearise(&[0.3, -1.1], &[0.7]);
        let mm = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, -2.0, -0.3]) * dt;
        // A = Σₖ₌₀⁴ (dt M)ᵏ/k!, B = Σₖ₌₁⁴ (dt M)ᵏ⁻¹/k! · dt N
        let nn = DMatrix::from_row_slice(2, 1, &[0.0, dt]);
        let (mut want_a, mut want_b) = (DMatrix::identity(2, 2), DMatrix::zeros(2, 1));
        let mut power = DMatrix::identity(2, 2);
        for k in 1..=4 {
            let factorial = (1..=k).product::<usize>() as f64;
            want_b += &power * &nn / factorial;
            power = &power * &mm;
            want_a += &power / factorial;
        }
        assert!((&a - &want_a).amax() < 1e-9, "{a} against {want_a}");
        assert!((&b - &want_b).amax() < 1e-9, "{b} against {want_b}");
        assert!(StepModel::plant(AnySystem::Duffing(sys), 0.0).is_err());
    }
}
