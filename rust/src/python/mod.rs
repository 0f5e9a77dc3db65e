//! The only code that touches pyo3 and numpy: the `koopfast._core` module, array conversion and
//! the mapping of core errors to Python exceptions.
//!
//! Arrays arrive already coerced to C-contiguous float64 by the Python wrappers; shapes are
//! checked by the core, which names the offending argument. Heavy work runs with the thread
//! detached from the interpreter, so other Python threads keep running.

use numpy::{
    IntoPyArray, PyArray1, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods,
};
use pyo3::create_exception;
use pyo3::exceptions::{PyArithmeticError, PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};

use crate::error::Error;
use crate::integrate::{simulate as simulate_core, SimulateOptions};
use crate::koopman::{Activation, Dense, KoopmanModel, Lifting, Mlp};
use crate::rollout::{self, Feedback, PlantOptions, Rollout, RolloutOptions, Scoring};
use crate::systems::{AnySystem, CartPole, Duffing, Pendulum, System, VanDerPol};
use crate::with_system;

create_exception!(
    _core,
    InvalidInputError,
    PyValueError,
    "An argument has the wrong shape, type or value."
);
create_exception!(
    _core,
    DivergenceError,
    PyArithmeticError,
    "A computation left the finite range."
);

fn to_py_err(err: Error) -> PyErr {
    let message = err.to_string();
    match err {
        Error::Diverged { .. } => DivergenceError::new_err(message),
        Error::ThreadPool { .. } => PyRuntimeError::new_err(message),
        Error::Shape { .. } | Error::Value { .. } | Error::NonFinite { .. } => {
            InvalidInputError::new_err(message)
        }
    }
}

/// A C-contiguous float64 array as (slice, shape); the wrapper in Python guarantees the layout.
fn view<'a>(
    what: &str,
    array: &'a PyReadonlyArrayDyn<'_, f64>,
) -> PyResult<(&'a [f64], Vec<usize>)> {
    let slice = array.as_slice().map_err(|_| {
        InvalidInputError::new_err(format!("{what}: expected a C-contiguous float64 array"))
    })?;
    Ok((slice, array.shape().to_vec()))
}

/// Steps (a divergence or settling step) as numpy's convention: the step, or −1 for none.
fn steps_or_minus_one(steps: &[Option<usize>]) -> Vec<i64> {
    steps.iter().map(|d| d.map_or(-1, |k| k as i64)).collect()
}

fn into_array<'py>(
    py: Python<'py>,
    data: Vec<f64>,
    shape: &[usize],
) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    data.into_pyarray(py).reshape(shape.to_vec())
}

macro_rules! py_system {
    ($py_name:ident, $name:literal, $rust:ident, ($($param:ident = $default:expr),*), $doc:literal) => {
        #[doc = $doc]
        #[pyclass(name = $name, module = "koopfast", frozen, eq)]
        #[derive(Clone, PartialEq)]
        pub struct $py_name(pub $rust);

        #[pymethods]
        impl $py_name {
            #[new]
            #[pyo3(signature = ($($param = $default),*))]
            fn new($($param: f64),*) -> PyResult<Self> {
                $rust::new($($param),*).map(Self).map_err(to_py_err)
            }
            $(
                #[getter]
                fn $param(&self) -> f64 {
                    self.0.$param
                }
            )*
            /// Short lowercase name of the system.
            #[getter]
            fn name(&self) -> &'static str {
                self.0.name()
            }
            /// Length of the state vector.
            #[getter]
            fn n_states(&self) -> usize {
                self.0.n_states()
            }
            /// Length of the input vector.
            #[getter]
            fn n_inputs(&self) -> usize {
                self.0.n_inputs()
            }
            /// The parameters as a dict, in constructor order.
            fn parameters<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
                let d = PyDict::new(py);
                for (k, v) in self.0.parameters() {
                    d.set_item(k, v)?;
                }
                Ok(d)
            }
            fn __repr__(&self) -> String {
                let params: Vec<String> = self.0.parameters().iter().map(|(k, v)| format!("{k}={v:?}")).collect();
                format!("{}({})", $name, params.join(", "))
            }
            fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<(Bound<'py, pyo3::types::PyType>, Bound<'py, PyTuple>)> {
                let params: Vec<f64> = slf.get().0.parameters().iter().map(|(_, v)| *v).collect();
                Ok((slf.get_type(), PyTuple::new(slf.py(), params)?))
            }
        }
    };
}

