//! The exceptions of the core and the mapping of core errors to them. Both are registered under
//! `koopfast.errors`, where Python re-exports them, so they pickle by reference and cross process
//! boundaries (multiprocessing, Ray) like the exceptions defined in Python.

use pyo3::create_exception;
use pyo3::exceptions::{PyArithmeticError, PyRuntimeError, PyValueError};
use pyo3::PyErr;

use crate::error::Error;

create_exception!(
    koopfast.errors,
    InvalidInputError,
    PyValueError,
    "An argument has the wrong shape, type or value."
);
create_exception!(
    koopfast.errors,
    DivergenceError,
    PyArithmeticError,
    "A computation left the finite range."
);

/// The Python exception for a core error.
pub fn to_py_err(err: Error) -> PyErr {
    let message = err.to_string();
    match err {
        Error::ThreadPool { .. } => PyRuntimeError::new_err(message),
        Error::Shape { .. }
        | Error::Value { .. }
        | Error::NonFinite { .. }
        | Error::TooLarge { .. } => InvalidInputError::new_err(message),
    }
}
