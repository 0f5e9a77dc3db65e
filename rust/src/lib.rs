//! # koopfast core
//!
//! The fast half of koopfast: batched simulation of controlled nonlinear systems (classical RK4
//! with a zero-order-hold input, process and measurement noise). The Python package
//! (`koopfast`, built by maturin with the `python` feature) wraps it; without that feature this is a
//! pure Rust crate, so `cargo test` and `cargo bench` need no Python.
//!
//! ## Arrays
//! All buffers are `f64`, C order, batch-major:
//! x0 `(batch, n_states)`, u `(batch, n_steps, n_inputs)`, trajectories
//! `(batch, n_steps + 1, n_states)` with index 0 = x0. Functions take a flat slice plus its shape.
//!
//! ## Determinism
//! Each trajectory is computed by one task with its own random streams keyed by
//! (seed, trajectory), so results are bit-identical for any thread count.
#![deny(missing_docs)]

pub mod error;
pub mod fastmath;
pub mod integrate;
pub mod parallel;
pub mod systems;

#[cfg(feature = "python")]
mod python;

pub use error::{Error, Result};
pub use integrate::{rk4_step, simulate, SimulateOptions, Trajectories};
pub use systems::{AnySystem, CartPole, Duffing, Pendulum, System, VanDerPol};
