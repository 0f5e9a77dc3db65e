//! Model predictive control on a linear predictor, condensed into one dense QP per step.
//!
//! The predictor is z⁺ = A z + B u + c with output y = C z + y₀; over a horizon of N steps the
//! controller minimises
//!
//! Σₖ₌₁ᴺ (yₖ − rₖ)ᵀ Qₖ (yₖ − rₖ) + Σₖ₌₀ᴺ⁻¹ (uₖ − u_ref)ᵀ R (uₖ − u_ref) + ρ Σᵢ (sᵢ² + sᵢ),
//!
//! with Qₖ = Q and Q_N the terminal weight, subject to hard input bounds u_min ≤ uₖ ≤ u_max,
//! optional rate bounds |uₖ − uₖ₋₁| ≤ du_max (u₋₁ the input applied last), and soft output bounds
//! y_min − s ≤ yₖ ≤ y_max + s with one slack sᵢ ≥ 0 per bounded output, so the QP is always
//! feasible. Condensing eliminates the states: Y = Ψ z₀ + Θ U + Ξ, so the Hessian (ΘᵀQ̄Θ + R̄ for
//! U, ρ I for the slacks) is fixed and factorised once; each step only forms the linear term and
//! the bounds from z₀, the reference and u₋₁ and solves the QP ([`crate::qp`]), warm-started from
//! the previous step's active set shifted by one step. The first input is applied (receding
//! horizon). [`MpcLaw`] is this controller as a [`crate::FeedbackLaw`].
//!
//! By concern: `problem` (the settings, the constraint rows and the condensing of a prediction
//! into one QP), `condensed` (the MPC of a time-invariant predictor, condensed once), `ltv` (the
//! time-varying MPC of a one-step model: a learned corrected map, or a plant's RK4 step with its
//! central-difference Jacobians), `as_law` (the MPC as a feedback law, with its per-trajectory
//! memory and failure counts) and `export` (its numbers for a code generator).

mod as_law;
mod condensed;
mod export;
mod ltv;
mod problem;
#[cfg(test)]
mod tests;

pub use as_law::{MpcLaw, MpcMemory};
pub use condensed::CondensedMpc;
pub use ltv::{Linearisation, LtvMpc, StepModel};
pub use problem::{MpcSettings, Predictor, PredictorState, Reference};
