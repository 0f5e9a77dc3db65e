//! Checks shared by simulation, rollouts and closed loops: shapes and lengths of the batch-major
//! inputs, noise variances, and whether an output fits in memory before it is allocated.

use crate::error::{check_shape, Error, Result};

pub(crate) fn noise_std(what: &str, var: &[f64], n_states: usize) -> Result<Vec<f64>> {
    let std: Vec<f64> = match var.len() {
        0 => return Ok(vec![]),
        1 => vec![var[0]; n_states],
        len if len == n_states => var.to_vec(),
        len => {
            return Err(Error::value(
                what,
                format!("expected a scalar or {n_states} variances (one per state), got {len}"),
            ))
        }
    };
    if let Some(bad) = std.iter().find(|v| !(v.is_finite() && **v >= 0.0)) {
        return Err(Error::value(
            what,
            format!("variances must be finite and >= 0, got {bad}"),
        ));
    }
    if std.iter().all(|v| *v == 0.0) {
        return Ok(vec![]);
    }
    Ok(std.iter().map(|v| v.sqrt()).collect())
}

/// Checks the shared arguments of batch kernels; returns (batch, n_steps).
pub(crate) fn check_x0_u(
    x0_shape: &[usize],
    u_shape: &[usize],
    n_states: usize,
    n_inputs: usize,
) -> Result<(usize, usize)> {
    check_shape(
        "x0",
        x0_shape,
        &[None, Some(n_states)],
        &["batch", "n_states"],
    )?;
    let batch = x0_shape[0];
    check_shape(
        "u",
        u_shape,
        &[Some(batch), None, Some(n_inputs)],
        &["batch", "n_steps", "n_inputs"],
    )?;
    Ok((batch, u_shape[1]))
}

/// Checks that a C-ordered buffer matches its declared shape.
pub(crate) fn check_len(what: &'static str, data: &[f64], shape: &[usize]) -> Result<()> {
    let expected = shape.iter().try_fold(1usize, |a, d| a.checked_mul(*d));
    match expected {
        Some(len) if len == data.len() => Ok(()),
        _ => Err(Error::value(
            what,
            format!(
                "buffer of {} values does not match shape {:?}",
                data.len(),
                shape
            ),
        )),
    }
}

/// Bytes of memory the OS reports as available (Linux `MemAvailable`), if known.
fn available_memory() -> Option<u64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = info.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    kib.checked_mul(1024)
}

/// Refuses, before allocating, outputs of `values` f64s that exceed the available memory;
/// `what()` describes them (built only for the message).
pub(crate) fn check_memory(values: u128, what: impl FnOnce() -> String) -> Result<()> {
    let bytes = values.saturating_mul(8);
    let gib = |b: f64| format!("{:.1} GiB", b / 2f64.powi(30));
    match available_memory() {
        Some(available) if bytes > u128::from(available) => Err(Error::TooLarge {
            what: what(),
            needed: gib(bytes as f64),
            limit: format!("but only {} of memory is available", gib(available as f64)),
        }),
        _ => Ok(()),
    }
}

/// Element count of an output, or an error if it cannot be addressed.
pub(crate) fn output_len(dims: &[usize]) -> Result<usize> {
    dims.iter()
        .try_fold(1usize, |a, d| a.checked_mul(*d))
        .filter(|n| n.checked_mul(8).is_some())
        .ok_or_else(|| Error::TooLarge {
            what: format!("shape {dims:?}"),
            needed: "more bytes than a pointer can address".to_string(),
            limit: "which cannot be allocated".to_string(),
        })
}
