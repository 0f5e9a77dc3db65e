"""Feedback laws: the interface every controller implements, and how a closed loop is scored.

A `Controller` is designed for one model and is a callable, ``controller(x) -> u``. Each kind
(`koopfast.LQRController`, …) says how it becomes a law in the Rust core (`native_law`) and how
it is stored in a model file (`to_file` / `from_file`, under the kind's name in `KINDS`); the
loops (`koopfast.closed_loop`, `koopfast.monte_carlo`) and the model file take any kind the same
way. How a finished run is rated — the quadratic cost and the settling time — is separate
(`scoring`), so computing one input never needs a settle tolerance.

References and bounds given to a loop override the controller's own; either defaults to the
model's equilibrium, a zero input and no bound (`Targets`).

`ControllerSession` (``controller.session()``) is a controller stepped by the caller's own loop:
it keeps what a controller with memory needs between steps (an MPC's last input, warm start and
place in a reference trajectory), as koopfast's loops do, and counts the steps whose solve failed.
"""

from __future__ import annotations

import abc
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from . import _core
from ._arguments import as_count, as_float_array, as_positive, as_threads
from ._core import InvalidInputError
from ._types import ArrayLike
from .errors import SolverError, SolverWarning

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


def _targets_key(targets: Targets) -> tuple:
    """`targets` as a comparable value: each array's shape and bytes (None where unset)."""
    arrays = (targets.x_ref, targets.u_ref, targets.u_min, targets.u_max, targets.path)
    return tuple(None if a is None else (a.shape, a.tobytes()) for a in arrays)


@dataclass(frozen=True)
class Targets:
    """What one run regulates to: the reference state and input, and the input range (u_min,
    u_max; None: unbounded on that side). A controller that looks ahead also gets the reference as
    a trajectory (`path`, rows of states over the loop's time; x_ref is then its last row)."""

    x_ref: np.ndarray
    u_ref: np.ndarray
    u_max: np.ndarray | None
    path: np.ndarray | None = None
    u_min: np.ndarray | None = None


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
        """The references and bound as given, else the controller's, else x_eq, the model's
        steady input at x_ref (`KoopmanModel.steady_input`) and none; the bound u_max is on each
        input's magnitude (the range −u_max … u_max)."""
        n, m = model.n_states, model.n_inputs
        pick = lambda given, own: own if given is None else given  # noqa: E731
        x = vector("x_ref", pick(x_ref, self.x_ref if self.x_ref is not None else model.x_eq), n)
        u = pick(u_ref, self.u_ref)
        bound = input_bound("u_max", pick(u_max, self.u_max), m)
        return Targets(
            x,
            vector("u_ref", model.steady_input(x) if u is None else u, m),
            bound,
            u_min=None if bound is None else -bound,
        )

    def law(self, model: KoopmanModel, targets: Targets | None = None) -> Any:
        """The law in the Rust core for `model` regulating to `targets` (default the controller's
        own, `targets`), built once and kept while the model, the targets and the controller's
        settings stay the same: every loop, session, call and export of one design shares it."""
        return self._native_and_law(model, targets)[1]

    def _native_and_law(self, model: KoopmanModel, targets: Targets | None = None) -> tuple[Any, Any]:
        """`model.native()` (its fingerprint read once) and `law`."""
        native = model.native()
        kept = self.__dict__.get("_cached_law")
        key = None if targets is None else _targets_key(targets)
        if kept is not None and kept[0] is native and (kept[1] if key is None else kept[2] == key):
            return native, kept[3]
        own = targets is None
        targets = self.targets(model) if targets is None else targets
        law = self.native_law(model, targets)
        self.__dict__["_cached_law"] = (native, own, _targets_key(targets) if key is None else key, law)
        return native, law

    def __setattr__(self, name: str, value: Any) -> None:
        # A changed setting: the kept law is built again on next use.
        self.__dict__.pop("_cached_law", None)
        super().__setattr__(name, value)

    def __getstate__(self) -> dict:
        # The kept law holds the Rust engine's objects, which do not pickle; it is rebuilt on use.
        return {k: v for k, v in self.__dict__.items() if k != "_cached_law"}

    def session(
        self,
        batch: int = 1,
        *,
        x_ref: ArrayLike | None = None,
        u_ref: ArrayLike | None = None,
        u_max: ArrayLike | None = None,
        threads: int | None = None,
        on_failure: str = "warn",
    ) -> ControllerSession:
        """This controller stepped by your own loop, for `batch` trajectories at once.

        Parameters
        ----------
        batch : int
            Trajectories stepped together (default one); each keeps its own memory.
        x_ref, u_ref, u_max : array_like, optional
            As `koopfast.closed_loop`'s: they override the controller's own.
        threads : int, optional
            Rust threads for a batch (None: all cores; one state is always one thread).
        on_failure : {"warn", "raise", "ignore"}
            What a step whose solve failed does: `SolverWarning`, `SolverError`, or nothing (the
            counts are kept either way).

        Returns
        -------
        ControllerSession
            ``session(x)`` gives the input at the measured state(s) and advances one step.
        """
        return ControllerSession(
            self, batch, x_ref=x_ref, u_ref=u_ref, u_max=u_max, threads=threads, on_failure=on_failure
        )

    def __call__(self, x: ArrayLike, *, threads: int | None = None) -> np.ndarray:
        """The input at `x` as the first step of a run of its own: memoryless, so a controller
        with memory (an MPC's last input and warm start, a reference trajectory's time) starts
        afresh at every call. A loop of your own takes `session` instead."""
        model = self.model
        x = as_float_array("x", x)
        if x.ndim not in (1, 2):
            raise InvalidInputError(
                f"x: expected one state ({model.n_states},) or a batch (batch, {model.n_states}), got shape {x.shape}"
            )
        native, law = self._native_and_law(model)
        u = native.law_inputs(law, np.atleast_2d(x), as_threads(threads))
        return u[0] if x.ndim == 1 else u


