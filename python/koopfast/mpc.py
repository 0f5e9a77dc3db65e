"""Constrained model predictive control on a learned model: `design_mpc` → `MPCController`.

At every step the controller solves one QP over `horizon` steps of a linear predictor of the
plant (condensed and solved in the Rust core, `crate::mpc`), with hard input bounds, optional
input-rate bounds, soft state bounds (a slack with a large penalty keeps the QP feasible) and a
terminal weight, and applies the first input. Predictors:

- ``"lifted"`` (Korda & Mezić 2018): z₀ = Φ(x) of the measured state, z⁺ = K z + B u, the state
  read as z[:n] + x_eq (RLDK, EDMDc and DMDc models);
- ``"linearised"``: the learned corrected map x⁺ = [K Φ(x) + B u]_state + x_eq linearised at the
  reference (`koopfast.control.linearised_map`), a plain linear MPC on the state;
- ``"corrected"``: the same corrected map linearised at every step along the previous plan shifted
  by one step (linear time-varying MPC, one QP per step, the "real-time iteration"), with the exact
  Jacobian of the lifting computed in Rust;
- ``"exact"``: that time-varying MPC on one RK4 step of a built-in plant (``plant=``), the limit
  of what any model can give;
- ``"local"``: the plant's RK4 step linearised once per step at the measured state and the last
  input and held over the horizon (``plant=``): the local-linearisation MPC Korda & Mezić compare
  against.

The cost is Σₖ (xₖ − rₖ)ᵀ Q (xₖ − rₖ) + (uₖ − u_ref)ᵀ R (uₖ − u_ref) over the horizon, with the
terminal weight on the last predicted state (default: the Riccati matrix of the discrete LQR
design on the linearised map, `design_lqr(..., method="discrete")`). The reference is a fixed
state (n_states,) or a trajectory (n_steps + 1, n_states) over the loop's time; the controller
looks `horizon` steps ahead in it. u_ref defaults to the model's feed-forward (`feedforward`): the
input that holds it at a fixed reference, or per step the input that moves it from one row of a
trajectory to the next.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, cast

import numpy as np

from . import _core
from ._arguments import as_count, as_float_array, as_positive
from ._core import InvalidInputError
from ._types import ArrayLike, System
from .control import central_steps, design_lqr, linearised_map, lqr_riccati, step_jacobians
from .errors import ControlDesignError
from .feedback import Controller, Targets, input_bound, register, vector, weight
from .koopman_model import KoopmanModel, require_koopman_model
from .simulate import simulate
from .systems import is_builtin, make_system, system_to_dict

PREDICTORS = ("lifted", "linearised", "corrected", "exact", "local")
TIME_VARYING = ("corrected", "exact", "local")
ON_PLANT = ("exact", "local")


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
    the model. Made by `design_mpc`, whose parameters these are.

    Parameters
    ----------
    predictor : str
        What predicts over the horizon.
    horizon : int
        Steps looked ahead.
    Q, R, terminal : ndarray
        The state, input and terminal weights.
    dt : float
        The model's step.
    model : KoopmanModel
        The model it was designed for.
    x_ref, u_ref, u_max, u_min, du_max, x_min, x_max : ndarray, optional
        The reference, input reference and bounds (None: `design_mpc`'s defaults).
    slack_weight : float
        The soft bounds' penalty.
    max_iterations : int
        The most QP additions and drops of constraints per step.
    plant : System, optional
        The plant of the ``"exact"`` and ``"local"`` predictors.
    """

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
    plant: System | None = None

    def targets(self, model: KoopmanModel, x_ref=None, u_ref=None, u_max=None) -> Targets:
        """The reference whole as `path` (the law looks ahead in it); x_ref, what a run is scored
        against, is its last row."""
        reference = self.reference(model, x_ref)
        fixed = reference[-1]
        u = self.u_ref if u_ref is None else u_ref
        u_last = self.feedforward(model, fixed[None])[-1] if u is None else np.atleast_2d(u)[-1]
        if u_max is None:
            lower, upper = self.input_range()
        else:  # a loop's bound, on each input's magnitude as for every controller
            upper = input_bound("u_max", u_max, model.n_inputs)
            lower = None if upper is None else -upper
        return Targets(fixed, vector("u_ref", u_last, model.n_inputs), upper, reference, lower)

    def input_range(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The designed input range (u_min, u_max): u_min defaults to −u_max; None: unbounded on
        that side."""
        lower = self.u_min if self.u_min is not None else (None if self.u_max is None else -self.u_max)
        return lower, self.u_max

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

    def step(self, model: KoopmanModel):
        """The one-step map this controller's predictor is built from, x, u (batch, ·) → x⁺."""
        plant = self.plant
        if plant is not None:
            return lambda x, u: simulate(plant, x, u[:, None], model.dt, on_diverge="ignore")[:, 1]
        return lambda x, u: model.rollout(x, u[:, None], on_diverge="ignore")[:, 1]

    def feedforward(self, model: KoopmanModel, reference: np.ndarray) -> np.ndarray:
        """Per row of `reference`, the input that moves this controller's one-step map from it to
        the next row (the last: holds it there), by least squares (Gauss–Newton, the input's
        Jacobian by central differences): (rows, n_inputs)."""
        return feedforward(self.step(model), reference, model.n_inputs)

    def input_references(self, model: KoopmanModel, reference: np.ndarray, u_ref) -> np.ndarray:
        """The input references as rows: the given u_ref ((n_inputs,) or one row per reference
        row), else the feed-forward of `reference`."""
        if u_ref is None:
            return self.feedforward(model, reference)
        u = np.atleast_2d(as_float_array("u_ref", u_ref))
        if u.shape[1:] != (model.n_inputs,) or len(u) not in (1, len(reference)) or not np.all(np.isfinite(u)):
            raise InvalidInputError(
                f"u_ref: expected ({model.n_inputs},) or one row per reference row ({len(reference)}, "
                f"{model.n_inputs}) of finite values, got shape {np.shape(u_ref)}"
            )
        return u

    def native_law(self, model: KoopmanModel, targets: Targets) -> _core.MpcLaw:
        n, m = model.n_states, model.n_inputs
        reference = self.reference(model) if targets.path is None else targets.path
        u_min, u_max = targets.u_min, targets.u_max
        fixed = len(reference) == 1
        u_rows = targets.u_ref[None] if fixed else self.input_references(model, reference, self.u_ref)
        settings: _core._MpcSettings = {
            "horizon": int(self.horizon),
            "q": self.Q.ravel().tolist(),
            "r": self.R.ravel().tolist(),
            "terminal": self.terminal.ravel().tolist(),
            "u_ref": u_rows[-1].tolist(),
            "u_path": u_rows.ravel().tolist() if len(u_rows) > 1 else None,
            "u_min": None if u_min is None else u_min.tolist(),
            "u_max": None if u_max is None else u_max.tolist(),
            "du_max": None if self.du_max is None else self.du_max.tolist(),
            "y_min": None if self.x_min is None else self.x_min.tolist(),
            "y_max": None if self.x_max is None else self.x_max.tolist(),
            "slack_weight": float(self.slack_weight),
            "reference": reference.ravel().tolist(),
            "reference_rows": len(reference),
            "u_start": u_rows[0].tolist(),
            "max_iterations": int(self.max_iterations),
        }
        if self.predictor in TIME_VARYING:
            plant = cast("_core.Pendulum | None", self.plant)  # design_mpc admits built-in plants only
            return model.native().ltv_mpc_law(plant, float(model.dt), self.predictor == "local", settings)
        if self.predictor == "lifted":
            A, B, c = model.K, model.B, model.c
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
            settings,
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
            "plant": None if self.plant is None else system_to_dict(self.plant),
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
            plant=None if meta.get("plant") is None else make_system(meta["plant"]),
        )


