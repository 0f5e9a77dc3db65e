//! The one error type of the core. Every variant carries the numbers a user needs to find the
//! problem; the Python bindings map shape, value and too-large errors to `InvalidInputError` (a
//! `ValueError`: the request names its size) and a failed thread pool to `RuntimeError`.
//! Divergence is not an error here: a diverging trajectory is NaN from that step on and its step
//! is reported, so the rest of the batch stands.

/// Result alias used throughout the crate.
pub type Result<T> = std::result::Result<T, Error>;

/// Everything the core can refuse or report.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// An array has the wrong number of dimensions or the wrong extent.
    #[error("{what}: expected shape {expected}, got {found}")]
    Shape {
        /// The argument's name.
        what: &'static str,
        /// The expected shape, e.g. `(batch, 2)`.
        expected: String,
        /// The shape received.
        found: String,
    },
    /// A scalar or parameter is out of its domain.
    #[error("{what}: {reason}")]
    Value {
        /// The argument's name.
        what: String,
        /// What was wrong and what was expected.
        reason: String,
    },
    /// An input array holds NaN or ±inf.
    #[error("{what} holds a non-finite value ({value}) at index {index:?}")]
    NonFinite {
        /// The argument's name.
        what: &'static str,
        /// The multi-index of the first offending element.
        index: Vec<usize>,
        /// The offending value.
        value: f64,
    },
    /// An output would not fit in memory (or cannot be addressed); refused before allocating.
    #[error("the result ({what}) needs {needed}, {limit}; split the batch or shorten the horizon (n_steps)")]
    TooLarge {
        /// The output's dimensions, e.g. `batch × (n_steps + 1) × n_states`.
        what: String,
        /// Its size, e.g. `7.5 GiB`.
        needed: String,
        /// What it exceeds, e.g. `only 3.2 GiB of memory is available`.
        limit: String,
    },
    /// The requested thread pool could not be built.
    #[error("threads: could not build a pool of {threads} threads: {reason}")]
    ThreadPool {
        /// Requested number of threads.
        threads: usize,
        /// The reason rayon gave.
        reason: String,
    },
}

impl Error {
    /// Shorthand for [`Error::Value`].
    pub fn value(what: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::Value {
            what: what.into(),
            reason: reason.into(),
        }
    }
}

/// Formats a shape as `(a, b, c)`.
pub fn shape_str(shape: &[usize]) -> String {
    let parts: Vec<String> = shape.iter().map(ToString::to_string).collect();
    if parts.len() == 1 {
        format!("({},)", parts[0])
    } else {
        format!("({})", parts.join(", "))
    }
}

/// Checks that `data` has `shape` (given as named dimensions for the message).
pub fn check_shape(
    what: &'static str,
    shape: &[usize],
    expected: &[Option<usize>],
    names: &[&str],
) -> Result<()> {
    let matches = shape.len() == expected.len()
        && shape
            .iter()
            .zip(expected)
            .all(|(s, e)| e.map_or(true, |e| *s == e));
    if matches {
        return Ok(());
    }
    let expected_str: Vec<String> = expected
        .iter()
        .zip(names)
        .map(|(e, n)| match e {
            Some(v) => format!("{n}={v}"),
            None => n.to_string(),
        })
        .collect();
    Err(Error::Shape {
        what,
        expected: format!("({})", expected_str.join(", ")),
        found: shape_str(shape),
    })
}

/// Returns an error naming the first non-finite element of a C-ordered array of `shape`.
#[allow(clippy::eq_op)] // `v - v` is the finiteness test, on purpose
pub fn check_finite(what: &'static str, data: &[f64], shape: &[usize]) -> Result<()> {
    // v - v is 0 for finite v and NaN otherwise: a branch-free, vectorisable scan for the common case.
    if data.iter().fold(0.0, |acc, v| acc + (v - v)) == 0.0 {
        return Ok(());
    }
    match data.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(flat) => {
            let mut index = vec![0; shape.len()];
            let mut rest = flat;
            for (axis, extent) in shape.iter().enumerate().rev() {
                index[axis] = rest % extent.max(&1);
                rest /= extent.max(&1);
            }
            Err(Error::NonFinite {
                what,
                index,
                value: data[flat],
            })
        }
    }
}