ON_FAILURE = ("warn", "raise", "ignore")
FAILURE_KINDS = ("iteration_limit", "infeasible", "factorisation", "non_finite")


def check_on_failure(on_failure: str) -> None:
    """`InvalidInputError` unless `on_failure` is one of `ON_FAILURE`."""
    if on_failure not in ON_FAILURE:
        raise InvalidInputError(f"on_failure: expected one of {ON_FAILURE}, got {on_failure!r}")


def report_solver_failures(failures: np.ndarray, on_failure: str, stacklevel: int = 3) -> None:
    """Warn or raise, per `on_failure`, about trajectories with steps whose solve failed
    (`failures`: a count per trajectory)."""
    bad = np.flatnonzero(failures > 0)
    if bad.size and on_failure != "ignore":
        shown = ", ".join(f"{i} ({int(failures[i])} steps)" for i in bad[:5])
        more = f" and {bad.size - 5} more" if bad.size > 5 else ""
        message = (
            f"the controller's solve failed in {bad.size} of {len(failures)} trajectories: {shown}{more}; "
            "it held the last input at those steps"
        )
        if on_failure == "raise":
            raise SolverError(message)
        warnings.warn(message, SolverWarning, stacklevel=stacklevel)


class ControllerSession:
    """A controller stepped by your own loop (a robot, a simulator you step, a gym loop): built by
    `Controller.session`.

    ``session(x)`` gives the input at the measured state x (n_states,), or at one state per
    trajectory (batch, n_states), and advances the session one step. Between calls it keeps what
    koopfast's own loops keep: the last applied input (rate bounds), the step index into a
    reference trajectory, and the QP's warm start, per trajectory. Given the states a loop of
    `koopfast.closed_loop` saw, it returns the inputs that loop applied.

    Parameters
    ----------
    controller : Controller
        The controller stepped.
    batch, x_ref, u_ref, u_max, threads, on_failure
        As `Controller.session`'s.

    Attributes
    ----------
    step : int
        Steps taken since the start or the last `reset`.
    failures : dict of str to ndarray
        Per kind of failure (`FAILURE_KINDS`), the steps of each trajectory whose solve failed.
        At such a step the controller held its last input within the input bounds (at the
        first step, the input reference).
    failed_steps : ndarray
        Per trajectory, those steps of any kind.
    """

    def __init__(
        self,
        controller: Controller,
        batch: int = 1,
        *,
        x_ref: ArrayLike | None = None,
        u_ref: ArrayLike | None = None,
        u_max: ArrayLike | None = None,
        threads: int | None = None,
        on_failure: str = "warn",
    ) -> None:
        model = controller.model
        check_on_failure(on_failure)
        self.controller = controller
        self.batch = as_count("batch", batch, minimum=1)
        self.on_failure = on_failure
        self._native = model.native()
        given = any(v is not None for v in (x_ref, u_ref, u_max))
        self._law = controller.law(model, controller.targets(model, x_ref, u_ref, u_max) if given else None)
        self._threads = as_threads(threads)
        self._shape = (model.n_states,)
        self._m = model.n_inputs
        self._everyone = list(range(self.batch))
        self.reset()

    def reset(self) -> None:
        """Back to the first step: every trajectory's memory afresh, the counts at zero."""
        self._run = self._native.law_run(self._law, self.batch)
        self._failed = 0
        self.step = 0

    def __call__(self, x: ArrayLike, trajectories: ArrayLike | None = None) -> np.ndarray:
        """The input(s) at the measured state(s) `x`; advances one step.

        Parameters
        ----------
        x : array_like
            (n_states,) for a session of one trajectory, else (batch, n_states), or one row per
            index in `trajectories`.
        trajectories : array_like of int, optional
            Which of the session's trajectories the rows of `x` are (default all, in order): a
            loop whose trajectories end at different steps steps only those still running.

        Returns
        -------
        ndarray
            (n_inputs,) for one state, else (rows, n_inputs).

        Raises
        ------
        InvalidInputError
            `x` of the wrong shape or not finite, `trajectories` outside the session.
        SolverError
            Under ``on_failure="raise"``, a step whose solve failed.
        """
        x = np.ascontiguousarray(x, dtype=np.float64)
        one = x.shape == self._shape
        rows = x[None] if one else x
        if rows.ndim != 2 or rows.shape[1:] != self._shape:
            raise InvalidInputError(
                f"x: expected one state {self._shape} or a batch (rows, {self._shape[0]}), got shape {x.shape}"
            )
        which = self._everyone if trajectories is None else [int(t) for t in np.ravel(trajectories)]
        u = self._native.law_run_inputs(self._law, self._run, rows, which, self.step, self._threads)
        self.step += 1
        if self._run.failed > self._failed:
            self._failed = self._run.failed
            report_solver_failures(self.failed_steps, self.on_failure, stacklevel=3)
        return u[0] if one else u

    def applied(self, u: ArrayLike, trajectories: ArrayLike | None = None) -> None:
        """Tell the session the input actually applied at the last step (a plant that
        saturated, an operator's override), where it differs from the one given: an MPC's rate
        bound and warm start then start from it.

        Parameters
        ----------
        u : array_like
            (n_inputs,) for a session of one trajectory, else one row per trajectory.
        trajectories : array_like of int, optional
            Which trajectories the rows of `u` are (default all, in order).
        """
        rows = np.atleast_2d(as_float_array("u", u))
        which = self._everyone if trajectories is None else [int(t) for t in np.ravel(trajectories)]
        if rows.shape != (len(which), self._m):
            raise InvalidInputError(f"u: expected ({len(which)}, {self._m}) inputs, got shape {np.shape(u)}")
        for t, row in zip(which, rows):
            self._native.law_run_applied(self._law, self._run, t, row.tolist())

    @property
    def failures(self) -> dict[str, np.ndarray]:
        counts = self._native.law_run_failures(self._law, self._run).astype(np.int64)
        return {kind: counts[:, i] for i, kind in enumerate(FAILURE_KINDS)}

    @property
    def failed_steps(self) -> np.ndarray:
        """Per trajectory, the steps whose solve failed, of any kind."""
        return self._native.law_run_failures(self._law, self._run).sum(axis=1).astype(np.int64)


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
