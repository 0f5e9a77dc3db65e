"""LQR on a learned lifted model, and closed loops on the true plant or on the model itself.

Design (`lqr_riccati`: scipy's Riccati solvers), on one of two linear models of the plant:

- ``design="linearised"`` (the default where the lifted state begins with the state: RLDK and
  DMDc): the learned map the corrected rollout uses, x⁺ = [K Φ(x) + B u]_state, linearised at the
  reference; a gain on the state alone;
- ``design="lifted"`` (the paper, and the only one for an autoencoder): z⁺ = K z + B u, a gain on
  every lifted coordinate.

and with either


- ``method="continuous"`` (the paper): A = (K − I)/Δt, B_c = B/Δt, the continuous LQR of (A, B_c);
- ``method="discrete"``: the discrete LQR of (K, B) (the chosen model's matrices);
- ``method="auto"`` (the default): the continuous design where Δt is small enough for it (its sampled
  loop stable, every mode within `EULER_REACH` of 1), the discrete one otherwise.

Either way the controller is u = u_ref − G (Φ(x) − Φ(x_ref)), sampled every Δt with a zero-order
hold: an `LQRController`, one kind of `koopfast.feedback.Controller`. Q defaults to the state block
only, diag(I_n, 0) (the paper's Q for RLDK, where the state is part of z), and R to I. Before the
Riccati solve the pair is checked (PBH test): a mode that is not controllable and not stable is
refused with `ControlDesignError` naming it, rather than surfacing as a Riccati failure.

The law runs in the Rust core (`_core.LinearLaw`); `koopfast.closed_loop` closes it on the plant
or on the model.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from . import _core
from ._arguments import as_float_array, as_positive
from ._core import InvalidInputError
from ._types import ArrayLike, System
from .errors import ControlDesignError
from .feedback import Controller, Targets, input_bound, register, vector, weight
from .koopman_model import KoopmanModel, require_koopman_model

METHODS = ("auto", "continuous", "discrete")
# method="auto" keeps the continuous design where every mode of its sampled loop has |λ − 1| <= this,
# i.e. |s|·Δt <= 0.5 for the continuous poles s = (λ − 1)/Δt it was designed with, where Euler's
# 1 + sΔt stays within 0.11 of the sampled pole exp(sΔt) the design means; else the discrete design.
EULER_REACH = 0.5


@register
@dataclass(eq=False)
class LQRController(Controller):
    """u = u_ref − gain · (Φ(x) − Φ(x_ref)), clipped to ±u_max (see `Controller` for the call).
    Made by `design_lqr`.

    Parameters
    ----------
    gain : ndarray
        G (n_inputs, n_lifted); a linearised design's reads the state block only.
    method : {"continuous", "discrete"}
        The Riccati equation it came from.
    Q, R : ndarray
        The weights it was designed with.
    dt : float
        The model's step.
    riccati : ndarray
        The Riccati solution.
    closed_loop_eigenvalues : ndarray
        Of K − B·gain (discrete time, what the sampled loop sees).
    model : KoopmanModel
        The model it was designed for.
    x_ref, u_ref, u_max : ndarray, optional
        Its reference, input reference and input bound (None: x_eq, 0, none).
    info : dict
        The design's record (``"design"``: linearised or lifted).
    """

    kind: ClassVar[str] = "lqr"
    gain: np.ndarray
    method: str
    Q: np.ndarray
    R: np.ndarray
    dt: float
    riccati: np.ndarray
    closed_loop_eigenvalues: np.ndarray
    model: KoopmanModel = field(repr=False)
    x_ref: np.ndarray | None = None
    u_ref: np.ndarray | None = None
    u_max: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    def native_law(self, model: KoopmanModel, targets: Targets) -> _core.LinearLaw:
        return model.native().linear_law(
            as_float_array("gain", self.gain),
            targets.x_ref.tolist(),
            targets.u_ref.tolist(),
            None if targets.u_min is None else targets.u_min.tolist(),
            None if targets.u_max is None else targets.u_max.tolist(),
        )

    def to_file(self) -> tuple[dict[str, np.ndarray], dict]:
        arrays = {"gain": self.gain, "Q": self.Q, "R": self.R, "riccati": self.riccati}
        arrays.update({k: v for k in ("x_ref", "u_ref", "u_max") if (v := getattr(self, k)) is not None})
        return arrays, {"method": self.method, "dt": self.dt, "info": self.info}

    @classmethod
    def from_file(cls, model: KoopmanModel, arrays: dict[str, np.ndarray], meta: dict) -> LQRController:
        gain = arrays["gain"]
        if gain.shape != (model.n_inputs, model.n_lifted):
            raise ValueError(f"controller.gain has shape {gain.shape}, expected ({model.n_inputs}, {model.n_lifted})")
        info = dict(meta.get("info") or {})
        _, B, K = _design_pair(model, info.get("design", "lifted"), arrays.get("x_ref", model.x_eq), None)
        return cls(
            gain,
            meta["method"],
            arrays["Q"],
            arrays["R"],
            float(meta["dt"]),
            arrays["riccati"],
            np.linalg.eigvals(K - B @ gain[:, : K.shape[0]]),
            model,
            arrays.get("x_ref"),
            arrays.get("u_ref"),
            arrays.get("u_max"),
            info=info,
        )


def uncontrollable_modes(A: np.ndarray, B: np.ndarray, tol: float = 1e-7) -> list[tuple[complex, float]]:
    """Eigenvalues λ of A with rank [λI − A, B] < n (PBH), with the relative smallest singular value."""
    n = A.shape[0]
    scale = max(np.linalg.norm(A, 2), np.linalg.norm(B, 2), 1.0)
    modes = []
    for lam in np.linalg.eigvals(A):
        s = np.linalg.svd(np.hstack([lam * np.eye(n) - A, B]), compute_uv=False)
        if s[-1] / scale < tol:
            modes.append((complex(lam), float(s[-1] / scale)))
    return modes


def cap_spectral_radius(K: np.ndarray, radius: float) -> np.ndarray:
    """K with every eigenvalue of modulus > `radius` pulled onto that circle (same eigenvectors)."""
    lam, V = np.linalg.eig(K)
    capped = np.where(np.abs(lam) > radius, lam / np.abs(lam) * radius, lam)
    return np.real(V @ np.diag(capped) @ np.linalg.inv(V))


DESIGNS = ("linearised", "lifted")


def linearised_map(model: KoopmanModel, x: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """The learned one-step map the corrected rollout uses, x⁺ = [K Φ(x) + B u]_state, linearised at
    the state `x`: (A (n, n), B (n, m)), with Φ's exact Jacobian from the Rust core."""
    if model.kind == "autoencoder":
        raise InvalidInputError(
            "design: 'linearised' needs a model whose lifted state begins with the state (RLDK or linear)"
        )
    n = model.n_states
    x = vector("x_ref", x, n)
    jacobian = model.native().lift_jacobian(x.tolist())[1]  # (n_lifted, n)
    return model.K[:n] @ jacobian, model.B[:n].copy()


