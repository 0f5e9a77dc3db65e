"""Closed loops of a controller (any `koopfast.feedback.Controller`), in the Rust core:
`closed_loop` with ``system=`` controls the true nonlinear plant (RK4, optional input saturation,
measurement and process noise; a `PythonSystem` is stepped in numpy); without it, the model itself
(what the paper plotted).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._arguments import as_count, as_float_array, as_seed, as_threads, as_variances
from ._core import InvalidInputError
from ._types import ArrayLike, System, Variance
from .feedback import Controller, ControllerSession, check_on_failure, report_solver_failures, scoring
from .koopman_model import KoopmanModel, require_koopman_model
from .simulate import check_on_diverge, noise_std, report_divergence, step_plant


@dataclass
class ClosedLoopResult:
    """A closed-loop run: states (batch, n_steps + 1, n), inputs (batch, n_steps, m), per trajectory the
    quadratic cost Σ [(x − x_ref)ᵀ W (x − x_ref) + (u − u_ref)ᵀ R (u − u_ref)]·Δt (+inf if diverged), the
    settling time (s; NaN if the state does not stay within ``settle_tol`` of x_ref until the end),
    the divergence step (−1: none) and the steps whose controller's solve failed (an MPC's QP: the
    controller held its last input there).

    Parameters
    ----------
    states, inputs : ndarray
        As above.
    cost, settling_time : ndarray
        (batch,) per trajectory.
    diverged : ndarray of int
        (batch,) the first non-finite step, −1 for none.
    dt : float
        The step.
    on : str
        What the loop closed on: ``"model"`` or the plant's name.
    solver_failures : ndarray of int
        (batch,) failed solves per trajectory.
    """

    states: np.ndarray
    inputs: np.ndarray
    cost: np.ndarray
    settling_time: np.ndarray
    diverged: np.ndarray
    dt: float
    on: str
    solver_failures: np.ndarray

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.states.shape[1]) * self.dt


def closed_loop(
    model: KoopmanModel,
    controller: Controller,
    x0: ArrayLike,
    n_steps: int,
    *,
    system: System | None = None,
    x_ref: ArrayLike | None = None,
    u_ref: ArrayLike | None = None,
    u_max: ArrayLike | None = None,
    measurement_noise_var: Variance = 0.0,
    process_noise_var: Variance = 0.0,
    seed: int = 0,
    correct: bool = False,
    settle_tol: float = 0.05,
    state_weight: ArrayLike | None = None,
    threads: int | None = None,
    on_diverge: str = "warn",
    on_failure: str = "warn",
    check_system: bool = True,
) -> ClosedLoopResult:
    """Run `controller` (e.g. an `LQRController`) from x0 (batch, n_states) for `n_steps` steps of Δt.

    With ``system`` (e.g. ``Pendulum()``, or your own `PythonSystem`) the loop closes on the true
    nonlinear plant: the controller sees the state plus optional measurement noise, the plant is
    integrated with RK4 and optional process noise. A built-in plant runs wholly in Rust; for a
    `PythonSystem`, each step lifts and applies the law in Rust and advances the plant in numpy.
    A plant other than the one the model records (name or parameters) is refused unless
    ``check_system=False``. Without it the loop closes on the model: pure lifted propagation
    (the paper's plot) or, with ``correct=True``, re-lifted every step.
    x_ref / u_ref / u_max default to the controller's (then x_eq, 0, unbounded).
    ``state_weight`` (n × n, default I) weighs the state error in the reported cost.
    A step whose controller's solve failed (an MPC's QP at its iteration limit, infeasible,
    unfactorisable or non-finite) holds the last input; the counts per trajectory are in the
    result, and ``on_failure`` ("warn", "raise" or "ignore") says whether they raise a
    `SolverWarning` or a `SolverError` after the run.

    Parameters
    ----------
    model : KoopmanModel
        The model the controller was designed for.
    controller : Controller
        An `LQRController`, `MPCController` or any other kind.
    x0 : array_like
        Start states (batch, n_states).
    n_steps : int
        Steps of the model's dt.
    system : System, optional
        The plant (a built-in system or a `PythonSystem`); None closes the loop on the model.
    x_ref, u_ref, u_max : array_like, optional
        Override the controller's reference state, input reference and input bound.
    measurement_noise_var, process_noise_var : float or array_like
        Variances of the noise added to what the controller sees and to the plant's state.
    seed : int
        Seed of the noise (results identical for any thread count).
    correct : bool
        On the model: re-lift every step instead of pure lifted propagation.
    settle_tol : float
        The settling band of every state.
    state_weight : array_like, optional
        The cost's state weight (n, n); default I.
    threads : int, optional
        Rust threads (None: all cores).
    on_diverge : {"warn", "raise", "ignore"}
        What a diverged trajectory does.
    on_failure : {"warn", "raise", "ignore"}
        What steps whose solve failed do, after the run.
    check_system : bool
        Refuse a plant other than the one the model records.

    Returns
    -------
    ClosedLoopResult
        States, inputs, cost, settling times, divergence steps and solver failures per trajectory.

    Raises
    ------
    InvalidInputError
        Bad shapes or settings, a model that is not a `KoopmanModel`, or (with `check_system`) a
        plant the model was not trained on.
    DivergenceError, SolverError
        Under ``on_diverge="raise"`` / ``on_failure="raise"``.
    """
    check_on_diverge(on_diverge)
    check_on_failure(on_failure)
    require_koopman_model(model, "closed_loop")
    n_steps = as_count("n_steps", n_steps)
    targets = controller.targets(model, x_ref, u_ref, u_max)
    rating = scoring(model, controller, targets, state_weight, settle_tol)
    x0 = as_float_array("x0", x0)
    native = model.native()
    from .systems import PythonSystem, RecordedSystem

    if isinstance(system, RecordedSystem):
        raise InvalidInputError(
            f"system: {system.name!r} is a custom system known by name only; pass its PythonSystem to control it"
        )
    if system is not None and check_system:
        model.check_plant(system)
    if isinstance(system, PythonSystem):
        session = ControllerSession(
            controller, len(x0), x_ref=x_ref, u_ref=u_ref, u_max=u_max, threads=threads, on_failure="ignore"
        )
        states, inputs, diverged = _python_plant_loop(
            session, system, x0, n_steps, model.dt, process_noise_var, measurement_noise_var, seed
        )
        scores = native.score(rating, states, inputs, diverged.tolist(), as_threads(threads))
        cost, settled, on = scores.cost, scores.settled, system.name
        failures = session.failed_steps
    else:
        law = controller.law(model, targets)
        if system is None:
            out = native.closed_loop_model(law, rating, x0, n_steps, bool(correct), False, as_threads(threads))
        else:
            out = native.closed_loop_plant(
                system,
                law,
                rating,
                x0,
                n_steps,
                model.dt,
                as_variances("process_noise_var", process_noise_var),
                as_variances("measurement_noise_var", measurement_noise_var),
                as_seed("seed", seed),
                as_threads(threads),
            )
        states, inputs, diverged, cost, settled = out.states, out.inputs, out.diverged, out.cost, out.settled
        on = "model" if system is None else system.name
        failures = out.solver_failures.astype(np.int64)
    report_divergence(diverged, on_diverge)
    report_solver_failures(failures, on_failure)
    settle = np.where(settled >= 0, settled * model.dt, np.nan)
    return ClosedLoopResult(states, inputs, cost * model.dt, settle, diverged, model.dt, on, failures)


def _python_plant_loop(session, system, x0, n_steps, dt, process_noise_var, measurement_noise_var, seed):
    """The closed loop on a `PythonSystem`: u from the controller's `session` at the measured
    state (the state plus measurement noise), the plant stepped in numpy. Returns states, inputs
    and the divergence step (−1: none) per trajectory."""
    n = system.n_states
    if x0.ndim != 2 or x0.shape[1] != n or not np.all(np.isfinite(x0)):
        raise InvalidInputError(f"x0: expected finite states of shape (batch, {n}), got {x0.shape}")
    process = noise_std("process_noise_var", as_variances("process_noise_var", process_noise_var), n)
    measurement = noise_std("measurement_noise_var", as_variances("measurement_noise_var", measurement_noise_var), n)
    rng = np.random.default_rng(as_seed("seed", seed))

    def policy(k, idx, x):
        seen = x + rng.normal(size=x.shape) * measurement if measurement.any() else x
        return session(np.ascontiguousarray(seen), idx)

    return step_plant(system, x0, n_steps, dt, policy, process, rng)
