"""Constrained model predictive control on a learned model: `design_mpc` → `MPCController`.

At every step the controller solves one QP over `horizon` steps of a linear predictor of the
plant (condensed and solved in the Rust core, `crate::mpc`), with hard input bounds, optional
input-rate bounds, soft state bounds (a slack with a large penalty keeps the QP feasible) and a
terminal weight, and applies the first input. Predictors:

- ``"lifted"`` (Korda & Mezić 2018): z₀ = Φ(x) of the measured state, z⁺ = K z + B u, the state
  read as z[:n] + x_eq (RLDK, EDMDc and DMDc models);
- ``"linearised"``: the learned corrected map x⁺ = [K Φ(x) + B u]_state + x_eq linearised at the
  reference (`koopfast.control.linearised_map`), a plain linear MPC on the state.

The cost is Σₖ (xₖ − rₖ)ᵀ Q (xₖ − rₖ) + (uₖ − u_ref)ᵀ R (uₖ − u_ref) over the horizon, with the
terminal weight on the last predicted state (default: the Riccati matrix of the discrete LQR
design on the linearised map, `design_lqr(..., method="discrete")`). The reference is a fixed
state (n_states,) or a trajectory (n_steps + 1, n_states) over the loop's time; the controller
looks `horizon` steps ahead in it. u_ref defaults to the input that holds the model at a fixed
reference.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from . import _core
from ._core import InvalidInputError
from ._types import ArrayLike
from ._validate import as_count, as_float_array, as_positive
from .control import design_lqr, linearised_map
from .feedback import Controller, Targets, input_bound, register, vector, weight
from .koopman_model import KoopmanModel

PREDICTORS = ("lifted", "linearised")


def _bound(name: str, value, size: int) -> np.ndarray | None:
    """A bound per entry (a scalar for all; ±inf: none), or None."""
    if value is None:
        return None
    v = as_float_array(name, value)
    v = np.full(size, float(v)) if v.ndim == 0 else v
    if v.shape != (size,) or np.any(np.isnan(v)):
        raise InvalidInputError(f"{name}: expected a scalar or {size} values (±inf: none), got shape {v.shape}")
    return v


@register
@dataclass(eq=False)
class MPCController(Controller):
    """A constrained MPC designed for `model` (see the module docstring); used like an
    `LQRController`: ``controller(x)``, `koopfast.closed_loop`, `koopfast.montecarlo`, saved with
    the model."""

    kind: ClassVar[str] = "mpc"
    predictor: str
    horizon: int
    Q: np.ndarray
    R: np.ndarray
    terminal: np.ndarray
    dt: float
    model: KoopmanModel = field(repr=False)
    x_ref: np.ndarray | None = None
    u_ref: np.ndarray | None = None
    u_max: np.ndarray | None = None
    u_min: np.ndarray | None = None
    du_max: np.ndarray | None = None
    x_min: np.ndarray | None = None
    x_max: np.ndarray | None = None
    slack_weight: float = 1e4
    max_iterations: int = 500

    def targets(self, model: KoopmanModel, x_ref=None, u_ref=None, u_max=None) -> Targets:
        """The reference whole as `path` (the law looks ahead in it); x_ref, what a run is scored
        against, is its last row."""
        reference = self.reference(model, x_ref)
        fixed = reference[-1]
        u = self.u_ref if u_ref is None else u_ref
        return Targets(
            fixed,
            vector("u_ref", steady_input(model, fixed) if u is None else u, model.n_inputs),
            input_bound("u_max", self.u_max if u_max is None else u_max, model.n_inputs),
            reference,
        )

    def reference(self, model: KoopmanModel, x_ref=None) -> np.ndarray:
        """The reference as rows (1, n) for a fixed one or (steps, n) for a trajectory."""
        given = self.x_ref if x_ref is None else x_ref
        raw = as_float_array("reference", model.x_eq if given is None else given)
        n = model.n_states
        ref = raw[None, :] if raw.ndim == 1 else raw
        if ref.ndim != 2 or ref.shape[1] != n or not len(ref) or not np.all(np.isfinite(ref)):
            raise InvalidInputError(
                f"reference: expected a state ({n},) or a trajectory (n_steps + 1, {n}) of finite values, "
                f"got shape {raw.shape}"
            )
        return ref

    def native_law(self, model: KoopmanModel, targets: Targets) -> _core.MpcLaw:
        n, m = model.n_states, model.n_inputs
        reference = self.reference(model) if targets.path is None else targets.path
        u_max = targets.u_max
        u_min = self.u_min if self.u_min is not None else (None if u_max is None else -u_max)
        if self.predictor == "lifted":
            A, B, c = model.K, model.B, np.zeros(model.n_lifted)
            C, y0 = np.eye(n, model.n_lifted), model.x_eq
        else:
            x_lin = reference[-1]
            A, B = linearised_map(model, x_lin)
            step = model.rollout(x_lin[None], np.zeros((1, 1, m)), on_diverge="raise")[0, 1]
            A, B, c, C, y0 = A, B, step - A @ x_lin, np.eye(n), np.zeros(n)
        c_ = np.ascontiguousarray
        return model.native().mpc_law(
            self.predictor == "lifted",
            c_(A, dtype=np.float64),
            c_(B, dtype=np.float64),
            np.ravel(c).tolist(),
            c_(C, dtype=np.float64),
            np.ravel(y0).tolist(),
            int(self.horizon),
            self.Q.ravel().tolist(),
            self.R.ravel().tolist(),
            self.terminal.ravel().tolist(),
            targets.u_ref.tolist(),
            None if u_min is None else u_min.tolist(),
            None if u_max is None else u_max.tolist(),
            None if self.du_max is None else self.du_max.tolist(),
            None if self.x_min is None else self.x_min.tolist(),
            None if self.x_max is None else self.x_max.tolist(),
            float(self.slack_weight),
            reference.ravel().tolist(),
            len(reference),
            targets.u_ref.tolist(),
            int(self.max_iterations),
        )

    def to_file(self) -> tuple[dict[str, np.ndarray], dict]:
        arrays = {"Q": self.Q, "R": self.R, "terminal": self.terminal}
        for name in ("x_ref", "u_ref", "u_max", "u_min", "du_max", "x_min", "x_max"):
            if (value := getattr(self, name)) is not None:
                arrays[name] = value
        meta = {
            "predictor": self.predictor,
            "horizon": self.horizon,
            "dt": self.dt,
            "slack_weight": self.slack_weight,
            "max_iterations": self.max_iterations,
        }
        return arrays, meta

    @classmethod
    def from_file(cls, model: KoopmanModel, arrays: dict[str, np.ndarray], meta: dict) -> MPCController:
        if meta["predictor"] not in PREDICTORS:
            raise ValueError(f"controller predictor {meta['predictor']!r} is not one of {PREDICTORS}")
        return cls(
            meta["predictor"],
            int(meta["horizon"]),
            arrays["Q"],
            arrays["R"],
            arrays["terminal"],
            float(meta["dt"]),
            model,
            **{k: arrays.get(k) for k in ("x_ref", "u_ref", "u_max", "u_min", "du_max", "x_min", "x_max")},
            slack_weight=float(meta["slack_weight"]),
            max_iterations=int(meta["max_iterations"]),
        )


def steady_input(model: KoopmanModel, x: np.ndarray) -> np.ndarray:
    """The input that best holds the model's corrected map at state `x`: least squares of
    [K Φ(x) + B u]_state + x_eq = x over u."""
    n = model.n_states
    drift = model.rollout(x[None], np.zeros((1, 1, model.n_inputs)), on_diverge="raise")[0, 1]
    return np.linalg.lstsq(model.B[:n], x - drift, rcond=None)[0]


def design_mpc(
    model: KoopmanModel,
    Q: ArrayLike | None = None,
    R: ArrayLike | None = None,
    *,
    horizon: int = 20,
    u_max: ArrayLike | None = None,
    u_min: ArrayLike | None = None,
    du_max: ArrayLike | None = None,
    x_min: ArrayLike | None = None,
    x_max: ArrayLike | None = None,
    reference: ArrayLike | None = None,
    u_ref: ArrayLike | None = None,
    terminal: ArrayLike | None = None,
    predictor: str = "lifted",
    slack_weight: float = 1e4,
) -> MPCController:
    """An `MPCController` for `model` (see the module docstring).

    Q (state weight: a scalar, n_states diagonal entries or a matrix; default I) and R (default I)
    as in `design_lqr`; `u_max` bounds |u| (and `u_min`, default −u_max, the lower side), `du_max`
    |uₖ − uₖ₋₁|; `x_min`/`x_max` are soft state bounds (±inf: none); `reference` a state or a
    trajectory (n_steps + 1, n_states); `terminal` an (n_states, n_states) weight on the last
    predicted state (default: the discrete linearised LQR's Riccati matrix at the reference).

    Raises `InvalidInputError` naming a bad setting (a horizon < 1, u_min > u_max, a reference of
    the wrong shape, an unknown predictor) and `ControlDesignError` if the default terminal weight's
    Riccati equation has no stabilising solution.
    """
    if predictor not in PREDICTORS:
        raise InvalidInputError(f"predictor: expected one of {PREDICTORS}, got {predictor!r}")
    if predictor == "lifted" and model.kind == "autoencoder":
        raise InvalidInputError(
            "predictor: 'lifted' reads the state from z[:n], which an autoencoder's latent is not; "
            "use predictor='linearised'"
        )
    n, m = model.n_states, model.n_inputs
    horizon = as_count("horizon", horizon, minimum=1)
    Qm = weight("Q", Q, n, np.eye(n))
    Rm = weight("R", R, m, np.eye(m))
    upper = _bound("u_max", u_max, m)
    lower = _bound("u_min", u_min, m)
    if lower is not None and upper is None:
        raise InvalidInputError("u_min: give u_max too (u_min alone leaves the inputs unbounded above)")
    if upper is not None and lower is not None and np.any(lower > upper):
        raise InvalidInputError(f"u_min: must not exceed u_max, got {lower} and {upper}")
    rate = _bound("du_max", du_max, m)
    if rate is not None and np.any(rate < 0):
        raise InvalidInputError(f"du_max: expected values >= 0, got {rate}")
    lo, hi = _bound("x_min", x_min, n), _bound("x_max", x_max, n)
    if lo is not None and hi is not None and np.any(lo > hi):
        raise InvalidInputError(f"x_min: must not exceed x_max, got {lo} and {hi}")
    draft = MPCController(
        predictor, horizon, Qm, Rm, np.zeros((n, n)), model.dt, model,
        None if reference is None else as_float_array("reference", reference),
        None if u_ref is None else vector("u_ref", u_ref, m),
        upper, lower, rate, lo, hi, as_positive("slack_weight", slack_weight),
    )  # fmt: skip
    fixed = draft.reference(model)[-1]
    if terminal is None:
        draft.terminal = design_lqr(model, Qm, Rm, method="discrete", design="linearised", x_ref=fixed).riccati
    else:
        draft.terminal = weight("terminal", terminal, n, np.zeros((n, n)))
    draft.native_law(model, draft.targets(model))  # every setting checked by the core now, not in a loop
    return draft