def central_steps(values: np.ndarray, step_size: float = _core.CENTRAL_DIFFERENCE_STEP) -> np.ndarray:
    """The step of a central difference in each of `values` (any shape): `step_size` · max(1, |v|),
    computed by the Rust core's rule, which its plant Jacobians use too."""
    v = np.asarray(values, dtype=np.float64)
    return np.array(_core.central_difference_steps(v.ravel().tolist(), step_size)).reshape(v.shape)


def step_jacobians(
    step, x: np.ndarray, u: np.ndarray, step_size: float = _core.CENTRAL_DIFFERENCE_STEP
) -> tuple[np.ndarray, np.ndarray]:
    """(∂F/∂x, ∂F/∂u) of a one-step map F at (x, u) by central differences (`central_steps`),
    every perturbation in one batch; `step` maps (batch, n), (batch, m) to (batch, n)."""
    n, m = len(x), len(u)
    hx, hu = central_steps(x, step_size), central_steps(u, step_size)
    dx = np.concatenate([np.diag(hx), -np.diag(hx), np.zeros((2 * m, n))])
    du = np.concatenate([np.zeros((2 * n, m)), np.diag(hu), -np.diag(hu)])
    out = step(x + dx, u + du)
    A = (out[:n] - out[n : 2 * n]).T / (2 * hx)
    B = (out[2 * n : 2 * n + m] - out[2 * n + m :]).T / (2 * hu)
    return A, B


