//! Dense strictly convex quadratic programs,
//!
//! min ½ xᵀ G x + gᵀ x  subject to  A x ≥ b  (one row of A per constraint),
//!
//! by the dual active-set method of Goldfarb and Idnani (1983), the method of quadprog. It starts
//! from the unconstrained minimum −G⁻¹g and adds violated constraints one at a time, dropping
//! those whose multipliers would turn negative, so every iterate is dual feasible and the last
//! one is the exact optimum (up to rounding). G is factorised once ([`QpFactor`]) and can be
//! reused for any g, A, b: what an MPC with a fixed Hessian needs at every step. A warm start is a
//! list of constraints (e.g. the previous step's active set) tried first while they are violated.

use nalgebra::{DMatrix, DVector};

use crate::error::{Error, Result};

/// G = L Lᵀ and J₀ = L⁻ᵀ, computed once for the Hessian G.
#[derive(Debug, Clone)]
pub struct QpFactor {
    j0: DMatrix<f64>,
}

impl QpFactor {
    /// Factorises the symmetric positive definite `g`.
    ///
    /// # Errors
    /// [`Error::Value`] naming `hessian` if it is not square, not finite or not positive definite.
    pub fn new(g: &DMatrix<f64>) -> Result<Self> {
        if !g.is_square() || g.nrows() == 0 || g.iter().any(|v| !v.is_finite()) {
            return Err(Error::value(
                "hessian",
                format!(
                    "expected a finite square matrix, got {}×{}",
                    g.nrows(),
                    g.ncols()
                ),
            ));
        }
        let chol = g.clone().cholesky().ok_or_else(|| {
            Error::value(
                "hessian",
                "is not positive definite (the QP must be strictly convex)",
            )
        })?;
        let l_inv = chol
            .l()
            .solve_lower_triangular(&DMatrix::identity(g.nrows(), g.nrows()))
            .ok_or_else(|| Error::value("hessian", "its Cholesky factor is singular"))?;
        Ok(Self {
            j0: l_inv.transpose(),
        })
    }

    /// J₀ = L⁻ᵀ `(n, n)`, where every solve starts.
    pub fn j0(&self) -> &DMatrix<f64> {
        &self.j0
    }

    /// Number of variables.
    pub fn n(&self) -> usize {
        self.j0.nrows()
    }
}

/// What [`solve`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct QpSolution {
    /// The minimiser.
    pub x: DVector<f64>,
    /// The active constraints (rows of A), in the order they were added.
    pub active: Vec<usize>,
    /// Their multipliers (≥ 0), in the same order.
    pub multipliers: Vec<f64>,
    /// Constraints added or dropped on the way.
    pub iterations: usize,
}

/// Why [`solve`] gave no solution.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum QpFailure {
    /// The constraints admit no point.
    Infeasible,
    /// More than the allowed number of additions and drops.
    IterationLimit,
}

/// The active set's factorisation: J = L⁻ᵀ Q and R upper triangular with J[:, ..q]ᵀ N = R, N the
/// active constraints' normals.
#[derive(Debug, Clone)]
struct ActiveSet {
    j: DMatrix<f64>,
    r: DMatrix<f64>,
    rows: Vec<usize>,
    multipliers: Vec<f64>,
}

/// A Givens rotation (c, s) with c·a + s·b = h ≥ 0 and −s·a + c·b = 0, and h.
fn givens(a: f64, b: f64) -> (f64, f64, f64) {
    let h = a.hypot(b);
    if h == 0.0 {
        (1.0, 0.0, 0.0)
    } else {
        (a / h, b / h, h)
    }
}

/// Columns i and k of `m` rotated: (cᵢ, cₖ) ← (c·cᵢ + s·cₖ, −s·cᵢ + c·cₖ).
fn rotate_columns(m: &mut DMatrix<f64>, i: usize, k: usize, c: f64, s: f64) {
    for row in 0..m.nrows() {
        let (a, b) = (m[(row, i)], m[(row, k)]);
        m[(row, i)] = c * a + s * b;
        m[(row, k)] = -s * a + c * b;
    }
}

