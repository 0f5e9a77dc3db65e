//! Feedback laws and scoring as Python objects: `LinearLaw` (the LQR law) and `MpcLaw` (model
//! predictive control), each built for one native model by `NativeModel.linear_law` /
//! `NativeModel.mpc_law`, and `Scoring` (how a closed loop is rated). The loops in `model` take
//! any law through [`AnyLaw`] and dispatch once, outside the hot loop.

use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use super::convert::tables_to_py;
use super::errors::to_py_err;
use crate::export::linear_law_tables;

use crate::law::{LawRun, LinearFeedback};
use crate::mpc::MpcLaw;
use crate::scoring::Scoring;

/// u = clamp(u_ref − G (Φ(x) − Φ(x_ref)), u_min, u_max), built for one model by
/// `NativeModel.linear_law`.
#[pyclass(name = "LinearLaw", module = "koopfast._core", frozen)]
pub struct PyLinearLaw(pub(crate) LinearFeedback);

/// A constrained MPC on a linear predictor, built for one model by `NativeModel.mpc_law`.
#[pyclass(name = "MpcLaw", module = "koopfast._core", frozen)]
pub struct PyMpcLaw(pub(crate) MpcLaw);

#[pymethods]
impl PyLinearLaw {
    /// The law's numbers for a code generator (`crate::export::linear_law_tables`): (arrays,
    /// settings).
    fn tables<'py>(&self, py: Python<'py>) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyDict>)> {
        tables_to_py(py, linear_law_tables(&self.0))
    }
}

#[pymethods]
impl PyMpcLaw {
    /// The MPC's numbers for a code generator (`MpcLaw::tables`): (arrays, settings); an
    /// `InvalidInputError` for a time-varying MPC.
    fn tables<'py>(&self, py: Python<'py>) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyDict>)> {
        tables_to_py(py, self.0.tables().map_err(to_py_err)?)
    }
}

/// How a closed loop is rated: state and input weights (C order), references, settling tolerance.
#[pyclass(name = "Scoring", module = "koopfast._core", frozen)]
pub struct PyScoring(pub(crate) Scoring);

#[pymethods]
impl PyScoring {
    #[new]
    #[pyo3(signature = (state_weight, input_weight, x_ref, u_ref, settle_tol))]
    fn new(
        state_weight: Vec<f64>,
        input_weight: Vec<f64>,
        x_ref: Vec<f64>,
        u_ref: Vec<f64>,
        settle_tol: f64,
    ) -> Self {
        Self(Scoring {
            state_weight,
            input_weight,
            x_ref,
            u_ref,
            settle_tol,
        })
    }
}

/// A law stepped one step at a time by a loop whose plant runs in Python, with each trajectory's
/// memory kept between steps; built by `NativeModel.law_run`.
#[pyclass(name = "LawRun", module = "koopfast._core")]
pub struct PyLawRun {
    pub(crate) run: AnyRun,
    /// The failed solves so far over every trajectory, as of the last `law_run_inputs`.
    #[pyo3(get)]
    pub(crate) failed: u64,
}

/// The run of one kind of law.
pub(crate) enum AnyRun {
    Linear(LawRun<LinearFeedback>),
    Mpc(LawRun<MpcLaw>),
}

/// A law passed from Python, borrowed for one call.
pub(crate) enum AnyLaw<'py> {
    Linear(Bound<'py, PyLinearLaw>),
    Mpc(Bound<'py, PyMpcLaw>),
}

impl<'py> AnyLaw<'py> {
    pub(crate) fn extract(law: &Bound<'py, PyAny>) -> PyResult<Self> {
        if let Ok(l) = law.cast::<PyLinearLaw>() {
            return Ok(Self::Linear(l.clone()));
        }
        if let Ok(l) = law.cast::<PyMpcLaw>() {
            return Ok(Self::Mpc(l.clone()));
        }
        Err(PyTypeError::new_err(format!(
            "law: expected a koopfast._core law (LinearLaw, MpcLaw), got {}",
            law.get_type().name()?
        )))
    }
}

/// Runs `$body` with `$l` bound to the concrete law inside `$any`.
macro_rules! with_law {
    ($any:expr, $l:ident => $body:expr) => {
        match $any {
            $crate::python::law::AnyLaw::Linear(inner) => {
                let $l = &inner.get().0;
                $body
            }
            $crate::python::law::AnyLaw::Mpc(inner) => {
                let $l = &inner.get().0;
                $body
            }
        }
    };
}
pub(crate) use with_law;
