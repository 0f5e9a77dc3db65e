//! `NativeModel`: a learned Koopman model in the native engine (built by `koopfast.KoopmanModel`),
//! its lifting, rollouts and the closed loops of a law (`law`), and the result classes the calls
//! return.

use numpy::{IntoPyArray, PyArray1, PyArrayDyn, PyReadonlyArrayDyn};
use pyo3::prelude::*;

use super::convert::{into_array, owned, steps_array};
use super::errors::{to_py_err, InvalidInputError};
use super::law::{with_law, AnyLaw, AnyRun, PyLawRun, PyLinearLaw, PyMpcLaw, PyScoring};
use super::systems::any_system;
use crate::dictionary::Dictionary;
use crate::integrate::PlantOptions;
use crate::koopman::{KoopmanModel, Lifting};
use crate::law::{law_inputs, LawRun, LinearFeedback};
use crate::layers::{Activation, Dense, Mlp};
use crate::loops::{closed_loop_model, closed_loop_plant};
use crate::mpc::{
    CondensedMpc, Linearisation, LtvMpc, MpcLaw, MpcSettings, Predictor, PredictorState, Reference,
    StepModel,
};
use crate::rollout::{self, Rollout, RolloutOptions};
use crate::scoring::{score, Scores};
use crate::with_system;

/// An MPC's settings as the dict `koopfast.mpc` passes: `MpcSettings`' fields, the reference
/// (`reference_rows` rows; 1: fixed), `u_path` rows of input references (or None) and `u_start`,
/// the input before a run's first step.
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
struct MpcArgs {
    horizon: usize,
    q: Vec<f64>,
    r: Vec<f64>,
    terminal: Vec<f64>,
    u_ref: Vec<f64>,
    u_path: Option<Vec<f64>>,
    u_min: Option<Vec<f64>>,
    u_max: Option<Vec<f64>>,
    du_max: Option<Vec<f64>>,
    y_min: Option<Vec<f64>>,
    y_max: Option<Vec<f64>>,
    slack_weight: f64,
    reference: Vec<f64>,
    reference_rows: usize,
    u_start: Vec<f64>,
    max_iterations: usize,
}

impl MpcArgs {
    fn split(self) -> (MpcSettings, Reference, Vec<f64>) {
        let reference = if self.reference_rows == 1 {
            Reference::Fixed(self.reference)
        } else {
            Reference::Trajectory(self.reference)
        };
        let settings = MpcSettings {
            horizon: self.horizon,
            q: self.q,
            r: self.r,
            terminal: self.terminal,
            u_ref: self.u_ref,
            u_path: self.u_path,
            u_min: self.u_min,
            u_max: self.u_max,
            du_max: self.du_max,
            y_min: self.y_min,
            y_max: self.y_max,
            slack_weight: self.slack_weight,
            max_iterations: self.max_iterations,
        };
        (settings, reference, self.u_start)
    }
}

type Layers<'py> = Vec<(PyReadonlyArrayDyn<'py, f64>, PyReadonlyArrayDyn<'py, f64>)>;

fn dense_layers(what: &'static str, layers: Layers<'_>) -> PyResult<Vec<Dense>> {
    layers
        .iter()
        .map(|(w, b)| {
            let (w, b) = (owned(what, w)?, owned(what, b)?);
            if b.shape.len() != 1 {
                return Err(InvalidInputError::new_err(format!(
                    "{what}: a bias must be 1-D, got shape {:?}",
                    b.shape
                )));
            }
            Dense::new(what, &w.data, &w.shape, &b.data).map_err(to_py_err)
        })
        .collect()
}