impl ActiveSet {
    fn q(&self) -> usize {
        self.rows.len()
    }

    /// Adds the constraint whose d = Jᵀ n is given: rotates d[q..] onto d[q] and makes it R's
    /// next column.
    fn add(&mut self, d: &mut DVector<f64>, row: usize, multiplier: f64) {
        let (n, q) = (self.j.nrows(), self.q());
        for k in (q + 1..n).rev() {
            let (c, s, h) = givens(d[k - 1], d[k]);
            d[k - 1] = h;
            d[k] = 0.0;
            rotate_columns(&mut self.j, k - 1, k, c, s);
        }
        for i in 0..=q {
            self.r[(i, q)] = d[i];
        }
        self.rows.push(row);
        self.multipliers.push(multiplier);
    }

    /// Drops the `l`-th active constraint and restores R's triangle with rotations (of R's rows
    /// and, alike, J's columns).
    fn drop(&mut self, l: usize) {
        let q = self.q();
        for col in l..q - 1 {
            for i in 0..q {
                self.r[(i, col)] = self.r[(i, col + 1)];
            }
        }
        for i in 0..q {
            self.r[(i, q - 1)] = 0.0;
        }
        for j in l..q - 1 {
            let (c, s, h) = givens(self.r[(j, j)], self.r[(j + 1, j)]);
            self.r[(j, j)] = h;
            self.r[(j + 1, j)] = 0.0;
            for k in j + 1..q - 1 {
                let (a, b) = (self.r[(j, k)], self.r[(j + 1, k)]);
                self.r[(j, k)] = c * a + s * b;
                self.r[(j + 1, k)] = -s * a + c * b;
            }
            rotate_columns(&mut self.j, j, j + 1, c, s);
        }
        self.rows.remove(l);
        self.multipliers.remove(l);
    }

    /// `out` = R⁻¹ d[..q] by back substitution.
    fn dual_direction(&self, d: &DVector<f64>, out: &mut Vec<f64>) {
        let q = self.q();
        out.clear();
        out.resize(q, 0.0);
        for i in (0..q).rev() {
            let mut v = d[i];
            for k in i + 1..q {
                v -= self.r[(i, k)] * out[k];
            }
            out[i] = v / self.r[(i, i)];
        }
    }
}

/// The buffers of [`solve_in`], kept between solves: a loop that solves one QP per step through
/// the same workspace allocates only at its first solve (or when the problem's size changes).
/// After a successful solve it holds the solution.
#[derive(Debug, Clone)]
pub struct QpWorkspace {
    set: ActiveSet,
    x: DVector<f64>,
    /// Jᵀ n of the constraint being added.
    d: DVector<f64>,
    /// The primal direction.
    z: DVector<f64>,
    /// The dual direction.
    dual: Vec<f64>,
    /// Each row's scale in the violation test.
    scale: Vec<f64>,
    iterations: usize,
}

impl Default for QpWorkspace {
    fn default() -> Self {
        Self {
            set: ActiveSet {
                j: DMatrix::zeros(0, 0),
                r: DMatrix::zeros(0, 0),
                rows: Vec::new(),
                multipliers: Vec::new(),
            },
            x: DVector::zeros(0),
            d: DVector::zeros(0),
            z: DVector::zeros(0),
            dual: Vec::new(),
            scale: Vec::new(),
            iterations: 0,
        }
    }
}

/// `v` as a vector of `n` (its values unspecified), reallocated only when its size differs.
pub(crate) fn fit_vector(v: &mut DVector<f64>, n: usize) {
    if v.len() != n {
        *v = DVector::zeros(n);
    }
}