def plant_linearisation(
    system: System,
    dt: float,
    x: ArrayLike | None = None,
    u: ArrayLike | None = None,
    *,
    step_size: float = _core.CENTRAL_DIFFERENCE_STEP,
) -> KoopmanModel:
    """The plant's one-step map x⁺ = F(x, u) over `dt` (RK4, or a `PythonSystem`'s own step)
    linearised at (x, u) (default the origin and u = 0) by central differences: a linear
    `KoopmanModel` with z = x − x_eq, K = ∂F/∂x and B = ∂F/∂u. It is the model an LQR on the
    plant's exact linearisation is designed on (``design_lqr(linear, Q, R, u_ref=u)``), the
    reference any learned linear design is measured against. (x, u) is meant to be an
    equilibrium; ``info["drift"]``, F(x, u) − x, is what the linear model leaves out where it is not.

    Parameters
    ----------
    system : System
        A built-in system or a `PythonSystem`.
    dt : float
        The step of the map.
    x, u : array_like, optional
        Where to linearise (default the origin and u = 0).
    step_size : float
        The central differences' base step (scaled by max(1, abs(v)) per entry).

    Returns
    -------
    KoopmanModel
        A ``"linear"`` model with K = ∂F/∂x, B = ∂F/∂u and x_eq = x.

    Raises
    ------
    InvalidInputError
        For x or u of the wrong size.
    """
    from .simulate import simulate
    from .systems import system_to_dict

    dt = as_positive("dt", dt)
    n, m = system.n_states, system.n_inputs
    x_eq = np.zeros(n) if x is None else vector("x", x, n)
    u_eq = np.zeros(m) if u is None else vector("u", u, m)
    one_step = lambda xs, us: simulate(system, xs, us[:, None, :], dt)[:, 1]  # noqa: E731
    drift = one_step(x_eq[None], u_eq[None])[0] - x_eq
    A, B = step_jacobians(one_step, x_eq, u_eq, step_size)
    return KoopmanModel(
        "linear",
        n,
        m,
        dt,
        A,
        B,
        x_eq,
        np.zeros(n),
        np.ones(n),
        info={"fit": "plant linearisation", "u_eq": u_eq.tolist(), "drift": drift.tolist(), "step_size": step_size},
        system=system_to_dict(system),
        state_names=list(getattr(system, "state_names", [])),
        input_names=list(getattr(system, "input_names", [])),
    )


def _design_pair(model: KoopmanModel, design: str, x_lin, design_radius):
    """(A_design, B, A): the model's matrices for `design` (A, B), and the A the Riccati equation is
    solved for (A with its spectral radius capped at `design_radius`, if given)."""
    if design == "linearised":
        A, B = linearised_map(model, x_lin)
    else:
        A, B = model.K, model.B
    return (A if design_radius is None else cap_spectral_radius(A, as_positive("design_radius", design_radius))), B, A