py_system!(
    PyPendulum,
    "Pendulum",
    Pendulum,
    (g = 9.81, length = 5.0, damping = 0.0),
    "Planar pendulum, input as angular acceleration: θ̈ = −(g/L)·sin θ − c·θ̇ + u. State [θ, θ̇]."
);
py_system!(
    PyVanDerPol,
    "VanDerPol",
    VanDerPol,
    (mu = 1.0),
    "Forced Van der Pol oscillator: ẍ = μ(1 − x²)ẋ − x + u. State [x, ẋ]."
);
py_system!(
    PyDuffing,
    "Duffing",
    Duffing,
    (alpha = -1.0, beta = 1.0, delta = 0.3),
    "Forced Duffing oscillator: ẍ = −δẋ − αx − βx³ + u. State [x, ẋ]."
);
py_system!(
    PyCartPole,
    "CartPole",
    CartPole,
    (
        gravity = 9.81,
        cart_mass = 1.0,
        pole_mass = 0.1,
        pole_length = 0.5
    ),
    "Frictionless cart-pole, θ = 0 upright, input a force on the cart. State [p, ṗ, θ, θ̇]."
);

fn any_system(obj: &Bound<'_, PyAny>) -> PyResult<AnySystem> {
    if let Ok(s) = obj.cast::<PyPendulum>() {
        return Ok(AnySystem::Pendulum(s.get().0));
    }
    if let Ok(s) = obj.cast::<PyVanDerPol>() {
        return Ok(AnySystem::VanDerPol(s.get().0));
    }
    if let Ok(s) = obj.cast::<PyDuffing>() {
        return Ok(AnySystem::Duffing(s.get().0));
    }
    if let Ok(s) = obj.cast::<PyCartPole>() {
        return Ok(AnySystem::CartPole(s.get().0));
    }
    Err(PyTypeError::new_err(format!(
        "system: expected a koopfast system (Pendulum, VanDerPol, Duffing, CartPole), got {}",
        obj.get_type().name()?
    )))
}

/// Batched RK4 simulation; see `koopfast.simulate` for the documented wrapper.
#[pyfunction]
#[pyo3(signature = (system, x0, u, dt, process_noise_var, measurement_noise_var, seed, threads))]
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
fn simulate<'py>(
    py: Python<'py>,
    system: &Bound<'py, PyAny>,
    x0: PyReadonlyArrayDyn<'py, f64>,
    u: PyReadonlyArrayDyn<'py, f64>,
    dt: f64,
    process_noise_var: Vec<f64>,
    measurement_noise_var: Vec<f64>,
    seed: u64,
    threads: Option<usize>,
) -> PyResult<(Bound<'py, PyArrayDyn<f64>>, Bound<'py, PyArray1<i64>>)> {
    let sys = any_system(system)?;
    let (x0, x0_shape) = view("x0", &x0)?;
    let (u, u_shape) = view("u", &u)?;
    let opts = SimulateOptions {
        dt,
        process_noise_var,
        measurement_noise_var,
        seed,
        threads,
    };
    let result = py
        .detach(|| with_system!(&sys, s => simulate_core(s, x0, &x0_shape, u, &u_shape, &opts)))
        .map_err(to_py_err)?;
    let diverged = steps_or_minus_one(&result.diverged_step);
    let shape = [result.batch, result.n_steps + 1, result.n_states];
    Ok((
        into_array(py, result.states, &shape)?,
        diverged.into_pyarray(py),
    ))
}

fn dense_layers(
    what: &'static str,
    layers: Vec<(PyReadonlyArrayDyn<'_, f64>, PyReadonlyArrayDyn<'_, f64>)>,
) -> PyResult<Vec<Dense>> {
    layers
        .iter()
        .map(|(w, b)| {
            let (w, w_shape) = view(what, w)?;
            let (b, b_shape) = view(what, b)?;
            if b_shape.len() != 1 {
                return Err(InvalidInputError::new_err(format!(
                    "{what}: a bias must be 1-D, got shape {b_shape:?}"
                )));
            }
            Dense::new(what, w, &w_shape, b).map_err(to_py_err)
        })
        .collect()
}