impl QpWorkspace {
    /// Ready for a solve in `n` variables from the factor's J₀.
    fn start(&mut self, factor: &QpFactor, n_rows: usize) {
        let n = factor.n();
        if self.set.j.shape() != (n, n) {
            self.set.j = DMatrix::zeros(n, n);
            self.set.r = DMatrix::zeros(n, n);
        }
        self.set.j.copy_from(&factor.j0);
        self.set.r.fill(0.0);
        // An active set never holds more than n rows: capacities for the worst case, once.
        self.set.rows.clear();
        self.set.rows.reserve(n);
        self.set.multipliers.clear();
        self.set.multipliers.reserve(n);
        self.dual.reserve(n);
        self.scale.clear();
        self.scale.reserve(n_rows);
        fit_vector(&mut self.x, n);
        fit_vector(&mut self.d, n);
        fit_vector(&mut self.z, n);
        self.iterations = 0;
    }

    /// The minimiser of the last successful solve.
    pub fn x(&self) -> &DVector<f64> {
        &self.x
    }

    /// The last solve's active constraints (rows of A), in the order they were added.
    pub fn active(&self) -> &[usize] {
        &self.set.rows
    }

    /// Their multipliers (≥ 0), in the same order.
    pub fn multipliers(&self) -> &[f64] {
        &self.set.multipliers
    }

    /// Constraints added or dropped in the last solve.
    pub fn iterations(&self) -> usize {
        self.iterations
    }
}

/// Solves min ½ xᵀ G x + gᵀ x s.t. A x ≥ b with G factorised in `factor`; `warm` lists constraints
/// to try first while they are violated (any order, unknown indices ignored). At most
/// `max_iterations` additions and drops.
///
/// # Errors
/// [`Error::Value`] naming `qp` if `g`, `a` or `b` do not match the factor's size.
pub fn solve(
    factor: &QpFactor,
    g: &DVector<f64>,
    a: &DMatrix<f64>,
    b: &DVector<f64>,
    warm: &[usize],
    max_iterations: usize,
) -> Result<std::result::Result<QpSolution, QpFailure>> {
    let mut ws = QpWorkspace::default();
    Ok(
        solve_in(factor, g, &a.transpose(), b, warm, max_iterations, &mut ws)?.map(|()| {
            QpSolution {
                x: ws.x.clone(),
                active: ws.set.rows.clone(),
                multipliers: ws.set.multipliers.clone(),
                iterations: ws.iterations,
            }
        }),
    )
}

