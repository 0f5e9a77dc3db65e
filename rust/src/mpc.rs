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
use crate::koopman::KoopmanModel;
use crate::law::{input_bounds, Block, FeedbackLaw};
use crate::qp::{solve, QpFactor};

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

/// The condensed problem of an MPC on one predictor.
#[derive(Debug, Clone)]
pub struct CondensedMpc {
    predictor: Predictor,
    settings: MpcSettings,
    n_vars: usize,
    factor: QpFactor,
    /// ΘᵀQ̄ `(N m, N q)` and ΘᵀQ̄Ψ `(N m, p)`.
    theta_t_q: DMatrix<f64>,
    theta_t_q_psi: DMatrix<f64>,
    /// Ψ `(N q, p)`, Θ `(N q, N m)` and Ξ `(N q)`.
    psi: DMatrix<f64>,
    theta: DMatrix<f64>,
    xi: DVector<f64>,
    /// R̄ U_ref `(N m)`.
    r_u_ref: DVector<f64>,
    constraints: DMatrix<f64>,
    rows: Vec<RowKind>,
    /// Per row, the same row one horizon step earlier (None for step 0): the warm start's shift.
    shift: Vec<Option<usize>>,
    u_min: Vec<f64>,
    u_max: Vec<f64>,
    reference: Reference,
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

impl CondensedMpc {
    /// Condenses `predictor` over `settings.horizon` and factorises the Hessian.
    ///
    /// # Errors
    /// [`Error::Value`] naming the setting that is inconsistent (a horizon < 1, weights of the
    /// wrong size or not (semi)definite, bounds with min > max, a reference of the wrong size).
    pub fn new(predictor: Predictor, settings: MpcSettings, reference: Reference) -> Result<Self> {
        let (p, m, q) = predictor.sizes;
        let n_steps = settings.horizon;
        if n_steps == 0 {
            return Err(Error::value("horizon", "must be at least 1"));
        }
        let a = matrix("A", &predictor.a, p, p)?;
        let b = matrix("B", &predictor.b, p, m)?;
        let c = DVector::from_column_slice(&predictor.c);
        let out = matrix("C", &predictor.output, q, p)?;
        if c.len() != p || predictor.output_offset.len() != q {
            return Err(Error::value("predictor", "offsets of the wrong size"));
        }
        let y0 = DVector::from_column_slice(&predictor.output_offset);
        let q_w = symmetric_psd("Q", &settings.q, q, false)?;
        let r_w = symmetric_psd("R", &settings.r, m, true)?;
        let p_w = symmetric_psd("terminal", &settings.terminal, q, false)?;
        if settings.u_ref.len() != m || settings.u_ref.iter().any(|v| !v.is_finite()) {
            return Err(Error::value("u_ref", format!("expected {m} finite values")));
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
            Reference::Trajectory(r) if r.is_empty() || r.len() % q != 0 => {
                return Err(Error::value(
                    "reference",
                    format!("expected rows of {q} outputs, got {} values", r.len()),
                ))
            }
            _ => {}
        }
        if match &reference {
            Reference::Fixed(r) | Reference::Trajectory(r) => r.iter().any(|v| !v.is_finite()),
        } {
            return Err(Error::value("reference", "must be finite"));
        }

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
        let mut q_bar = DMatrix::zeros(n_steps * q, n_steps * q);
        for k in 0..n_steps {
            let w = if k + 1 == n_steps { &p_w } else { &q_w };
            q_bar.view_mut((k * q, k * q), (q, q)).copy_from(w);
        }
        let mut r_bar = DMatrix::zeros(n_steps * m, n_steps * m);
        let mut u_ref = DVector::zeros(n_steps * m);
        for k in 0..n_steps {
            r_bar.view_mut((k * m, k * m), (m, m)).copy_from(&r_w);
            u_ref.rows_mut(k * m, m).copy_from_slice(&settings.u_ref);
        }
        let theta_t_q = theta.transpose() * &q_bar;
        let theta_t_q_psi = &theta_t_q * &psi;
        let soft: Vec<usize> = (0..q)
            .filter(|i| y_min[*i].is_finite() || y_max[*i].is_finite())
            .collect();
        let n_u = n_steps * m;
        let n_vars = n_u + soft.len();
        let mut hessian = DMatrix::zeros(n_vars, n_vars);
        hessian
            .view_mut((0, 0), (n_u, n_u))
            .copy_from(&(&theta_t_q * &theta + &r_bar));
        for s in 0..soft.len() {
            hessian[(n_u + s, n_u + s)] = settings.slack_weight;
        }
        // Symmetrise against rounding before the Cholesky factorisation.
        let hessian = (&hessian + hessian.transpose()) * 0.5;
        let factor = QpFactor::new(&hessian)?;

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
        let mut constraints = DMatrix::zeros(rows.len(), n_vars);
        for (row, kind) in rows.iter().enumerate() {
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
        let settings = MpcSettings {
            y_min: Some(y_min),
            y_max: Some(y_max),
            ..settings
        };
        Ok(Self {
            predictor,
            n_vars,
            factor,
            r_u_ref: &r_bar * &u_ref,
            theta_t_q,
            theta_t_q_psi,
            psi,
            theta,
            xi,
            constraints,
            rows,
            shift,
            u_min,
            u_max,
            reference,
            settings,
        })
    }

    /// The predictor's sizes (p, m, q).
    pub fn sizes(&self) -> (usize, usize, usize) {
        self.predictor.sizes
    }

    /// The stacked reference r₁ … r_N seen at loop step `step`.
    fn references(&self, step: usize) -> DVector<f64> {
        let (_, _, q) = self.predictor.sizes;
        let n_steps = self.settings.horizon;
        let mut r = DVector::zeros(n_steps * q);
        for k in 0..n_steps {
            let row: &[f64] = match &self.reference {
                Reference::Fixed(v) => v,
                Reference::Trajectory(v) => {
                    let rows = v.len() / q;
                    let i = (step + k + 1).min(rows - 1);
                    &v[i * q..(i + 1) * q]
                }
            };
            r.rows_mut(k * q, q).copy_from_slice(row);
        }
        r
    }

    /// The plan from predictor state `z0` at loop step `step` after input `u_prev`: the inputs
    /// U `(N m)` and the QP's active rows, warm-started from `warm` (rows of the previous step's
    /// plan). `None` if the QP failed (the iteration limit).
    pub fn plan(
        &self,
        z0: &[f64],
        step: usize,
        u_prev: &[f64],
        warm: &[usize],
    ) -> Option<(DVector<f64>, Vec<usize>)> {
        let (_, m, q) = self.predictor.sizes;
        let n_u = self.settings.horizon * m;
        let z0 = DVector::from_column_slice(z0);
        let free = &self.psi * &z0 + &self.xi; // outputs under U = 0
        let mut g = DVector::zeros(self.n_vars);
        let refs = self.references(step);
        g.rows_mut(0, n_u).copy_from(
            &(&self.theta_t_q_psi * &z0 + &self.theta_t_q * (&self.xi - &refs) - &self.r_u_ref),
        );
        let soft = self.n_vars - n_u;
        for s in 0..soft {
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
        let solution = solve(
            &self.factor,
            &g,
            &self.constraints,
            &b,
            warm,
            self.settings.max_iterations,
        )
        .ok()?
        .ok()?;
        Some((solution.x.rows(0, n_u).into_owned(), solution.active))
    }

    /// The previous plan's active rows moved one step earlier (rows of step 0 leave; the slacks'
    /// rows stay): the warm start of the next step.
    fn shifted(&self, active: &[usize]) -> Vec<usize> {
        active.iter().filter_map(|&row| self.shift[row]).collect()
    }

    /// The predicted outputs Y `(N q)` of a plan from `z0`.
    pub fn predicted_outputs(&self, z0: &[f64], u: &DVector<f64>) -> DVector<f64> {
        &self.psi * DVector::from_column_slice(z0) + &self.theta * u + &self.xi
    }
}

/// What an [`MpcLaw`] keeps for one trajectory between steps.
#[derive(Debug, Clone, Default)]
pub struct MpcMemory {
    active: Vec<usize>,
    u_prev: Vec<f64>,
}

/// The MPC as a feedback law for a model with `n_states` states and `n_lifted` lifted states.
#[derive(Debug, Clone)]
pub struct MpcLaw {
    mpc: CondensedMpc,
    n_states: usize,
    n_lifted: usize,
    /// u₋₁ of a run's first step (rate bounds).
    u_start: Vec<f64>,
}

impl MpcLaw {
    /// The law of `mpc` for `model` (its predictor state must fit: Φ(x) for a lifted predictor,
    /// x for a measured one); `u_start` is the input before a run's first step.
    ///
    /// # Errors
    /// [`Error::Value`] naming `predictor` or `u_start` if the sizes do not fit.
    pub fn new(mpc: CondensedMpc, model: &KoopmanModel, u_start: Vec<f64>) -> Result<Self> {
        let (p, m, _) = mpc.sizes();
        let want = match mpc.predictor.state {
            PredictorState::Lifted => model.n_lifted(),
            PredictorState::Measured => model.n_states(),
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
        Ok(Self {
            mpc,
            n_states: model.n_states(),
            n_lifted: model.n_lifted(),
            u_start,
        })
    }
}

impl FeedbackLaw for MpcLaw {
    type Memory = Vec<MpcMemory>;

    fn sizes(&self) -> (usize, usize, usize) {
        (self.n_states, self.n_lifted, self.mpc.sizes().1)
    }

    fn memory(&self, block: Block) -> Vec<MpcMemory> {
        (0..block.lanes)
            .map(|_| MpcMemory {
                active: vec![],
                u_prev: self.u_start.clone(),
            })
            .collect()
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
        let (p, m, _) = self.mpc.sizes();
        let source = match self.mpc.predictor.state {
            PredictorState::Lifted => z,
            PredictorState::Measured => x,
        };
        for l in 0..L.min(block.lanes) {
            let z0: Vec<f64> = (0..p).map(|i| source[i][l]).collect();
            let lane = &mut memory[l];
            let warm = self.mpc.shifted(&lane.active);
            let input: Vec<f64> = match self.mpc.plan(&z0, step, &lane.u_prev, &warm) {
                Some((plan, active)) => {
                    lane.active = active;
                    (0..m)
                        .map(|j| plan[j].clamp(self.mpc.u_min[j], self.mpc.u_max[j]))
                        .collect()
                }
                // No plan (the QP's iteration limit): hold the last input.
                None => {
                    lane.active.clear();
                    lane.u_prev.clone()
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

    fn settings(horizon: usize, q: usize, m: usize) -> MpcSettings {
        let eye = |k: usize| DMatrix::<f64>::identity(k, k).as_slice().to_vec();
        MpcSettings {
            horizon,
            q: eye(q),
            r: eye(m).iter().map(|v| 0.5 * v).collect(),
            terminal: eye(q),
            u_ref: vec![0.0; m],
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
        let r = mpc.references(0);
        assert_eq!(r.as_slice(), &[1.0, 0.0, 2.0, 0.0, 2.0, 0.0]);
        assert_eq!(
            mpc.references(5).as_slice(),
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
}