def feedforward(step, reference: np.ndarray, n_inputs: int, iterations: int = 3) -> np.ndarray:
    """Per row k of `reference` (rows, n), the input u_k minimising ‖step(r_k, u_k) − r_{k+1}‖
    (the last row: ‖step(r, u) − r‖), by `iterations` Gauss–Newton steps from u = 0 with the
    input's Jacobian by central differences (`central_steps`); exact in one step for a map affine in u (every
    Koopman model's). `step` maps (batch, n), (batch, m) to (batch, n)."""
    here = np.asarray(reference, dtype=np.float64)
    target = np.concatenate([here[1:], here[-1:]])
    u = np.zeros((len(here), n_inputs))
    for _ in range(iterations):
        residual = step(here, u) - target
        jac = np.empty((len(here), here.shape[1], n_inputs))
        for j in range(n_inputs):
            h = central_steps(u[:, j])
            du = np.zeros_like(u)
            du[:, j] = h
            jac[:, :, j] = (step(here, u + du) - step(here, u - du)) / (2 * h[:, None])
        u = u - (np.linalg.pinv(jac) @ residual[..., None])[..., 0]
    if not np.all(np.isfinite(u)):
        raise InvalidInputError("reference: the model's feed-forward along it is not finite (a row off its data?)")
    return u


