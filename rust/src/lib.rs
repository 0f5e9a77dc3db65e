//! # koopfast core
//!
//! The fast half of koopfast: batched simulation of controlled nonlinear systems (classical RK4
//! with a zero-order-hold input, process and measurement noise), learned lifted linear models with
//! their MLP liftings, rollouts with and without per-step correction, and closed loops under
//! lifted-state feedback on the model or on the true plant. The Python package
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
// Lane-wise kernels index several arrays by the same lane/state counter, and `!(a < b)` is used on
// purpose so that NaN takes the failing branch.
#![allow(clippy::needless_range_loop, clippy::neg_cmp_op_on_partial_ord)]

mod arguments;
mod batch;
pub mod dictionary;
pub mod error;
pub mod export;
pub mod fastmath;
pub mod integrate;
pub mod koopman;
pub mod law;
pub mod layers;
pub mod loops;
pub mod mpc;
pub mod parallel;
pub mod qp;
pub mod rollout;
pub mod scoring;
mod simd;
pub mod systems;

#[cfg(feature = "python")]
mod python;

pub use dictionary::Dictionary;
pub use error::{Error, Result};
pub use integrate::{
    central_difference_step, rk4_step, simulate, PlantOptions, Trajectories,
    CENTRAL_DIFFERENCE_STEP,
};
pub use koopman::{KoopmanModel, Lifting};
pub use law::{
    law_inputs, Block, FeedbackLaw, LawRun, LinearFeedback, OpenLoop, SolverFailure, SolverFailures,
};
pub use layers::{Activation, Dense, Mlp};
pub use loops::{closed_loop_model, closed_loop_plant};
pub use mpc::{
    CondensedMpc, Linearisation, LtvMpc, MpcLaw, MpcSettings, Predictor, PredictorState, Reference,
    StepModel,
};
pub use rollout::{lift, rollout, Rollout, RolloutOptions};
pub use scoring::{score, Scores, Scoring};
pub use systems::{AnySystem, CartPole, DcMotor, Duffing, Pendulum, System, VanDerPol};