def design_lqr(
    model: KoopmanModel,
    Q: ArrayLike | None = None,
    R: ArrayLike | None = None,
    method: str = "auto",
    *,
    x_ref: ArrayLike | None = None,
    u_ref: ArrayLike | None = None,
    u_max: ArrayLike | None = None,
    design_radius: float | None = None,
    design: str | None = None,
) -> LQRController:
    """LQR gain for `model` (see the module docstring).

    Parameters
    ----------
    Q : scalar, (n_states,) or (n_lifted,) diagonal, or (n_lifted, n_lifted), optional
        Lifted-state weight; n_states entries weigh the state alone, diag(Q, 0, …) (the paper's
        design); default diag(I_n, 0). With ``design="linearised"``: a state weight (n_states).
    R : scalar, (n_inputs,) or (n_inputs, n_inputs), optional
        Input weight; default I.
    method : {"auto", "continuous", "discrete"}
        ``"auto"`` (default): the continuous design (the paper's) where its sampled loop is stable
        with every mode within `EULER_REACH` of 1, which holds when Δt is small against the
        closed loop's time scales; the discrete design otherwise. ``method`` of the result says
        which was used, ``info["method"]`` why.
    x_ref, u_ref : reference state and input the controller regulates to (default x_eq and 0).
    u_max : per-input saturation used when the controller is simulated (default none).
    design_radius : float, optional
        If given, the Riccati equation is solved for a copy of the design matrix whose eigenvalues
        outside this radius are pulled onto it. A learned K of a conservative system scatters
        eigenvalues just outside the unit circle (spurious growth of learned observables); without
        the cap the gain spends its effort "stabilising" those artefacts. Stability is then
        checked on the capped model; ``closed_loop_eigenvalues`` are still those of the real one.
    design : {"linearised", "lifted"}, optional
        ``"linearised"`` (default, except for an autoencoder): LQR on the linearisation at x_ref of
        the learned map the corrected rollout uses (`linearised_map`), a gain on the state alone.
        ``"lifted"`` (the paper; the default for an autoencoder): LQR on z⁺ = K z + B u, a gain on
        every lifted coordinate. The observable rows of K are least-squares fits that training
        never makes predictive, and a lifted gain leans on them, so it depends on the training
        run more than the linearised one does (docs/control.md has the study).

    Raises
    ------
    InvalidInputError
        A model that is not a `KoopmanModel`, or an unknown method or design.
    ControlDesignError
        An uncontrollable mode is unstable or marginal, Q/R are not semidefinite/definite, the
        Riccati solve fails, or the sampled closed loop is not stable.
    """
    require_koopman_model(model, "design_lqr")
    if method not in METHODS:
        raise InvalidInputError(f"method: expected one of {METHODS}, got {method!r}")
    if design is None:
        design = "lifted" if model.kind == "autoencoder" else "linearised"
    if design not in DESIGNS:
        raise InvalidInputError(f"design: expected one of {DESIGNS}, got {design!r}")
    n, m, p = model.n_states, model.n_inputs, model.n_lifted
    x_lin = model.x_eq if x_ref is None else x_ref
    K_design, B, K_real = _design_pair(model, design, x_lin, design_radius)
    size = K_design.shape[0]
    if Q is not None and np.ndim(Q) == 1 and np.size(Q) == n != size and model.kind != "autoencoder":
        Q = np.r_[as_float_array("Q", Q), np.zeros(size - n)]  # a weight on the state alone: diag(Q, 0, …)
    if design == "linearised" and Q is not None and np.ndim(Q) >= 1 and np.shape(Q)[0] == p != n:
        raise InvalidInputError(
            f"Q: {p} rows weigh the lifted state, but the linearised design weighs the state alone "
            f"({n} entries or ({n}, {n})); pass design='lifted' for a lifted weight"
        )
    Q = weight("Q", Q, size, np.diag(np.r_[np.ones(n), np.zeros(size - n)]))
    R = weight("R", R, m, np.eye(m))
    if np.linalg.eigvalsh(Q).min() < -1e-12 * max(1.0, np.abs(Q).max()):
        raise ControlDesignError("Q: must be positive semidefinite")
    if np.linalg.eigvalsh(R).min() <= 0:
        raise ControlDesignError("R: must be positive definite")
    if method == "auto":
        try:
            gain, S, eig = _lqr_gain("continuous", K_design, B, K_real, Q, R, model.dt, design_radius)
            largest = float(np.abs(eig - 1).max())
            accepted = largest <= EULER_REACH
            why = f"the continuous design's sampled loop has max |λ − 1| = {largest:.3g}"
            why += f" {'<=' if accepted else '>'} {EULER_REACH}"
        except ControlDesignError as exc:
            accepted, why = False, f"the continuous design failed: {exc}"
        method = "continuous" if accepted else "discrete"
        info = {"method": f"auto: {method} ({why})"}
        if not accepted:
            gain, S, eig = _lqr_gain("discrete", K_design, B, K_real, Q, R, model.dt, design_radius)
    else:
        gain, S, eig = _lqr_gain(method, K_design, B, K_real, Q, R, model.dt, design_radius)
        info = {}
    if size < p:  # a state gain acts on z[:n] = x − x_eq, the observables get none
        gain = np.hstack([gain, np.zeros((m, p - size))])
    as_vec = lambda name, v, size: None if v is None else vector(name, v, size)  # noqa: E731
    return LQRController(
        gain,
        method,
        Q,
        R,
        model.dt,
        S,
        eig,
        model,
        as_vec("x_ref", x_ref, n),
        as_vec("u_ref", u_ref, m),
        input_bound("u_max", u_max, m),
        info={"design_radius": design_radius, "design": design, **info},
    )