type Layers<'py> = Vec<(PyReadonlyArrayDyn<'py, f64>, PyReadonlyArrayDyn<'py, f64>)>;

/// A learned Koopman model in the native engine; built by `koopfast.KoopmanModel`.
#[pyclass(name = "NativeModel", module = "koopfast._core", frozen)]
pub struct PyNativeModel(KoopmanModel);

fn optional_array<'py>(
    py: Python<'py>,
    data: Vec<f64>,
    shape: &[usize],
) -> PyResult<Option<Bound<'py, PyArrayDyn<f64>>>> {
    if data.is_empty() && shape.iter().product::<usize>() != 0 {
        Ok(None)
    } else {
        into_array(py, data, shape).map(Some)
    }
}

fn diverged_array<'py>(py: Python<'py>, result: &Rollout) -> Bound<'py, PyArray1<i64>> {
    let d = steps_or_minus_one(&result.diverged_step);
    d.into_pyarray(py)
}

/// (states, lifted or None, inputs, diverged, cost, settled step or −1).
type ClosedLoopOut<'py> = (
    Bound<'py, PyArrayDyn<f64>>,
    Option<Bound<'py, PyArrayDyn<f64>>>,
    Bound<'py, PyArrayDyn<f64>>,
    Bound<'py, PyArray1<i64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<i64>>,
);

/// The arguments shared by both closed loops: the feedback law and how the result is scored.
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
struct LoopSpec<'py> {
    gain: PyReadonlyArrayDyn<'py, f64>,
    x_ref: Vec<f64>,
    u_ref: Vec<f64>,
    u_min: Option<Vec<f64>>,
    u_max: Option<Vec<f64>>,
    state_weight: Vec<f64>,
    input_weight: Vec<f64>,
    settle_tol: f64,
}

impl PyNativeModel {
    fn feedback(&self, spec: &LoopSpec<'_>) -> PyResult<(Feedback, Scoring)> {
        let (gain, gain_shape) = view("gain", &spec.gain)?;
        let feedback = Feedback::new(
            &self.0,
            gain,
            &gain_shape,
            &spec.x_ref,
            &spec.u_ref,
            spec.u_min.as_deref(),
            spec.u_max.as_deref(),
        )
        .map_err(to_py_err)?;
        let scoring = Scoring {
            state_weight: spec.state_weight.clone(),
            input_weight: spec.input_weight.clone(),
            x_ref: spec.x_ref.clone(),
            u_ref: spec.u_ref.clone(),
            settle_tol: spec.settle_tol,
        };
        Ok((feedback, scoring))
    }

    fn closed_loop_out<'py>(
        &self,
        py: Python<'py>,
        result: Rollout,
        scores: rollout::Scores,
        return_lifted: bool,
    ) -> PyResult<ClosedLoopOut<'py>> {
        let (b, k, m) = (result.batch, result.n_steps, self.0.n_inputs());
        let diverged = diverged_array(py, &result);
        let states = into_array(py, result.states, &[b, k + 1, self.0.n_states()])?;
        let lifted = optional_array(py, result.lifted, &[b, k + 1, self.0.n_lifted()])?
            .filter(|_| return_lifted);
        let inputs = into_array(py, result.inputs, &[b, k, m])?;
        let settled = steps_or_minus_one(&scores.settled_step);
        Ok((
            states,
            lifted,
            inputs,
            diverged,
            scores.cost.into_pyarray(py),
            settled.into_pyarray(py),
        ))
    }
}

