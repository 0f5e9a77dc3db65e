//! Controlled ODEs ẋ = f(x, u) behind one trait.
//!
//! | system | state x | input u | f |
//! |---|---|---|---|
//! | [`Pendulum`] | [θ, θ̇] | angular acceleration | θ̈ = −(g/L)·sin θ − c·θ̇ + u |
//! | [`VanDerPol`] | [x, ẋ] | force | ẍ = μ(1 − x²)ẋ − x + u |
//! | [`Duffing`] | [x, ẋ] | force | ẍ = −δẋ − αx − βx³ + u |
//! | [`CartPole`] | [p, ṗ, θ, θ̇], θ = 0 upright | force on the cart | see [`CartPole`] |
//!
//! The pendulum's sine is [`crate::fastmath::sin`] in both the scalar and the lane-wise form, so
//! every code path produces the same bits.

use crate::error::{Error, Result};
use crate::fastmath::{self, Lanes, LANES};

/// States up to which [`rk4_step`](crate::rk4_step) and [`System::deriv_lanes`] keep their
/// scratch on the stack; larger systems use the heap (same arithmetic, same results).
pub const STACK_STATES: usize = 16;

/// A controlled ODE with named real parameters.
pub trait System: Sync + Send {
    /// Short lowercase name, e.g. `"pendulum"`.
    fn name(&self) -> &'static str;
    /// Length of the state vector.
    fn n_states(&self) -> usize;
    /// Length of the input vector.
    fn n_inputs(&self) -> usize;
    /// The parameters as (name, value) pairs, in constructor order.
    fn parameters(&self) -> Vec<(&'static str, f64)>;
    /// Writes ẋ = f(x, u) into `dx` (all slices sized `n_states` / `n_inputs`).
    fn deriv(&self, x: &[f64], u: &[f64], dx: &mut [f64]);
    /// Lane-wise f: `x[s][l]` is state `s` of lane `l`. Overridden where a vector form pays off.
    #[inline(always)]
    fn deriv_lanes(&self, x: &[Lanes], u: &[Lanes], dx: &mut [Lanes]) {
        let (n, m) = (self.n_states(), self.n_inputs());
        let mut stack = [0.0; 3 * STACK_STATES];
        let mut heap = Vec::new();
        let scratch = if 2 * n + m <= stack.len() {
            &mut stack[..2 * n + m]
        } else {
            heap.resize(2 * n + m, 0.0);
            &mut heap[..]
        };
        let (xs, rest) = scratch.split_at_mut(n);
        let (us, ds) = rest.split_at_mut(m);
        for l in 0..LANES {
            for s in 0..n {
                xs[s] = x[s][l];
            }
            for j in 0..m {
                us[j] = u[j][l];
            }
            self.deriv(xs, us, ds);
            for s in 0..n {
                dx[s][l] = ds[s];
            }
        }
    }
}

fn positive(what: &str, v: f64) -> Result<f64> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(Error::value(
            what,
            format!("must be finite and > 0, got {v}"),
        ))
    }
}

fn finite(what: &str, v: f64) -> Result<f64> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(Error::value(what, format!("must be finite, got {v}")))
    }
}

/// Planar pendulum with the input as an angular acceleration: θ̈ = −(g/L)·sin θ − c·θ̇ + u.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pendulum {
    g_over_l: f64,
    /// Gravitational acceleration g (m/s²).
    pub g: f64,
    /// Length L (m).
    pub length: f64,
    /// Viscous damping c (1/s).
    pub damping: f64,
}

impl Pendulum {
    /// The paper's pendulum: g = 9.81, L = 5, no damping.
    pub const PAPER: (f64, f64, f64) = (9.81, 5.0, 0.0);

    /// # Errors
    /// `g` and `damping` must be finite, `length` finite and positive.
    pub fn new(g: f64, length: f64, damping: f64) -> Result<Self> {
        let g = finite("g", g)?;
        let length = positive("length", length)?;
        let damping = finite("damping", damping)?;
        Ok(Self {
            g_over_l: g / length,
            g,
            length,
            damping,
        })
    }
}

impl Default for Pendulum {
    fn default() -> Self {
        let (g, l, c) = Self::PAPER;
        Self {
            g_over_l: g / l,
            g,
            length: l,
            damping: c,
        }
    }
}

