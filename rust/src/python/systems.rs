//! The built-in systems as Python classes (frozen, picklable, compared by value) and batched RK4
//! simulation of them.

use numpy::{PyArray1, PyArrayDyn, PyReadonlyArrayDyn};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};

use super::convert::{into_array, owned, steps_array};
use super::errors::to_py_err;
use crate::integrate::{simulate as simulate_core, PlantOptions};
use crate::systems::{AnySystem, CartPole, DcMotor, Duffing, Pendulum, System, VanDerPol};
use crate::with_system;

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
    "Planar pendulum, input as angular acceleration: θ̈ = −(g/L)·sin θ − c·θ̇ + u. State [θ, θ̇].\n\nParameters\n----------\ng : float\n    Gravity (finite).\nlength : float\n    L (finite, > 0).\ndamping : float\n    c (finite).\n\nRaises\n------\nInvalidInputError\n    For a parameter outside its domain, naming it."
);
py_system!(
    PyVanDerPol,
    "VanDerPol",
    VanDerPol,
    (mu = 1.0),
    "Forced Van der Pol oscillator: ẍ = μ(1 − x²)ẋ − x + u. State [x, ẋ].\n\nParameters\n----------\nmu : float\n    μ (finite).\n\nRaises\n------\nInvalidInputError\n    For a parameter outside its domain, naming it."
);
py_system!(
    PyDuffing,
    "Duffing",
    Duffing,
    (alpha = -1.0, beta = 1.0, delta = 0.3),
    "Forced Duffing oscillator: ẍ = −δẋ − αx − βx³ + u. State [x, ẋ].\n\nParameters\n----------\nalpha, beta, delta : float\n    α, β, δ (finite).\n\nRaises\n------\nInvalidInputError\n    For a parameter outside its domain, naming it."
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
    "Frictionless cart-pole, θ = 0 upright, input a force on the cart. State [p, ṗ, θ, θ̇].\n\nParameters\n----------\ngravity : float\n    Finite.\ncart_mass, pole_mass, pole_length : float\n    Finite and > 0.\n\nRaises\n------\nInvalidInputError\n    For a parameter outside its domain, naming it."
);
py_system!(
    PyDcMotor,
    "DcMotor",
    DcMotor,
    (
        current_decay = 39.3153,
        current_coupling = 32.2293,
        current_drive = 19.10828025,
        speed_decay = 1.6599,
        speed_coupling = 22.9478,
        load = 3.333333333
    ),
    "Bilinear DC motor of Korda & Mezić (2018), scaled (x₁ = current/10, x₂ = speed/100, u = control/4, −1 <= u <= 1): ẋ₁ = −a₁x₁ − b₁x₂u + c₁, ẋ₂ = −a₂x₂ + b₂x₁u − c₂. State [x₁, x₂].\n\nParameters\n----------\ncurrent_decay, current_coupling, current_drive : float\n    a₁, b₁, c₁ (finite).\nspeed_decay, speed_coupling, load : float\n    a₂, b₂, c₂ (finite).\n\nRaises\n------\nInvalidInputError\n    For a parameter outside its domain, naming it."
);

pub fn any_system(obj: &Bound<'_, PyAny>) -> PyResult<AnySystem> {
    if let Ok(s) = obj.cast::<PyPendulum>() {
        return Ok(AnySystem::Pendulum(s.get().0));
    }
    if let Ok(s) = obj.cast::<PyDcMotor>() {
        return Ok(AnySystem::DcMotor(s.get().0));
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
        "system: expected a koopfast system (Pendulum, VanDerPol, Duffing, CartPole, DcMotor), got {}",
        obj.get_type().name()?
    )))
}

/// What `simulate` returns: the states, and per trajectory its first non-finite step or −1.
#[pyclass(name = "Trajectories", module = "koopfast._core", frozen)]
pub struct PyTrajectories {
    /// States `(batch, n_steps + 1, n_states)`, NaN from a divergence on.
    #[pyo3(get)]
    states: Py<PyArrayDyn<f64>>,
    /// Per trajectory, the first non-finite step, or −1.
    #[pyo3(get)]
    diverged: Py<PyArray1<i64>>,
}

/// Batched RK4 simulation; see `koopfast.simulate` for the documented wrapper.
#[pyfunction]
#[pyo3(signature = (system, x0, u, dt, process_noise_var, measurement_noise_var, seed, threads))]
#[allow(clippy::too_many_arguments)]
pub fn simulate(
    py: Python<'_>,
    system: &Bound<'_, PyAny>,
    x0: PyReadonlyArrayDyn<'_, f64>,
    u: PyReadonlyArrayDyn<'_, f64>,
    dt: f64,
    process_noise_var: Vec<f64>,
    measurement_noise_var: Vec<f64>,
    seed: u64,
    threads: Option<usize>,
) -> PyResult<PyTrajectories> {
    let sys = any_system(system)?;
    let (x0, u) = (owned("x0", &x0)?, owned("u", &u)?);
    let opts = PlantOptions {
        dt,
        process_noise_var,
        measurement_noise_var,
        seed,
        threads,
    };
    let result = py
        .detach(|| with_system!(&sys, s => simulate_core(s, &x0.data, &x0.shape, &u.data, &u.shape, &opts)))
        .map_err(to_py_err)?;
    let shape = [result.batch, result.n_steps + 1, result.n_states];
    Ok(PyTrajectories {
        states: into_array(py, result.states, &shape)?.unbind(),
        diverged: steps_array(py, &result.diverged_step).unbind(),
    })
}

/// The step of a central difference in each of `values`: `base` · max(1, |v|)
/// (`crate::central_difference_step`), the one rule of the Rust and the Python Jacobians.
#[pyfunction]
#[pyo3(signature = (values, base=crate::CENTRAL_DIFFERENCE_STEP))]
pub fn central_difference_steps(values: Vec<f64>, base: f64) -> Vec<f64> {
    values
        .iter()
        .map(|v| crate::central_difference_step(*v, base))
        .collect()
}