def lqr_riccati(method: str, A, B, Q, R) -> tuple[np.ndarray, np.ndarray]:
    """(gain G, Riccati matrix S) of the infinite-horizon LQR on ẋ = A x + B u (``"continuous"``)
    or x⁺ = A x + B u (``"discrete"``), u = −G x, by scipy's Schur-method Riccati solvers (what
    python-control's `lqr`/`dlqr` call without slycot; importing python-control costs seconds).
    Raises `numpy.linalg.LinAlgError` or `ValueError` where no stabilising solution is found."""
    from scipy.linalg import solve_continuous_are, solve_discrete_are

    if method == "continuous":
        S = solve_continuous_are(A, B, Q, R)
        gain = np.linalg.solve(R, B.T @ S)
    else:
        S = solve_discrete_are(A, B, Q, R)
        gain = np.linalg.solve(B.T @ S @ B + R, B.T @ S @ A)
    return np.ascontiguousarray(gain, dtype=np.float64), np.asarray(S, dtype=np.float64)


def _lqr_gain(method: str, K_design, B, K_real, Q, R, dt: float, design_radius):
    """(gain, Riccati matrix, eigenvalues of the sampled loop K − B·gain) of the `method` design."""
    size = K_design.shape[0]
    A, Bd = ((K_design - np.eye(size)) / dt, B / dt) if method == "continuous" else (K_design, B)
    unstable = (lambda lam: lam.real >= -1e-9) if method == "continuous" else (lambda lam: abs(lam) >= 1 - 1e-9)
    bad = [(lam, s) for lam, s in uncontrollable_modes(A, Bd) if unstable(lam)]
    if bad:
        shown = ", ".join(f"{lam.real if lam.imag == 0 else lam:.6g} (PBH margin {s:.1e})" for lam, s in bad[:5])
        kind = "Re λ >= 0" if method == "continuous" else "|λ| >= 1"
        raise ControlDesignError(f"(K, B) is not stabilisable: {len(bad)} uncontrollable mode(s) with {kind}: {shown}")
    try:
        gain, S = lqr_riccati(method, A, Bd, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ControlDesignError(
            f"Riccati solve failed ({type(exc).__name__}: {exc}); check for unobservable marginal modes in Q"
        ) from None
    eig = np.linalg.eigvals(K_real - B @ gain)
    design_eig = eig if design_radius is None else np.linalg.eigvals(K_design - B @ gain)
    if not np.all(np.abs(design_eig) < 1):
        hint = "; try method='discrete' or a smaller dt" if method == "continuous" else ""
        raise ControlDesignError(
            f"the sampled closed loop K − B·G of the {method} design is not stable "
            f"(max |λ| = {np.abs(design_eig).max():.6g}){hint}"
        )
    return gain, np.asarray(S, dtype=np.float64), eig