/// The lifting of an `rldk`, `autoencoder` or `linear` model from its MLP layers.
fn mlp_lifting(
    kind: &str,
    activation: &str,
    encoder: Vec<Layers<'_>>,
    decoder: Layers<'_>,
) -> PyResult<Lifting> {
    let activation = Activation::parse(activation).map_err(to_py_err)?;
    let mut nets = encoder
        .into_iter()
        .map(|layers| {
            Mlp::new("encoder", dense_layers("encoder", layers)?, activation).map_err(to_py_err)
        })
        .collect::<PyResult<Vec<_>>>()?;
    Ok(match kind {
        "linear" => Lifting::Linear,
        "rldk" => Lifting::Rldk {
            psi: nets,
            fixed: None,
        },
        "autoencoder" if nets.len() == 1 => Lifting::Autoencoder {
            encoder: nets.remove(0),
            decoder: Mlp::new("decoder", dense_layers("decoder", decoder)?, activation)
                .map_err(to_py_err)?,
        },
        "autoencoder" => {
            return Err(InvalidInputError::new_err(format!(
                "encoder: an autoencoder has one encoder network, got {}",
                nets.len()
            )))
        }
        other => {
            return Err(InvalidInputError::new_err(format!(
                "kind: expected 'rldk', 'autoencoder', 'edmdc' or 'linear', got {other:?}"
            )))
        }
    })
}

/// The dictionary of an `edmdc` model: one layer, `activation` "cos" (random Fourier features:
/// frequencies and phases), "gaussian" (radial basis functions: centres and widths) or
/// "thinplate" (thin-plate splines: centres; the bias is not used).
fn dictionary(activation: &str, encoder: Vec<Layers<'_>>) -> PyResult<Dictionary> {
    let [layers] = <[Layers<'_>; 1]>::try_from(encoder).map_err(|e| {
        InvalidInputError::new_err(format!(
            "encoder: an EDMDc dictionary is one network, got {}",
            e.len()
        ))
    })?;
    let [layer] = <[Dense; 1]>::try_from(dense_layers("encoder", layers)?).map_err(|e| {
        InvalidInputError::new_err(format!(
            "encoder: an EDMDc dictionary is one layer, got {}",
            e.len()
        ))
    })?;
    let shape = [layer.n_out(), layer.n_in()];
    match activation {
        "cos" => Dictionary::fourier(&layer.weight, &shape, &layer.bias),
        "gaussian" => Dictionary::gaussian(&layer.weight, &shape, &layer.bias),
        "thinplate" => Dictionary::thin_plate(&layer.weight, &shape),
        other => {
            return Err(InvalidInputError::new_err(format!(
                "activation: an EDMDc dictionary is 'cos', 'gaussian' or 'thinplate', got {other:?}"
            )))
        }
    }
    .map_err(to_py_err)
}

/// What `rollout` returns.
#[pyclass(name = "RolloutArrays", module = "koopfast._core", frozen)]
pub struct PyRolloutArrays {
    /// States `(batch, n_steps + 1, n_states)`, NaN from a divergence on.
    #[pyo3(get)]
    states: Py<PyArrayDyn<f64>>,
    /// Lifted states `(batch, n_steps + 1, n_lifted)`, or None if not asked for.
    #[pyo3(get)]
    lifted: Option<Py<PyArrayDyn<f64>>>,
    /// Per trajectory, the first non-finite step, or −1.
    #[pyo3(get)]
    diverged: Py<PyArray1<i64>>,
}

/// What the closed loops return.
#[pyclass(name = "ClosedLoopArrays", module = "koopfast._core", frozen)]
pub struct PyClosedLoopArrays {
    /// States `(batch, n_steps + 1, n_states)`.
    #[pyo3(get)]
    states: Py<PyArrayDyn<f64>>,
    /// Lifted states `(batch, n_steps + 1, n_lifted)` (model loops, if asked for), else None.
    #[pyo3(get)]
    lifted: Option<Py<PyArrayDyn<f64>>>,
    /// Applied inputs `(batch, n_steps, n_inputs)`.
    #[pyo3(get)]
    inputs: Py<PyArrayDyn<f64>>,
    /// Per trajectory, the first non-finite step, or −1.
    #[pyo3(get)]
    diverged: Py<PyArray1<i64>>,
    /// Per trajectory, the quadratic cost (a sum over steps, not times Δt; +inf if diverged).
    #[pyo3(get)]
    cost: Py<PyArray1<f64>>,
    /// Per trajectory, the step from which it stays settled, or −1.
    #[pyo3(get)]
    settled: Py<PyArray1<i64>>,
    /// Per trajectory, the steps whose law's solve failed (the law then held its last input).
    #[pyo3(get)]
    solver_failures: Py<PyArray1<u64>>,
}

