"""Feedback laws: the interface every controller implements, and how a closed loop is scored.

A `Controller` is designed for one model and is a callable, ``controller(x) -> u``. Each kind
(`koopfast.LQRController`, …) says how it becomes a law in the Rust core (`native_law`) and how
it is stored in a model file (`to_file` / `from_file`, under the kind's name in `KINDS`); the
loops (`koopfast.closed_loop`, `koopfast.monte_carlo`) and the model file take any kind the same
way. How a finished run is rated — the quadratic cost and the settling time — is separate
(`scoring`), so computing one input never needs a settle tolerance.

References and bounds given to a loop override the controller's own; either defaults to the
model's equilibrium, a zero input and no bound (`Targets`).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from . import _core
from ._core import InvalidInputError
from ._types import ArrayLike
from ._validate import as_float_array, as_positive, as_threads

if TYPE_CHECKING:
    from .koopman_model import KoopmanModel


def vector(name: str, value: Any, size: int, *, allow_infinite: bool = False) -> np.ndarray:
    """`value` (a scalar or `size` values) as a float64 vector; `InvalidInputError` naming it."""
    v = as_float_array(name, value)
    v = np.full(size, float(v)) if v.ndim == 0 else v
    if v.shape != (size,) or not np.all(np.isfinite(v) | allow_infinite) or np.any(np.isnan(v)):
        raise InvalidInputError(f"{name}: expected a scalar or {size} finite values, got shape {v.shape}")
    return v


def weight(name: str, value: Any, size: int, default: np.ndarray) -> np.ndarray:
    """A symmetric weight from a scalar, `size` diagonal entries or a (size, size) matrix."""
    if value is None:
        return default
    w = as_float_array(name, value)
    if w.ndim == 0:
        w = np.full(size, float(w))
    if w.ndim == 1:
        w = np.diag(w)
    if w.shape != (size, size):
        raise InvalidInputError(
            f"{name}: expected a scalar, {size} diagonal entries or a ({size}, {size}) matrix, got shape {w.shape}"
        )
    if not np.all(np.isfinite(w)) or not np.allclose(w, w.T, rtol=1e-12, atol=1e-12):
        raise InvalidInputError(f"{name}: must be finite and symmetric")
    return w


def input_bound(name: str, value: Any, size: int) -> np.ndarray | None:
    """A per-input bound ≥ 0 (infinite: unbounded), or None."""
    if value is None:
        return None
    v = vector(name, value, size, allow_infinite=True)
    if np.any(~(v >= 0)):
        raise InvalidInputError(f"{name}: expected values >= 0, got {v}")
    return v


@dataclass(frozen=True)
class Targets:
    """What one run regulates to: the reference state and input, and the input bound (None: none).
    A controller that looks ahead also gets the reference as a trajectory (`path`, rows of states
    over the loop's time; x_ref is then its last row)."""

    x_ref: np.ndarray
    u_ref: np.ndarray
    u_max: np.ndarray | None
    path: np.ndarray | None = None


class Controller(abc.ABC):
    """A feedback law designed for `model`: ``controller(x)`` gives the input at one measured
    state x (n_states,) → (n_inputs,), or at a batch (batch, n_states) → (batch, n_inputs),
    computed in the Rust core.

    Every kind has ``model`` (the model it was designed for), ``dt``, the input weight ``R`` (the
    loops' cost uses it), and its own ``x_ref``, ``u_ref`` and ``u_max`` (None: the defaults)."""

    kind: ClassVar[str]
    model: KoopmanModel
    dt: float
    R: np.ndarray
    x_ref: np.ndarray | None
    u_ref: np.ndarray | None
    u_max: np.ndarray | None

    @abc.abstractmethod
    def native_law(self, model: KoopmanModel, targets: Targets) -> Any:
        """The law in the Rust core for `model`, regulating to `targets`."""

    @abc.abstractmethod
    def to_file(self) -> tuple[dict[str, np.ndarray], dict]:
        """Arrays (float64) and JSON metadata under which a model file stores this controller."""

    @classmethod
    @abc.abstractmethod
    def from_file(cls, model: KoopmanModel, arrays: dict[str, np.ndarray], meta: dict) -> Controller:
        """The controller `to_file` stored, designed for `model`; ValueError if it does not fit."""

    def targets(
        self, model: KoopmanModel, x_ref: ArrayLike | None = None, u_ref: ArrayLike | None = None, u_max=None
    ) -> Targets:
        """The references and bound as given, else the controller's, else x_eq, 0 and none."""
        n, m = model.n_states, model.n_inputs
        pick = lambda given, own: own if given is None else given  # noqa: E731
        x = pick(x_ref, self.x_ref)
        u = pick(u_ref, self.u_ref)
        return Targets(
            vector("x_ref", model.x_eq if x is None else x, n),
            vector("u_ref", np.zeros(m) if u is None else u, m),
            input_bound("u_max", pick(u_max, self.u_max), m),
        )

    def __getstate__(self) -> dict:
        # The cached law holds the Rust engine's objects, which do not pickle; it is rebuilt on use.
        return {k: v for k, v in self.__dict__.items() if k != "_cached_law"}

    def __call__(self, x: ArrayLike, *, threads: int | None = None) -> np.ndarray:
        model = self.model
        x = as_float_array("x", x)
        if x.ndim not in (1, 2):
            raise InvalidInputError(
                f"x: expected one state ({model.n_states},) or a batch (batch, {model.n_states}), got shape {x.shape}"
            )
        native = model.native()
        cached = self.__dict__.get("_cached_law")
        if cached is None or cached[0] is not native:  # built once: a real-time loop calls this every step
            cached = (native, self.native_law(model, self.targets(model)))
            self.__dict__["_cached_law"] = cached
        u = native.law_inputs(cached[1], np.atleast_2d(x), as_threads(threads))
        return u[0] if x.ndim == 1 else u


def scoring(
    model: KoopmanModel,
    controller: Controller,
    targets: Targets,
    state_weight: ArrayLike | None,
    settle_tol: float,
) -> _core.Scoring:
    """How the loops rate a run: (x − x_ref)ᵀ W (x − x_ref) + (u − u_ref)ᵀ R (u − u_ref) per step with
    W = `state_weight` (default I) and the controller's R; settled within `settle_tol` of x_ref."""
    n = model.n_states
    W = weight("state_weight", state_weight, n, np.eye(n))
    return _core.Scoring(
        W.ravel().tolist(),
        np.asarray(controller.R, dtype=np.float64).ravel().tolist(),
        targets.x_ref.tolist(),
        targets.u_ref.tolist(),
        as_positive("settle_tol", settle_tol),
    )


KINDS: dict[str, type[Controller]] = {}


def register(cls: type[Controller]) -> type[Controller]:
    """Class decorator: make a controller kind readable from model files under ``cls.kind``."""
    KINDS[cls.kind] = cls
    return cls


def controller_to_file(controller: Controller) -> tuple[dict[str, np.ndarray], dict]:
    """`controller`'s arrays, each named ``controller.<name>``, and its metadata with its kind."""
    if not isinstance(controller, Controller) or type(controller).kind not in KINDS:
        raise InvalidInputError(f"controller: expected a koopfast controller, got {type(controller).__name__}")
    arrays, meta = controller.to_file()
    return {f"controller.{k}": np.asarray(v, dtype=np.float64) for k, v in arrays.items()}, {
        "kind": controller.kind,
        **meta,
    }


def controller_from_file(model: KoopmanModel, arrays: dict[str, np.ndarray], meta: dict) -> Controller:
    """The controller a model file stores (files written before kinds were recorded hold an LQR)."""
    kind = meta.get("kind", "lqr")
    if kind not in KINDS:
        raise ValueError(f"controller kind {kind!r} is not one of {sorted(KINDS)}")
    own = {k.removeprefix("controller."): v for k, v in arrays.items() if k.startswith("controller.")}
    return KINDS[kind].from_file(model, own, meta)
