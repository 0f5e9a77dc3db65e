//! Arrays across the boundary. Inputs are copied out of numpy before the interpreter is
//! detached: another Python thread may write to an array while Rust works, and a borrowed slice
//! would then alias a mutation (the open soundness question of rust-numpy#497). The copy costs
//! one pass over the inputs; the outputs, usually far larger, are moved into numpy without one.

use numpy::{
    IntoPyArray, PyArray1, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use super::errors::InvalidInputError;
use crate::export::Tables;

/// A C-contiguous float64 array, owned by Rust, with its shape.
pub struct Owned {
    pub data: Vec<f64>,
    pub shape: Vec<usize>,
}

/// Copies `array` (C-contiguous float64, as the Python wrappers guarantee) out of numpy.
pub fn owned(what: &str, array: &PyReadonlyArrayDyn<'_, f64>) -> PyResult<Owned> {
    let slice = array.as_slice().map_err(|_| {
        InvalidInputError::new_err(format!("{what}: expected a C-contiguous float64 array"))
    })?;
    Ok(Owned {
        data: slice.to_vec(),
        shape: array.shape().to_vec(),
    })
}

/// Steps (a divergence or settling step) in numpy's convention: the step, or −1 for none.
pub fn steps_array<'py>(py: Python<'py>, steps: &[Option<usize>]) -> Bound<'py, PyArray1<i64>> {
    let steps: Vec<i64> = steps.iter().map(|d| d.map_or(-1, |k| k as i64)).collect();
    steps.into_pyarray(py)
}

/// `data` as a numpy array of `shape`, without a copy.
pub fn into_array<'py>(
    py: Python<'py>,
    data: Vec<f64>,
    shape: &[usize],
) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    data.into_pyarray(py).reshape(shape.to_vec())
}

/// `tables` as (a dict of numpy arrays, a dict of settings).
pub fn tables_to_py<'py>(
    py: Python<'py>,
    tables: Tables,
) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyDict>)> {
    let arrays = PyDict::new(py);
    for (name, shape, values) in tables.arrays {
        arrays.set_item(name, into_array(py, values, &shape)?)?;
    }
    let settings = PyDict::new(py);
    for (name, value) in tables.settings {
        settings.set_item(name, value)?;
    }
    Ok((arrays, settings))
}