/// What `score` returns.
#[pyclass(name = "Scores", module = "koopfast._core", frozen)]
pub struct PyScores {
    /// Per trajectory, the quadratic cost (+inf if diverged).
    #[pyo3(get)]
    cost: Py<PyArray1<f64>>,
    /// Per trajectory, the step from which it stays settled, or −1.
    #[pyo3(get)]
    settled: Py<PyArray1<i64>>,
}

/// The error for a law run given with a law of another kind than it was built for.
fn wrong_run() -> PyErr {
    InvalidInputError::new_err("run: built for another kind of law than the one given")
}

/// A learned Koopman model in the native engine; built by `koopfast.KoopmanModel`.
#[pyclass(name = "NativeModel", module = "koopfast._core", frozen)]
pub struct PyNativeModel(KoopmanModel);

impl PyNativeModel {
    fn array<'py>(
        &self,
        py: Python<'py>,
        data: Vec<f64>,
        dims: &[usize],
    ) -> PyResult<Py<PyArrayDyn<f64>>> {
        Ok(into_array(py, data, dims)?.unbind())
    }

    fn closed_loop_arrays(
        &self,
        py: Python<'_>,
        result: Rollout,
        scores: Scores,
        return_lifted: bool,
    ) -> PyResult<PyClosedLoopArrays> {
        let (b, k) = (result.batch, result.n_steps);
        let (n, m, p) = (self.0.n_states(), self.0.n_inputs(), self.0.n_lifted());
        let lifted = if return_lifted {
            Some(self.array(py, result.lifted, &[b, k + 1, p])?)
        } else {
            None
        };
        Ok(PyClosedLoopArrays {
            diverged: steps_array(py, &result.diverged_step).unbind(),
            states: self.array(py, result.states, &[b, k + 1, n])?,
            lifted,
            inputs: self.array(py, result.inputs, &[b, k, m])?,
            cost: scores.cost.into_pyarray(py).unbind(),
            settled: steps_array(py, &scores.settled_step).unbind(),
            solver_failures: result.solver_failures.into_pyarray(py).unbind(),
        })
    }
}