/// [`solve`] with the constraints given as columns, A ᵀ `(n, rows)` (what every pass over the
/// constraints reads contiguously), in the buffers of `ws`, which holds the solution after.
///
/// # Errors
/// As [`solve`].
pub fn solve_in(
    factor: &QpFactor,
    g: &DVector<f64>,
    a_t: &DMatrix<f64>,
    b: &DVector<f64>,
    warm: &[usize],
    max_iterations: usize,
    ws: &mut QpWorkspace,
) -> Result<std::result::Result<(), QpFailure>> {
    let n = factor.n();
    if g.len() != n || a_t.nrows() != n || a_t.ncols() != b.len() {
        return Err(Error::value(
            "qp",
            format!(
                "a QP in {n} variables needs g of {n}, A of {n} columns and one b per row, got g {}, A {}×{}, b {}",
                g.len(),
                a_t.ncols(),
                a_t.nrows(),
                b.len()
            ),
        ));
    }
    let n_rows = b.len();
    ws.start(factor, n_rows);
    let QpWorkspace {
        set,
        x,
        d,
        z,
        dual,
        scale,
        iterations,
    } = ws;
    // x = −G⁻¹ g = −J₀ J₀ᵀ g.
    d.gemv_tr(1.0, &set.j, g, 0.0);
    x.gemv(-1.0, &set.j, d, 0.0);
    scale.extend((0..n_rows).map(|i| 1.0 + b[i].abs() + a_t.column(i).amax()));
    let slack = |x: &DVector<f64>, i: usize| a_t.column(i).dot(x) - b[i];
    let violated = |x: &DVector<f64>, i: usize| slack(x, i) < -1e-12 * scale[i];
    loop {
        // The constraint to add: a violated one from the warm list, else the most violated.
        let inactive = |i: &usize| !set.rows.contains(i);
        let p = warm
            .iter()
            .copied()
            .filter(|i| *i < n_rows)
            .filter(inactive)
            .find(|i| violated(x, *i))
            .or_else(|| {
                (0..n_rows)
                    .filter(inactive)
                    .filter(|i| violated(x, *i))
                    .min_by(|i, k| {
                        (slack(x, *i) / scale[*i]).total_cmp(&(slack(x, *k) / scale[*k]))
                    })
            });
        let Some(p) = p else {
            return Ok(Ok(()));
        };
        let normal = a_t.column(p);
        let mut u_new = 0.0;
        loop {
            *iterations += 1;
            if *iterations > max_iterations {
                return Ok(Err(QpFailure::IterationLimit));
            }
            let q = set.q();
            d.gemv_tr(1.0, &set.j, &normal, 0.0);
            // Primal direction z = J₂ J₂ᵀ n (the part of n free of the active set), dual r = R⁻¹ J₁ᵀ n.
            z.fill(0.0);
            for k in q..n {
                z.axpy(d[k], &set.j.column(k), 1.0);
            }
            set.dual_direction(d, dual);
            let (mut t1, mut drop) = (f64::INFINITY, None);
            for (j, rj) in dual.iter().enumerate() {
                if *rj > 0.0 {
                    let ratio = set.multipliers[j] / rj;
                    if ratio < t1 {
                        (t1, drop) = (ratio, Some(j));
                    }
                }
            }
            // n in the span of the active normals (z = 0): no primal step is possible.
            let free = d.rows(q, n - q).norm();
            let t2 = if free > 1e-12 * d.norm() {
                -slack(x, p) / z.dot(&normal)
            } else {
                f64::INFINITY
            };
            let t = t1.min(t2);
            if !t.is_finite() {
                return Ok(Err(QpFailure::Infeasible));
            }
            for (m, rj) in set.multipliers.iter_mut().zip(dual.iter()) {
                *m -= t * rj;
            }
            u_new += t;
            if t2.is_finite() {
                x.axpy(t, z, 1.0);
            }
            if t2 <= t1 {
                set.add(d, p, u_new);
                break;
            }
            // A partial step: the blocking constraint leaves, p stays violated and is tried again.
            set.drop(drop.expect("t1 is finite only with a constraint to drop"));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    use rand_xoshiro::Xoshiro256PlusPlus;

    /// The optimum by enumeration: for every set S of at most n constraints, the minimiser on
    /// A_S x = b_S (the KKT system); the one that is feasible with multipliers ≥ 0.
    fn brute_force(
        g_mat: &DMatrix<f64>,
        g: &DVector<f64>,
        a: &DMatrix<f64>,
        b: &DVector<f64>,
    ) -> Option<DVector<f64>> {
        let (n, m) = (g.len(), a.nrows());
        let mut best: Option<(f64, DVector<f64>)> = None;
        for mask in 0u32..(1 << m) {
            let set: Vec<usize> = (0..m).filter(|i| mask & (1 << i) != 0).collect();
            if set.len() > n {
                continue;
            }
            let k = set.len();
            let mut kkt = DMatrix::zeros(n + k, n + k);
            let mut rhs = DVector::zeros(n + k);
            kkt.view_mut((0, 0), (n, n)).copy_from(g_mat);
            rhs.rows_mut(0, n).copy_from(&(-g));
            for (j, &i) in set.iter().enumerate() {
                for c in 0..n {
                    kkt[(n + j, c)] = a[(i, c)];
                    kkt[(c, n + j)] = -a[(i, c)];
                }
                rhs[n + j] = b[i];
            }
            let Some(sol) = kkt.lu().solve(&rhs) else {
                continue;
            };
            let x = sol.rows(0, n).into_owned();
            let duals_ok = sol.rows(n, k).iter().all(|l| *l >= -1e-9);
            let feasible = (0..m).all(|i| a.row(i).tr_dot(&x) - b[i] >= -1e-9);
            if duals_ok && feasible {
                let f = 0.5 * x.dot(&(g_mat * &x)) + g.dot(&x);
                if best.as_ref().is_none_or(|(fb, _)| f < *fb) {
                    best = Some((f, x));
                }
            }
        }
        best.map(|(_, x)| x)
    }

    fn random_qp(
        rng: &mut Xoshiro256PlusPlus,
        n: usize,
        m: usize,
    ) -> (DMatrix<f64>, DVector<f64>, DMatrix<f64>, DVector<f64>) {
        let mut u = || -> f64 {
            let w: f64 = StandardNormal.sample(&mut *rng);
            0.6 * w
        };
        let f = DMatrix::from_fn(n, n, |_, _| u());
        let g_mat = &f * f.transpose() + DMatrix::identity(n, n) * 0.1;
        let g = DVector::from_fn(n, |_, _| 2.0 * u());
        let a = DMatrix::from_fn(m, n, |_, _| u());
        let b = DVector::from_fn(m, |_, _| u() - 0.3);
        (g_mat, g, a, b)
    }

    #[test]
    fn a_small_qp_has_its_known_solution() {
        // min (x − 1)² + (y − 2)² s.t. x + y ≤ 2: x = 0.5, y = 1.5, multiplier 1.
        let g_mat = DMatrix::identity(2, 2) * 2.0;
        let g = DVector::from_vec(vec![-2.0, -4.0]);
        let a = DMatrix::from_row_slice(1, 2, &[-1.0, -1.0]);
        let b = DVector::from_vec(vec![-2.0]);
        let sol = solve(&QpFactor::new(&g_mat).unwrap(), &g, &a, &b, &[], 100)
            .unwrap()
            .unwrap();
        assert!((sol.x[0] - 0.5).abs() < 1e-14 && (sol.x[1] - 1.5).abs() < 1e-14);
        assert_eq!(sol.active, vec![0]);
        assert!((sol.multipliers[0] - 1.0).abs() < 1e-14);
    }

    #[test]
    fn random_qps_match_the_enumerated_optimum() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
        let mut solved = 0;
        for trial in 0..300 {
            let (n, m) = (2 + trial % 5, 3 + trial % 8);
            let (g_mat, g, a, b) = random_qp(&mut rng, n, m);
            let factor = QpFactor::new(&g_mat).unwrap();
            let want = brute_force(&g_mat, &g, &a, &b);
            match (solve(&factor, &g, &a, &b, &[], 1000).unwrap(), want) {
                (Ok(sol), Some(x)) => {
                    let err = (&sol.x - &x).amax();
                    assert!(err < 1e-8, "trial {trial}: |x − x*| = {err:e}");
                    assert!(sol.multipliers.iter().all(|l| *l >= -1e-10));
                    solved += 1;
                }
                (Err(QpFailure::Infeasible), None) => {}
                (got, want) => panic!("trial {trial}: solver {got:?}, enumeration {want:?}"),
            }
        }
        assert!(solved > 200, "{solved} feasible problems");
    }

    #[test]
    fn a_warm_start_gives_the_same_optimum_in_fewer_steps() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        let (g_mat, g, a, b) = random_qp(&mut rng, 6, 12);
        let factor = QpFactor::new(&g_mat).unwrap();
        let cold = solve(&factor, &g, &a, &b, &[], 1000).unwrap().unwrap();
        let warm = solve(&factor, &g, &a, &b, &cold.active, 1000)
            .unwrap()
            .unwrap();
        assert!((&warm.x - &cold.x).amax() < 1e-12);
        assert!(warm.iterations <= cold.iterations);
    }

    #[test]
    fn infeasible_and_bad_problems_are_reported() {
        // x ≥ 1 and −x ≥ 0.
        let factor = QpFactor::new(&DMatrix::identity(1, 1)).unwrap();
        let a = DMatrix::from_row_slice(2, 1, &[1.0, -1.0]);
        let b = DVector::from_vec(vec![1.0, 0.0]);
        let g = DVector::zeros(1);
        assert_eq!(
            solve(&factor, &g, &a, &b, &[], 100).unwrap(),
            Err(QpFailure::Infeasible)
        );
        assert!(QpFactor::new(&DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0])).is_err());
        assert!(solve(&factor, &DVector::zeros(2), &a, &b, &[], 100).is_err());
    }
}
