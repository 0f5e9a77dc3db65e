//! The only code that touches pyo3 and numpy: the `koopfast._core` module. `errors` maps core
//! errors to Python exceptions, `convert` moves arrays across the boundary, `systems` holds the
//! built-in systems and simulation, `model` the native Koopman model, its closed loops and the
//! result classes, `law` the feedback laws and scoring they take.
//!
//! Arrays arrive coerced to C-contiguous float64 by the Python wrappers; shapes are checked by the
//! core, which names the offending argument. Heavy work runs with the thread detached from the
//! interpreter, so other Python threads keep running.

mod convert;
mod errors;
mod law;
mod model;
mod systems;

use pyo3::prelude::*;

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add(
        "InvalidInputError",
        py.get_type::<errors::InvalidInputError>(),
    )?;
    m.add("DivergenceError", py.get_type::<errors::DivergenceError>())?;
    m.add_class::<systems::PyPendulum>()?;
    m.add_class::<systems::PyVanDerPol>()?;
    m.add_class::<systems::PyDuffing>()?;
    m.add_class::<systems::PyCartPole>()?;
    m.add_class::<systems::PyDcMotor>()?;
    m.add_class::<systems::PyTrajectories>()?;
    m.add_function(wrap_pyfunction!(systems::simulate, m)?)?;
    m.add_function(wrap_pyfunction!(systems::central_difference_steps, m)?)?;
    m.add("CENTRAL_DIFFERENCE_STEP", crate::CENTRAL_DIFFERENCE_STEP)?;
    m.add_class::<model::PyNativeModel>()?;
    m.add_class::<law::PyLinearLaw>()?;
    m.add_class::<law::PyMpcLaw>()?;
    m.add_class::<law::PyLawRun>()?;
    m.add_class::<law::PyScoring>()?;
    m.add_class::<model::PyRolloutArrays>()?;
    m.add_class::<model::PyClosedLoopArrays>()?;
    m.add_class::<model::PyScores>()?;
    Ok(())
}
