"""Batched simulation of the built-in controlled systems (RK4, zero-order-hold input)."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from . import _core
from ._arguments import as_float_array, as_seed, as_threads, as_variances
from ._core import DivergenceError, InvalidInputError
from ._types import ArrayLike, System, Variance
from .errors import NonFiniteWarning

if TYPE_CHECKING:
    from .systems import PythonSystem

_ON_DIVERGE = ("warn", "raise", "ignore")


def check_on_diverge(on_diverge: str) -> None:
    if on_diverge not in _ON_DIVERGE:
        raise InvalidInputError(f"on_diverge: expected one of {_ON_DIVERGE}, got {on_diverge!r}")


def report_divergence(diverged: np.ndarray, on_diverge: str, stacklevel: int = 3) -> None:
    """Warn or raise, per `on_diverge`, about trajectories with a divergence step (>= 0)."""
    bad = np.flatnonzero(diverged >= 0)
    if bad.size and on_diverge != "ignore":
        shown = ", ".join(f"{i} (step {diverged[i]})" for i in bad[:5])
        more = f" and {bad.size - 5} more" if bad.size > 5 else ""
        message = f"{bad.size} of {len(diverged)} trajectories became non-finite: {shown}{more}"
        if on_diverge == "raise":
            raise DivergenceError(message)
        warnings.warn(message, NonFiniteWarning, stacklevel=stacklevel)


def simulate(
    system: System,
    x0: ArrayLike,
    u: ArrayLike,
    dt: float,
    *,
    process_noise_var: Variance = 0.0,
    measurement_noise_var: Variance = 0.0,
    seed: int = 0,
    threads: int | None = None,
    on_diverge: str = "warn",
) -> np.ndarray:
    """Simulate a batch of trajectories with classical RK4, u held constant over each step.

    Parameters
    ----------
    system : Pendulum, VanDerPol, Duffing, CartPole, DcMotor or a `PythonSystem`
        The plant. A `PythonSystem` is stepped in numpy with the same RK4 (its right-hand side is
        called four times per step for the whole batch); its noise is drawn from one numpy
        generator seeded with `seed`, so it is reproducible but not the built-ins' streams.
    x0 : array_like, shape (batch, n_states)
        Initial states.
    u : array_like, shape (batch, n_steps, n_inputs)
        Inputs; u[:, k] acts over [k·dt, (k+1)·dt).
    dt : float
        Step size, > 0.
    process_noise_var : float or array_like of shape (n_states,)
        Variance of N(0, ·) noise added to the state after every step and propagated (what the
        paper's code does).
    measurement_noise_var : float or array_like of shape (n_states,)
        Variance of noise added to the returned states only.
    seed : int
        Seed of the noise. Draws are keyed by (seed, trajectory), so the output is bit-identical for
        any number of threads.
    threads : int, optional
        Number of threads; all cores by default.
    on_diverge : {"warn", "raise", "ignore"}
        What to do when a trajectory becomes non-finite. Its rows are NaN from that step on and the
        rest of the batch is unaffected; "warn" emits a `NonFiniteWarning`, "raise" a
        `DivergenceError`.

    Returns
    -------
    x : ndarray, shape (batch, n_steps + 1, n_states)
        float64, C order; x[:, 0] = x0.
        A diverged trajectory's rows are NaN from its first non-finite step on
        (`diverged_steps` finds it).

    Raises
    ------
    InvalidInputError
        Wrong shapes, non-finite x0/u, dt <= 0, negative variances, bad seed or threads.
    DivergenceError
        If `on_diverge="raise"` and a trajectory diverged.

    Examples
    --------
    >>> import numpy as np, koopfast
    >>> x = koopfast.simulate(koopfast.Pendulum(), np.array([[1.0, 0.0]]), np.zeros((1, 100, 1)), 0.01)
    >>> x.shape
    (1, 101, 2)
    """
    check_on_diverge(on_diverge)
    if isinstance(dt, bool) or not isinstance(dt, (int, float, np.floating, np.integer)):
        raise InvalidInputError(f"dt: expected a number, got {type(dt).__name__}")
    from .systems import PythonSystem, RecordedSystem

    if isinstance(system, RecordedSystem):
        raise InvalidInputError(
            f"system: {system.name!r} is a custom system known by name only; pass its PythonSystem to simulate it"
        )
    if isinstance(system, PythonSystem):
        x, diverged = simulate_python(
            system,
            as_float_array("x0", x0),
            as_float_array("u", u),
            float(dt),
            as_variances("process_noise_var", process_noise_var),
            as_variances("measurement_noise_var", measurement_noise_var),
            as_seed("seed", seed),
        )
        report_divergence(diverged, on_diverge, stacklevel=3)
        return x
    out = _core.simulate(
        system,
        as_float_array("x0", x0),
        as_float_array("u", u),
        float(dt),
        as_variances("process_noise_var", process_noise_var),
        as_variances("measurement_noise_var", measurement_noise_var),
        as_seed("seed", seed),
        as_threads(threads),
    )
    report_divergence(out.diverged, on_diverge, stacklevel=3)
    return out.states


def diverged_steps(x: ArrayLike) -> np.ndarray:
    """Per trajectory of `x` (batch, n_steps + 1, n_states), as `simulate`, `KoopmanModel.rollout`
    and `closed_loop` return them, the first step whose state is non-finite, or −1 if none.

    Parameters
    ----------
    x : array_like
        Trajectories (batch, n_steps + 1, n_states).

    Returns
    -------
    ndarray of int
        (batch,) steps, −1 where a trajectory stays finite.

    Raises
    ------
    InvalidInputError
        If `x` is not three-dimensional.
    """
    bad = ~np.all(np.isfinite(as_float_array("x", x, ndim=3)), axis=2)
    return np.where(bad.any(axis=1), bad.argmax(axis=1), -1)


def noise_std(name: str, var: list[float], n: int) -> np.ndarray:
    v = np.asarray(var, dtype=np.float64)
    if v.size not in (1, n) or not np.all(np.isfinite(v)) or np.any(v < 0):
        raise InvalidInputError(f"{name}: expected a variance >= 0 or {n} of them, got {var}")
    return np.sqrt(np.broadcast_to(v, (n,)))


def simulate_python(
    system: PythonSystem,
    x0: np.ndarray,
    u: np.ndarray,
    dt: float,
    process_noise_var: list[float],
    measurement_noise_var: list[float],
    seed: int,
):
    """`simulate` for a `PythonSystem`: (states, divergence step or −1 per trajectory)."""
    n, m = system.n_states, system.n_inputs
    if x0.ndim != 2 or x0.shape[1] != n:
        raise InvalidInputError(f"x0: expected shape (batch, n_states={n}), got {x0.shape}")
    if u.ndim != 3 or u.shape[0] != x0.shape[0] or u.shape[2] != m:
        raise InvalidInputError(f"u: expected shape (batch={x0.shape[0]}, n_steps, n_inputs={m}), got {u.shape}")
    if not (np.isfinite(dt) and dt > 0):
        raise InvalidInputError(f"dt: must be finite and > 0, got {dt}")
    for name, arr in (("x0", x0), ("u", u)):
        if not np.all(np.isfinite(arr)):
            raise InvalidInputError(f"{name} holds a non-finite value")
    process, measurement = (
        noise_std("process_noise_var", process_noise_var, n),
        noise_std("measurement_noise_var", measurement_noise_var, n),
    )
    rng = np.random.default_rng(seed)
    x, _, diverged = step_plant(system, x0, u.shape[1], dt, lambda k, idx, _x: u[idx, k], process, rng)
    if measurement.any():
        x = x + rng.normal(size=x.shape) * measurement
    return x, diverged


def step_plant(
    system: PythonSystem,
    x0: np.ndarray,
    n_steps: int,
    dt: float,
    policy: Callable[[int, np.ndarray, np.ndarray], np.ndarray],
    process_std: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Advance a `PythonSystem` (its own step or RK4 on its right-hand side) from x0 (batch, n) for
    `n_steps` steps of `dt`, with u = policy(k, live trajectories' indices, their states) at step k
    and N(0, process_std²) noise from `rng` added after each step. A trajectory that becomes
    non-finite stops there. Returns states (batch, n_steps + 1, n), NaN after a divergence, the
    inputs (batch, n_steps, m) and the divergence step per trajectory (−1: none)."""
    batch = len(x0)
    states = np.full((batch, n_steps + 1, system.n_states), np.nan)
    inputs = np.full((batch, n_steps, system.n_inputs), np.nan)
    states[:, 0] = x0
    diverged = np.full(batch, -1, dtype=np.int64)
    alive = np.arange(batch)
    for k in range(n_steps):
        if not alive.size:
            break
        x = states[alive, k]
        u = policy(k, alive, x)
        with np.errstate(all="ignore"):
            nxt = system.advance(x, u, dt)
            if process_std.any():
                nxt = nxt + rng.normal(size=nxt.shape) * process_std
        inputs[alive, k] = u
        ok = np.all(np.isfinite(nxt), axis=1)
        states[alive[ok], k + 1] = nxt[ok]
        diverged[alive[~ok]] = k + 1
        alive = alive[ok]
    return states, inputs, diverged