def _plant_riccati(step, x: np.ndarray, u: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The discrete LQR's Riccati matrix of a one-step map linearised at (x, u) by central
    differences."""
    A, B = step_jacobians(step, x, u)
    try:
        return lqr_riccati("discrete", A, B, Q, R)[1]
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ControlDesignError(f"terminal: the plant's linearisation has no stabilising LQR ({exc})") from None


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
    plant: System | None = None,
    slack_weight: float = 1e4,
) -> MPCController:
    """An `MPCController` for `model` (see the module docstring).

    Q (state weight: a scalar, n_states diagonal entries or a matrix; default I) and R (default I)
    as in `design_lqr`; `u_min` … `u_max` is each input's range (any range, e.g. −2 … −1; u_max alone
    bounds its magnitude, u_min alone leaves it unbounded above), `du_max` each input's change per
    step; `x_min`/`x_max` are soft state bounds (±inf: none); `reference` a state or a trajectory
    (n_steps + 1, n_states); `terminal` an (n_states, n_states) weight on the last predicted state
    (default: the discrete linearised LQR's Riccati matrix at the reference); `u_ref` the input the
    R term is centred on, (n_inputs,) or one row per reference row (default: the feed-forward of the
    predictor's map, `feedforward`); `plant` the built-in system whose RK4 step the ``"exact"`` and
    ``"local"`` predictors use (with the model's dt).

    Parameters
    ----------
    model : KoopmanModel
        The model the predictor comes from.
    Q, R : array_like, optional
        State weight (scalar, n_states diagonal entries or a matrix; default I) and input weight
        (default I).
    horizon : int
        Steps looked ahead.
    u_max, u_min : array_like, optional
        Hard input bounds, a scalar for every input or one per input (±inf: none on that side;
        default none; `u_min` defaults to −u_max where u_max is given).
    du_max : array_like, optional
        Hard bound on each input's change per step.
    x_min, x_max : array_like, optional
        Soft state bounds (±inf: none), held with slacks of weight `slack_weight`.
    reference : array_like, optional
        A state (n_states,) or a trajectory (n_steps + 1, n_states); default x_eq.
    u_ref : array_like, optional
        The input the R term is centred on, one or one per reference row; default the
        feed-forward of the predictor's map.
    terminal : array_like, optional
        Weight on the last predicted state; default the discrete linearised LQR's Riccati matrix.
    predictor : {"lifted", "linearised", "corrected", "exact", "local"}
        What predicts over the horizon (docs/mpc.md).
    plant : System, optional
        The built-in plant of the ``"exact"`` and ``"local"`` predictors.
    slack_weight : float
        ρ, the soft bounds' penalty.

    Returns
    -------
    MPCController

    Raises
    ------
    InvalidInputError
        A model that is not a `KoopmanModel`, or a bad setting (a horizon < 1, u_min > u_max, a
        reference of the wrong shape, an unknown predictor).
    ControlDesignError
        If the default terminal weight's Riccati equation has no stabilising solution.
    """
    require_koopman_model(model, "design_mpc")
    if predictor not in PREDICTORS:
        raise InvalidInputError(f"predictor: expected one of {PREDICTORS}, got {predictor!r}")
    if (predictor in ON_PLANT) != (plant is not None):
        raise InvalidInputError(
            f"plant: the {ON_PLANT} predictors need plant= (a built-in system), and only they take one"
        )
    if plant is not None and not is_builtin(plant):
        raise InvalidInputError(f"plant: expected a built-in system (Pendulum, …), got {type(plant).__name__}")
    if predictor in ("lifted", "corrected", "linearised") and model.kind == "autoencoder":
        raise InvalidInputError(
            f"predictor: {predictor!r} reads the state from z[:n], which an autoencoder's latent is not; "
            "an MPC on it predicts with the plant's own step: predictor='exact' or 'local' with plant="
        )
    n, m = model.n_states, model.n_inputs
    if plant is not None and (plant.n_states, plant.n_inputs) != (n, m):
        raise InvalidInputError(
            f"plant: has {plant.n_states} states and {plant.n_inputs} inputs, the model {n} and {m}"
        )
    horizon = as_count("horizon", horizon, minimum=1)
    Qm = weight("Q", Q, n, np.eye(n))
    Rm = weight("R", R, m, np.eye(m))
    lower = _bound("u_min", u_min, m)  # u_min <= u_max: checked by the core with the law below
    # u_max alone bounds each input's magnitude, as for every controller.
    upper = input_bound("u_max", u_max, m) if lower is None else _bound("u_max", u_max, m)
    rate = _bound("du_max", du_max, m)  # >= 0: checked by the core with the law below
    lo, hi = _bound("x_min", x_min, n), _bound("x_max", x_max, n)
    if lo is not None and hi is not None and np.any(lo > hi):
        raise InvalidInputError(f"x_min: must not exceed x_max, got {lo} and {hi}")
    draft = MPCController(
        predictor, horizon, Qm, Rm, np.zeros((n, n)), model.dt, model,
        None if reference is None else as_float_array("reference", reference),
        None if u_ref is None else as_float_array("u_ref", u_ref),
        upper, lower, rate, lo, hi, as_positive("slack_weight", slack_weight), plant=plant,
    )  # fmt: skip
    reference_rows = draft.reference(model)
    draft.input_references(model, reference_rows, draft.u_ref)  # u_ref's shape checked here
    fixed = reference_rows[-1]
    if terminal is None and plant is not None:
        draft.terminal = _plant_riccati(draft.step(model), fixed, draft.feedforward(model, fixed[None])[0], Qm, Rm)
    elif terminal is None:
        draft.terminal = design_lqr(model, Qm, Rm, method="discrete", design="linearised", x_ref=fixed).riccati
    else:
        draft.terminal = weight("terminal", terminal, n, np.zeros((n, n)))
    draft.law(model)  # every setting checked by the core now, not in a loop; the law is kept
    return draft