impl System for Pendulum {
    fn name(&self) -> &'static str {
        "pendulum"
    }
    fn n_states(&self) -> usize {
        2
    }
    fn n_inputs(&self) -> usize {
        1
    }
    fn parameters(&self) -> Vec<(&'static str, f64)> {
        vec![
            ("g", self.g),
            ("length", self.length),
            ("damping", self.damping),
        ]
    }
    #[inline(always)]
    fn deriv(&self, x: &[f64], u: &[f64], dx: &mut [f64]) {
        dx[0] = x[1];
        dx[1] = -self.g_over_l * fastmath::sin(x[0]) - self.damping * x[1] + u[0];
    }
    #[inline(always)]
    fn deriv_lanes(&self, x: &[Lanes], u: &[Lanes], dx: &mut [Lanes]) {
        let s = fastmath::sin_lanes(&x[0]);
        for l in 0..LANES {
            dx[0][l] = x[1][l];
            dx[1][l] = -self.g_over_l * s[l] - self.damping * x[1][l] + u[0][l];
        }
    }
}

/// Forced Van der Pol oscillator: ẍ = μ(1 − x²)ẋ − x + u.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VanDerPol {
    /// Nonlinear damping μ.
    pub mu: f64,
}

impl VanDerPol {
    /// # Errors
    /// `mu` must be finite.
    pub fn new(mu: f64) -> Result<Self> {
        Ok(Self {
            mu: finite("mu", mu)?,
        })
    }
}

impl System for VanDerPol {
    fn name(&self) -> &'static str {
        "van_der_pol"
    }
    fn n_states(&self) -> usize {
        2
    }
    fn n_inputs(&self) -> usize {
        1
    }
    fn parameters(&self) -> Vec<(&'static str, f64)> {
        vec![("mu", self.mu)]
    }
    #[inline(always)]
    fn deriv(&self, x: &[f64], u: &[f64], dx: &mut [f64]) {
        dx[0] = x[1];
        dx[1] = self.mu * (1.0 - x[0] * x[0]) * x[1] - x[0] + u[0];
    }
}

/// Forced Duffing oscillator: ẍ = −δẋ − αx − βx³ + u.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Duffing {
    /// Linear stiffness α.
    pub alpha: f64,
    /// Cubic stiffness β.
    pub beta: f64,
    /// Damping δ.
    pub delta: f64,
}

impl Duffing {
    /// # Errors
    /// All parameters must be finite.
    pub fn new(alpha: f64, beta: f64, delta: f64) -> Result<Self> {
        Ok(Self {
            alpha: finite("alpha", alpha)?,
            beta: finite("beta", beta)?,
            delta: finite("delta", delta)?,
        })
    }
}

impl System for Duffing {
    fn name(&self) -> &'static str {
        "duffing"
    }
    fn n_states(&self) -> usize {
        2
    }
    fn n_inputs(&self) -> usize {
        1
    }
    fn parameters(&self) -> Vec<(&'static str, f64)> {
        vec![
            ("alpha", self.alpha),
            ("beta", self.beta),
            ("delta", self.delta),
        ]
    }
    #[inline(always)]
    fn deriv(&self, x: &[f64], u: &[f64], dx: &mut [f64]) {
        dx[0] = x[1];
        dx[1] = -self.delta * x[1] - self.alpha * x[0] - self.beta * x[0] * x[0] * x[0] + u[0];
    }
}

/// Frictionless cart-pole (Barto, Sutton & Anderson 1983), θ measured from upright:
///
/// with M the cart mass, m the pole mass, l the distance from pivot to the pole's centre of mass and
/// h = (u + m·l·θ̇²·sin θ)/(M + m):
/// θ̈ = (g·sin θ − cos θ·h) / (l·(4/3 − m·cos²θ/(M + m))),  p̈ = h − m·l·θ̈·cos θ/(M + m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CartPole {
    /// Gravitational acceleration g.
    pub gravity: f64,
    /// Cart mass M.
    pub cart_mass: f64,
    /// Pole mass m.
    pub pole_mass: f64,
    /// Distance from the pivot to the pole's centre of mass l.
    pub pole_length: f64,
}

impl CartPole {
    /// # Errors
    /// `gravity` must be finite; masses and length finite and positive.
    pub fn new(gravity: f64, cart_mass: f64, pole_mass: f64, pole_length: f64) -> Result<Self> {
        Ok(Self {
            gravity: finite("gravity", gravity)?,
            cart_mass: positive("cart_mass", cart_mass)?,
            pole_mass: positive("pole_mass", pole_mass)?,
            pole_length: positive("pole_length", pole_length)?,
        })
    }
}