#[pymethods]
impl PyNativeModel {
    #[new]
    #[pyo3(signature = (kind, k, b, x_eq, norm_mean, norm_std, activation, encoder, decoder, fixed_activation="cos", fixed=None, c=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        kind: &str,
        k: PyReadonlyArrayDyn<'_, f64>,
        b: PyReadonlyArrayDyn<'_, f64>,
        x_eq: Vec<f64>,
        norm_mean: Vec<f64>,
        norm_std: Vec<f64>,
        activation: &str,
        encoder: Vec<Layers<'_>>,
        decoder: Layers<'_>,
        fixed_activation: &str,
        fixed: Option<Layers<'_>>,
        c: Option<Vec<f64>>,
    ) -> PyResult<Self> {
        let mut lifting = if kind == "edmdc" {
            Lifting::Edmdc {
                features: dictionary(activation, encoder)?,
            }
        } else {
            mlp_lifting(kind, activation, encoder, decoder)?
        };
        if let Some(fixed) = fixed.filter(|layers| !layers.is_empty()) {
            let Lifting::Rldk { fixed: slot, .. } = &mut lifting else {
                return Err(InvalidInputError::new_err(format!(
                    "fixed: only an 'rldk' model has fixed features beside its learned ones, got kind {kind:?}"
                )));
            };
            *slot = Some(dictionary(fixed_activation, vec![fixed])?);
        }
        let (k, b) = (owned("K", &k)?, owned("B", &b)?);
        KoopmanModel::new(
            lifting, &k.data, &k.shape, &b.data, &b.shape, &x_eq, &norm_mean, &norm_std,
        )
        .and_then(|model| match c {
            Some(c) => model.with_offset(&c),
            None => Ok(model),
        })
        .map(Self)
        .map_err(to_py_err)
    }

    /// Φ(x) `(batch, n_lifted)` of states x `(batch, n_states)`.
    #[pyo3(signature = (x, threads))]
    fn lift<'py>(
        &self,
        py: Python<'py>,
        x: PyReadonlyArrayDyn<'py, f64>,
        threads: Option<usize>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        let x = owned("x", &x)?;
        let z = py
            .detach(|| rollout::lift(&self.0, &x.data, &x.shape, threads))
            .map_err(to_py_err)?;
        into_array(py, z, &[x.shape[0], self.0.n_lifted()])
    }

    /// Open-loop rollout from x0 `(batch, n_states)` under u `(batch, n_steps, n_inputs)`.
    #[pyo3(signature = (x0, u, correct, return_lifted, threads))]
    fn rollout(
        &self,
        py: Python<'_>,
        x0: PyReadonlyArrayDyn<'_, f64>,
        u: PyReadonlyArrayDyn<'_, f64>,
        correct: bool,
        return_lifted: bool,
        threads: Option<usize>,
    ) -> PyResult<PyRolloutArrays> {
        let (x0, u) = (owned("x0", &x0)?, owned("u", &u)?);
        let opts = RolloutOptions {
            correct,
            return_lifted,
            threads,
        };
        let result = py
            .detach(|| rollout::rollout(&self.0, &x0.data, &x0.shape, &u.data, &u.shape, &opts))
            .map_err(to_py_err)?;
        let (b, k) = (result.batch, result.n_steps);
        let lifted = if return_lifted {
            Some(self.array(py, result.lifted, &[b, k + 1, self.0.n_lifted()])?)
        } else {
            None
        };
        Ok(PyRolloutArrays {
            diverged: steps_array(py, &result.diverged_step).unbind(),
            states: self.array(py, result.states, &[b, k + 1, self.0.n_states()])?,
            lifted,
        })
    }

    /// The loop of `law` on the model itself for `n_steps` from x0 `(batch, n_states)`, rated by
    /// `scoring`.
    #[pyo3(signature = (law, scoring, x0, n_steps, correct, return_lifted, threads))]
    #[allow(clippy::too_many_arguments)]
    fn closed_loop_model(
        &self,
        py: Python<'_>,
        law: &Bound<'_, PyAny>,
        scoring: &PyScoring,
        x0: PyReadonlyArrayDyn<'_, f64>,
        n_steps: usize,
        correct: bool,
        return_lifted: bool,
        threads: Option<usize>,
    ) -> PyResult<PyClosedLoopArrays> {
        let law = AnyLaw::extract(law)?;
        let x0 = owned("x0", &x0)?;
        let opts = RolloutOptions {
            correct,
            return_lifted,
            threads,
        };
        let (n, m) = (self.0.n_states(), self.0.n_inputs());
        let (result, scores) = with_law!(&law, l => py.detach(|| {
            let result = closed_loop_model(&self.0, l, &x0.data, &x0.shape, n_steps, &opts)?;
            let scores = score(&result, n, m, &scoring.0, threads)?;
            Ok((result, scores))
        }))
        .map_err(to_py_err)?;
        self.closed_loop_arrays(py, result, scores, return_lifted)
    }

    /// u `(batch, n_inputs)`: what `law` applies at each of the states x `(batch, n_states)`.
    #[pyo3(signature = (law, x, threads))]
    fn law_inputs<'py>(
        &self,
        py: Python<'py>,
        law: &Bound<'py, PyAny>,
        x: PyReadonlyArrayDyn<'py, f64>,
        threads: Option<usize>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        let law = AnyLaw::extract(law)?;
        let x = owned("x", &x)?;
        let u =
            with_law!(&law, l => py.detach(|| law_inputs(l, &self.0, &x.data, &x.shape, threads)))
                .map_err(to_py_err)?;
        into_array(
            py,
            u,
            &[x.shape.first().copied().unwrap_or(0), self.0.n_inputs()],
        )
    }

    /// A run of `batch` trajectories of `law`, stepped by `law_run_inputs`.
    #[pyo3(signature = (law, batch))]
    fn law_run(&self, law: &Bound<'_, PyAny>, batch: usize) -> PyResult<PyLawRun> {
        let run = match AnyLaw::extract(law)? {
            AnyLaw::Linear(l) => AnyRun::Linear(LawRun::new(&l.get().0, batch)),
            AnyLaw::Mpc(l) => AnyRun::Mpc(LawRun::new(&l.get().0, batch)),
        };
        Ok(PyLawRun { run, failed: 0 })
    }

    /// u `(len, n_inputs)` of `law` at step `step` for trajectories `trajectories` of `run` at
    /// their measured states x `(len, n_states)`; `run` keeps each trajectory's memory.
    #[pyo3(signature = (law, run, x, trajectories, step, threads))]
    #[allow(clippy::too_many_arguments)]
    fn law_run_inputs<'py>(
        &self,
        py: Python<'py>,
        law: &Bound<'py, PyAny>,
        run: &mut PyLawRun,
        x: PyReadonlyArrayDyn<'py, f64>,
        trajectories: Vec<usize>,
        step: usize,
        threads: Option<usize>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        let x = owned("x", &x)?;
        let model = &self.0;
        // One state is a few µs of work: releasing the GIL for it would cost more than it frees.
        let one = x.shape.first() == Some(&1);
        let (u, failed) = match (AnyLaw::extract(law)?, &mut run.run) {
            (AnyLaw::Linear(l), AnyRun::Linear(r)) => {
                let l = &l.get().0;
                let u = if one {
                    r.inputs(l, model, &x.data, &x.shape, &trajectories, step, threads)
                } else {
                    py.detach(|| {
                        r.inputs(l, model, &x.data, &x.shape, &trajectories, step, threads)
                    })
                };
                (u, 0)
            }
            (AnyLaw::Mpc(l), AnyRun::Mpc(r)) => {
                let l = &l.get().0;
                let u = if one {
                    r.inputs(l, model, &x.data, &x.shape, &trajectories, step, threads)
                } else {
                    py.detach(|| {
                        r.inputs(l, model, &x.data, &x.shape, &trajectories, step, threads)
                    })
                };
                (u, r.failed(l))
            }
            _ => return Err(wrong_run()),
        };
        let u = u.map_err(to_py_err)?;
        run.failed = failed;
        into_array(py, u, &[trajectories.len(), model.n_inputs()])
    }

    /// Tells trajectory `trajectory` of `run` the input `u` actually applied after its last step.
    #[pyo3(signature = (law, run, trajectory, u))]
    fn law_run_applied(
        &self,
        law: &Bound<'_, PyAny>,
        run: &mut PyLawRun,
        trajectory: usize,
        u: Vec<f64>,
    ) -> PyResult<()> {
        match (AnyLaw::extract(law)?, &mut run.run) {
            (AnyLaw::Linear(l), AnyRun::Linear(r)) => r.applied(&l.get().0, trajectory, &u),
            (AnyLaw::Mpc(l), AnyRun::Mpc(r)) => r.applied(&l.get().0, trajectory, &u),
            _ => return Err(wrong_run()),
        }
        .map_err(to_py_err)
    }

    /// Per trajectory of `run`, its failed solves so far `(batch, 4)`: the iteration limit, an
    /// infeasible QP, a Hessian that could not be factorised, a non-finite prediction.
    #[pyo3(signature = (law, run))]
    fn law_run_failures<'py>(
        &self,
        py: Python<'py>,
        law: &Bound<'py, PyAny>,
        run: &PyLawRun,
    ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        let failures = match (AnyLaw::extract(law)?, &run.run) {
            (AnyLaw::Linear(l), AnyRun::Linear(r)) => r.failures(&l.get().0),
            (AnyLaw::Mpc(l), AnyRun::Mpc(r)) => r.failures(&l.get().0),
            _ => return Err(wrong_run()),
        };
        let flat: Vec<f64> = failures
            .iter()
            .flat_map(|f| {
                [
                    f.iteration_limit,
                    f.infeasible,
                    f.factorisation,
                    f.non_finite,
                ]
            })
            .map(|c| c as f64)
            .collect();
        into_array(py, flat, &[failures.len(), 4])
    }

    /// Cost and settling of a closed loop run elsewhere (a plant defined in Python): states
    /// `(batch, n_steps + 1, n_states)`, inputs `(batch, n_steps, n_inputs)`, and per trajectory
    /// its divergence step or −1.
    #[pyo3(signature = (scoring, states, inputs, diverged, threads))]
    fn score(
        &self,
        py: Python<'_>,
        scoring: &PyScoring,
        states: PyReadonlyArrayDyn<'_, f64>,
        inputs: PyReadonlyArrayDyn<'_, f64>,
        diverged: Vec<i64>,
        threads: Option<usize>,
    ) -> PyResult<PyScores> {
        let (n, m) = (self.0.n_states(), self.0.n_inputs());
        let (xs, us) = (owned("states", &states)?, owned("inputs", &inputs)?);
        let (xs_shape, us_shape) = (&xs.shape, &us.shape);
        let consistent = xs_shape.len() == 3
            && us_shape.len() == 3
            && xs_shape[2] == n
            && us_shape[2] == m
            && us_shape[0] == xs_shape[0]
            && us_shape[1] + 1 == xs_shape[1]
            && diverged.len() == xs_shape[0];
        if !consistent {
            return Err(InvalidInputError::new_err(format!(
                "states/inputs: expected (batch, n_steps + 1, {n}) and (batch, n_steps, {m}) with one divergence \
                 step per trajectory, got {xs_shape:?}, {us_shape:?} and {}",
                diverged.len()
            )));
        }
        let result = Rollout {
            batch: xs_shape[0],
            n_steps: us_shape[1],
            states: xs.data,
            lifted: vec![],
            inputs: us.data,
            diverged_step: diverged.iter().map(|d| usize::try_from(*d).ok()).collect(),
            solver_failures: vec![0; xs_shape[0]],
        };
        let scores = py
            .detach(|| score(&result, n, m, &scoring.0, threads))
            .map_err(to_py_err)?;
        Ok(PyScores {
            cost: scores.cost.into_pyarray(py).unbind(),
            settled: steps_array(py, &scores.settled_step).unbind(),
        })
    }

    /// The loop of `law` on the true system for `n_steps` from x0 `(batch, n_states)`, rated by
    /// `scoring`.
    #[pyo3(signature = (system, law, scoring, x0, n_steps, dt, process_noise_var, measurement_noise_var, seed, threads))]
    #[allow(clippy::too_many_arguments)]
    fn closed_loop_plant(
        &self,
        py: Python<'_>,
        system: &Bound<'_, PyAny>,
        law: &Bound<'_, PyAny>,
        scoring: &PyScoring,
        x0: PyReadonlyArrayDyn<'_, f64>,
        n_steps: usize,
        dt: f64,
        process_noise_var: Vec<f64>,
        measurement_noise_var: Vec<f64>,
        seed: u64,
        threads: Option<usize>,
    ) -> PyResult<PyClosedLoopArrays> {
        let sys = any_system(system)?;
        let law = AnyLaw::extract(law)?;
        let x0 = owned("x0", &x0)?;
        let opts = PlantOptions {
            dt,
            process_noise_var,
            measurement_noise_var,
            seed,
            threads,
        };
        let (n, m) = (self.0.n_states(), self.0.n_inputs());
        let (result, scores) = with_law!(&law, l => py.detach(|| {
            let result = with_system!(&sys, s => closed_loop_plant(&self.0, l, s, &x0.data, &x0.shape, n_steps, &opts))?;
            let scores = score(&result, n, m, &scoring.0, threads)?;
            Ok((result, scores))
        }))
        .map_err(to_py_err)?;
        self.closed_loop_arrays(py, result, scores, false)
    }

    /// The LQR law u = clamp(u_ref − G (Φ(x) − Φ(x_ref)), u_min, u_max) for this model, from the
    /// gain G `(n_inputs, n_lifted)`, the references and optional per-input bounds.
    #[pyo3(signature = (gain, x_ref, u_ref, u_min, u_max))]
    fn linear_law(
        &self,
        gain: PyReadonlyArrayDyn<'_, f64>,
        x_ref: Vec<f64>,
        u_ref: Vec<f64>,
        u_min: Option<Vec<f64>>,
        u_max: Option<Vec<f64>>,
    ) -> PyResult<PyLinearLaw> {
        let gain = owned("gain", &gain)?;
        LinearFeedback::new(
            &self.0,
            &gain.data,
            &gain.shape,
            &x_ref,
            &u_ref,
            u_min.as_deref(),
            u_max.as_deref(),
        )
        .map(PyLinearLaw)
        .map_err(to_py_err)
    }

    /// A constrained MPC for this model on the predictor z⁺ = A z + B u + c, y = C z + y₀ (z₀ the
    /// lifted state, `lifted=True`, or the measured one), condensed over the horizon
    /// (`koopfast.mpc` builds the arguments; `crate::mpc` has the problem).
    #[pyo3(signature = (lifted, a, b, c, output, output_offset, settings))]
    #[allow(clippy::too_many_arguments)]
    fn mpc_law(
        &self,
        lifted: bool,
        a: PyReadonlyArrayDyn<'_, f64>,
        b: PyReadonlyArrayDyn<'_, f64>,
        c: Vec<f64>,
        output: PyReadonlyArrayDyn<'_, f64>,
        output_offset: Vec<f64>,
        settings: MpcArgs,
    ) -> PyResult<PyMpcLaw> {
        let (a, b, output) = (owned("A", &a)?, owned("B", &b)?, owned("C", &output)?);
        let dims = |m: &super::convert::Owned| {
            (
                m.shape.first().copied().unwrap_or(0),
                m.shape.get(1).copied().unwrap_or(0),
            )
        };
        let ((p, _), (_, m), (q_out, _)) = (dims(&a), dims(&b), dims(&output));
        let predictor = Predictor {
            a: a.data,
            b: b.data,
            c,
            output: output.data,
            output_offset,
            sizes: (p, m, q_out),
            state: if lifted {
                PredictorState::Lifted
            } else {
                PredictorState::Measured
            },
        };
        let (settings, reference, u_start) = settings.split();
        CondensedMpc::new(predictor, settings, reference)
            .and_then(|mpc| MpcLaw::new(mpc, &self.0, u_start))
            .map(PyMpcLaw)
            .map_err(to_py_err)
    }

    /// A time-varying MPC on this model's corrected map (`plant=None`) or on one RK4 step of
    /// length `dt` of a built-in plant (the exact model), linearised along the shifted previous
    /// plan at every step (`crate::mpc::LtvMpc`).
    /// `local=True` linearises once per step at the measured state and the last input instead.
    #[pyo3(signature = (plant, dt, local, settings))]
    fn ltv_mpc_law(
        &self,
        plant: Option<&Bound<'_, PyAny>>,
        dt: f64,
        local: bool,
        settings: MpcArgs,
    ) -> PyResult<PyMpcLaw> {
        let step = match plant {
            None => StepModel::corrected(&self.0),
            Some(system) => StepModel::plant(any_system(system)?, dt),
        }
        .map_err(to_py_err)?;
        let (settings, reference, u_start) = settings.split();
        let linearisation = if local {
            Linearisation::AtCurrent
        } else {
            Linearisation::AlongPlan
        };
        LtvMpc::new(step, settings, reference, linearisation)
            .and_then(|mpc| MpcLaw::time_varying(mpc, &self.0, u_start))
            .map(PyMpcLaw)
            .map_err(to_py_err)
    }

    /// The lifting's numbers for a code generator (`crate::export::lifting_tables`): (arrays,
    /// settings).
    fn lifting_tables<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(
        Bound<'py, pyo3::types::PyDict>,
        Bound<'py, pyo3::types::PyDict>,
    )> {
        super::convert::tables_to_py(py, crate::export::lifting_tables(&self.0))
    }

    /// Φ(x) `(p,)` and its Jacobian dΦ/dx `(p, n)` (`KoopmanModel::lift_jacobian`).
    fn lift_jacobian<'py>(
        &self,
        py: Python<'py>,
        x: Vec<f64>,
    ) -> PyResult<(Vec<f64>, Bound<'py, PyArrayDyn<f64>>)> {
        let (z, jac) = self.0.lift_jacobian(&x).map_err(to_py_err)?;
        let shape = [z.len(), x.len()];
        Ok((z, into_array(py, jac, &shape)?))
    }

    /// Lifted dimension.
    #[getter]
    fn n_lifted(&self) -> usize {
        self.0.n_lifted()
    }
}