#[pymethods]
impl PyNativeModel {
    #[new]
    #[pyo3(signature = (kind, k, b, x_eq, norm_mean, norm_std, activation, encoder, decoder))]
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
    ) -> PyResult<Self> {
        let activation = Activation::parse(activation).map_err(to_py_err)?;
        let mut nets = encoder
            .into_iter()
            .map(|layers| {
                Mlp::new("encoder", dense_layers("encoder", layers)?, activation).map_err(to_py_err)
            })
            .collect::<PyResult<Vec<_>>>()?;
        let lifting = match kind {
            "linear" => Lifting::Linear,
            "rldk" => Lifting::Rldk { psi: nets },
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
                    "kind: expected 'rldk', 'autoencoder' or 'linear', got {other:?}"
                )))
            }
        };
        let (k, k_shape) = view("K", &k)?;
        let (b, b_shape) = view("B", &b)?;
        KoopmanModel::new(
            lifting, k, &k_shape, b, &b_shape, &x_eq, &norm_mean, &norm_std,
        )
        .map(Self)
        .map_err(to_py_err)
    }

    /// Open-loop rollout; returns (states, lifted or None, diverged step or −1).
    #[pyo3(signature = (x0, u, correct, return_lifted, threads))]
    #[allow(clippy::type_complexity)]
    fn rollout<'py>(
        &self,
        py: Python<'py>,
        x0: PyReadonlyArrayDyn<'py, f64>,
        u: PyReadonlyArrayDyn<'py, f64>,
        correct: bool,
        return_lifted: bool,
        threads: Option<usize>,
    ) -> PyResult<(
        Bound<'py, PyArrayDyn<f64>>,
        Option<Bound<'py, PyArrayDyn<f64>>>,
        Bound<'py, PyArray1<i64>>,
    )> {
        let (x0, x0_shape) = view("x0", &x0)?;
        let (u, u_shape) = view("u", &u)?;
        let opts = RolloutOptions {
            correct,
            return_lifted,
            threads,
        };
        let result = py
            .detach(|| rollout::rollout(&self.0, x0, &x0_shape, u, &u_shape, &opts))
            .map_err(to_py_err)?;
        let (b, k) = (result.batch, result.n_steps);
        let diverged = diverged_array(py, &result);
        let states = into_array(py, result.states, &[b, k + 1, self.0.n_states()])?;
        let lifted = optional_array(py, result.lifted, &[b, k + 1, self.0.n_lifted()])?;
        Ok((states, lifted.filter(|_| return_lifted), diverged))
    }

    /// Feedback loop on the model; `spec` is a dict with gain, x_ref, u_ref, u_min, u_max,
    /// state_weight, input_weight, settle_tol.
    #[pyo3(signature = (spec, x0, n_steps, correct, return_lifted, threads))]
    #[allow(clippy::too_many_arguments)]
    fn closed_loop_model<'py>(
        &self,
        py: Python<'py>,
        spec: LoopSpec<'py>,
        x0: PyReadonlyArrayDyn<'py, f64>,
        n_steps: usize,
        correct: bool,
        return_lifted: bool,
        threads: Option<usize>,
    ) -> PyResult<ClosedLoopOut<'py>> {
        let (feedback, scoring) = self.feedback(&spec)?;
        let (x0, x0_shape) = view("x0", &x0)?;
        let opts = RolloutOptions {
            correct,
            return_lifted,
            threads,
        };
        let (n, m) = (self.0.n_states(), self.0.n_inputs());
        let (result, scores) = py
            .detach(|| {
                let result =
                    rollout::closed_loop_model(&self.0, &feedback, x0, &x0_shape, n_steps, &opts)?;
                let scores = rollout::score(&result, n, m, &scoring, threads)?;
                Ok((result, scores))
            })
            .map_err(to_py_err)?;
        self.closed_loop_out(py, result, scores, return_lifted)
    }

    /// u `(batch, n_inputs)`: the feedback law of `spec` at states x `(batch, n_states)`.
    #[pyo3(signature = (spec, x, threads))]
    fn feedback_inputs<'py>(
        &self,
        py: Python<'py>,
        spec: LoopSpec<'py>,
        x: PyReadonlyArrayDyn<'py, f64>,
        threads: Option<usize>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        let (feedback, _) = self.feedback(&spec)?;
        let (x, shape) = view("x", &x)?;
        let x = x.to_vec();
        let u = py
            .detach(|| feedback.inputs(&self.0, &x, &shape, threads))
            .map_err(to_py_err)?;
        into_array(
            py,
            u,
            &[shape.first().copied().unwrap_or(0), self.0.n_inputs()],
        )
    }

    /// (cost, settled step or −1) of a closed loop run elsewhere (a plant defined in Python):
    /// states `(batch, n_steps + 1, n_states)`, inputs `(batch, n_steps, n_inputs)`, and per
    /// trajectory its divergence step or −1; `spec` as for `closed_loop_model`.
    #[pyo3(signature = (spec, states, inputs, diverged, threads))]
    fn score<'py>(
        &self,
        py: Python<'py>,
        spec: LoopSpec<'py>,
        states: PyReadonlyArrayDyn<'py, f64>,
        inputs: PyReadonlyArrayDyn<'py, f64>,
        diverged: Vec<i64>,
        threads: Option<usize>,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<i64>>)> {
        let (_, scoring) = self.feedback(&spec)?;
        let (n, m) = (self.0.n_states(), self.0.n_inputs());
        let (xs, xs_shape) = view("states", &states)?;
        let (us, us_shape) = view("inputs", &inputs)?;
        let consistent = xs_shape.len() == 3
            && us_shape.len() == 3
            && xs_shape[2] == n
            && us_shape[2] == m
            && us_shape[0] == xs_shape[0]
            && us_shape[1] + 1 == xs_shape[1]
            && diverged.len() == xs_shape[0];
        if !consistent {
            return Err(InvalidInputError::new_err(format!(
                "states/inputs: expected (batch, n_steps + 1, {n}) and (batch, n_steps, {m}) with one divergence step per trajectory, got {xs_shape:?}, {us_shape:?} and {}",
                diverged.len()
            )));
        }
        let result = Rollout {
            states: xs.to_vec(),
            lifted: vec![],
            inputs: us.to_vec(),
            diverged_step: diverged.iter().map(|d| usize::try_from(*d).ok()).collect(),
            batch: xs_shape[0],
            n_steps: us_shape[1],
        };
        let scores = py
            .detach(|| rollout::score(&result, n, m, &scoring, threads))
            .map_err(to_py_err)?;
        let settled = steps_or_minus_one(&scores.settled_step);
        Ok((scores.cost.into_pyarray(py), settled.into_pyarray(py)))
    }

    /// Feedback loop on the true system; `spec` as for `closed_loop_model`.
    #[pyo3(signature = (system, spec, x0, n_steps, dt, process_noise_var, measurement_noise_var, seed, threads))]
    #[allow(clippy::too_many_arguments)]
    fn closed_loop_plant<'py>(
        &self,
        py: Python<'py>,
        system: &Bound<'py, PyAny>,
        spec: LoopSpec<'py>,
        x0: PyReadonlyArrayDyn<'py, f64>,
        n_steps: usize,
        dt: f64,
        process_noise_var: Vec<f64>,
        measurement_noise_var: Vec<f64>,
        seed: u64,
        threads: Option<usize>,
    ) -> PyResult<ClosedLoopOut<'py>> {
        let sys = any_system(system)?;
        let (feedback, scoring) = self.feedback(&spec)?;
        let (x0, x0_shape) = view("x0", &x0)?;
        let opts = PlantOptions {
            dt,
            process_noise_var,
            measurement_noise_var,
            seed,
            threads,
        };
        let (n, m) = (self.0.n_states(), self.0.n_inputs());
        let (result, scores) = py
            .detach(|| {
                let result = with_system!(&sys, s => rollout::closed_loop_plant(&self.0, &feedback, s, x0, &x0_shape, n_steps, &opts))?;
                let scores = rollout::score(&result, n, m, &scoring, threads)?;
                Ok((result, scores))
            })
            .map_err(to_py_err)?;
        self.closed_loop_out(py, result, scores, false)
    }

    /// Lifted dimension.
    #[getter]
    fn n_lifted(&self) -> usize {
        self.0.n_lifted()
    }
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("InvalidInputError", m.py().get_type::<InvalidInputError>())?;
    m.add("DivergenceError", m.py().get_type::<DivergenceError>())?;
    m.add_class::<PyPendulum>()?;
    m.add_class::<PyVanDerPol>()?;
    m.add_class::<PyDuffing>()?;
    m.add_class::<PyCartPole>()?;
    m.add_function(wrap_pyfunction!(simulate, m)?)?;
    m.add_class::<PyNativeModel>()?;
    Ok(())
}