impl System for CartPole {
    fn name(&self) -> &'static str {
        "cart_pole"
    }
    fn n_states(&self) -> usize {
        4
    }
    fn n_inputs(&self) -> usize {
        1
    }
    fn parameters(&self) -> Vec<(&'static str, f64)> {
        vec![
            ("gravity", self.gravity),
            ("cart_mass", self.cart_mass),
            ("pole_mass", self.pole_mass),
            ("pole_length", self.pole_length),
        ]
    }
    #[inline(always)]
    fn deriv(&self, x: &[f64], u: &[f64], dx: &mut [f64]) {
        let total = self.cart_mass + self.pole_mass;
        let (sin_t, cos_t) = x[2].sin_cos();
        let ml = self.pole_mass * self.pole_length;
        let h = (u[0] + ml * x[3] * x[3] * sin_t) / total;
        let theta_acc = (self.gravity * sin_t - cos_t * h)
            / (self.pole_length * (4.0 / 3.0 - self.pole_mass * cos_t * cos_t / total));
        dx[0] = x[1];
        dx[1] = h - ml * theta_acc * cos_t / total;
        dx[2] = x[3];
        dx[3] = theta_acc;
    }
}

/// The bilinear DC motor of Korda & Mezić (2018, their `dyn_motor_scaled.m`), scaled so that the box
/// [−1, 1] covers its operating range: x₁ = i/10 (armature current, A), x₂ = ω/100 (speed, rad/s),
/// u = v/4 (the control, |u| <= 1):
///
/// ẋ₁ = −a₁ x₁ − b₁ x₂ u + c₁,  ẋ₂ = −a₂ x₂ + b₂ x₁ u − c₂,
///
/// with a₁ = R/L, b₁ = 40 k/L, c₁ = V/(10 L), a₂ = b/J, b₂ = 0.4 k/J, c₂ = τ/(100 J) of the motor of
/// Daniel-Berhe & Unbehauen (1998); the defaults are the coefficients as printed there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DcMotor {
    /// a₁ = R/L.
    pub current_decay: f64,
    /// b₁ = 40 k/L.
    pub current_coupling: f64,
    /// c₁ = V/(10 L).
    pub current_drive: f64,
    /// a₂ = b/J.
    pub speed_decay: f64,
    /// b₂ = 0.4 k/J.
    pub speed_coupling: f64,
    /// c₂ = τ/(100 J).
    pub load: f64,
}

impl DcMotor {
    /// # Errors
    /// All coefficients must be finite.
    pub fn new(
        current_decay: f64,
        current_coupling: f64,
        current_drive: f64,
        speed_decay: f64,
        speed_coupling: f64,
        load: f64,
    ) -> Result<Self> {
        Ok(Self {
            current_decay: finite("current_decay", current_decay)?,
            current_coupling: finite("current_coupling", current_coupling)?,
            current_drive: finite("current_drive", current_drive)?,
            speed_decay: finite("speed_decay", speed_decay)?,
            speed_coupling: finite("speed_coupling", speed_coupling)?,
            load: finite("load", load)?,
        })
    }
}

impl System for DcMotor {
    fn name(&self) -> &'static str {
        "dc_motor"
    }
    fn n_states(&self) -> usize {
        2
    }
    fn n_inputs(&self) -> usize {
        1
    }
    fn parameters(&self) -> Vec<(&'static str, f64)> {
        vec![
            ("current_decay", self.current_decay),
            ("current_coupling", self.current_coupling),
            ("current_drive", self.current_drive),
            ("speed_decay", self.speed_decay),
            ("speed_coupling", self.speed_coupling),
            ("load", self.load),
        ]
    }
    #[inline(always)]
    fn deriv(&self, x: &[f64], u: &[f64], dx: &mut [f64]) {
        dx[0] =
            self.current_drive - self.current_decay * x[0] - self.current_coupling * x[1] * u[0];
        dx[1] = -self.load - self.speed_decay * x[1] + self.speed_coupling * x[0] * u[0];
    }
}

/// Any of the built-in systems, for callers that pick one at run time (the Python bindings).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AnySystem {
    /// See [`Pendulum`].
    Pendulum(Pendulum),
    /// See [`VanDerPol`].
    VanDerPol(VanDerPol),
    /// See [`Duffing`].
    Duffing(Duffing),
    /// See [`CartPole`].
    CartPole(CartPole),
    /// See [`DcMotor`].
    DcMotor(DcMotor),
}

/// Runs `$body` with `$s` bound to the concrete system inside an [`AnySystem`], so generic kernels
/// are monomorphised per system instead of going through a vtable in the inner loop.
#[macro_export]
macro_rules! with_system {
    ($any:expr, $s:ident => $body:expr) => {
        match $any {
            $crate::systems::AnySystem::Pendulum($s) => $body,
            $crate::systems::AnySystem::VanDerPol($s) => $body,
            $crate::systems::AnySystem::Duffing($s) => $body,
            $crate::systems::AnySystem::CartPole($s) => $body,
            $crate::systems::AnySystem::DcMotor($s) => $body,
        }
    };
}

impl AnySystem {
    /// The wrapped system as a trait object.
    pub fn as_dyn(&self) -> &dyn System {
        with_system!(self, s => s)
    }
}
