"""`generate_dataset`: trajectories of a system from random starts under random inputs, by default
the paper's protocol."""

from __future__ import annotations

import numpy as np

from ._arguments import as_count, as_positive, as_seed
from ._core import InvalidInputError, Pendulum
from ._types import ArrayLike, System, Variance
from .data import Dataset
from .simulate import simulate
from .systems import protocol

INPUT_KINDS = ("uniform", "bang")


def generate_dataset(
    system: System | None = None,
    *,
    n_trajectories: int = 8000,
    n_steps: int | None = None,
    dt: float | None = None,
    x0_low: ArrayLike | None = None,
    x0_high: ArrayLike | None = None,
    x0_noise_var: float = 1e-3,
    input_kind: str = "uniform",
    u_low: ArrayLike | None = None,
    u_high: ArrayLike | None = None,
    process_noise_var: Variance = 1e-3,
    measurement_noise_var: Variance = 0.0,
    seed: int = 0,
    threads: int | None = None,
) -> Dataset:
    """Generate trajectories with random starts and random inputs; defaults are the paper's protocol.

    The defaults reproduce the authors' generator: the pendulum (g = 9.81, L = 5), 8000 starts
    x0 ~ U(-2, 2)^2 plus N(0, 1e-3) noise, 200 RK4 steps of dt = 0.01, u ~ U(-1, 1) redrawn every
    step (``input_kind="bang"`` draws ±1 instead, as the paper's text says), and process noise of
    variance 1e-3 added after every step. For another system, the start box, input range, length
    and dt left out come from its protocol (`koopfast.systems.protocol`): the cart-pole's starts
    near upright, for stabilisation there.

    Parameters
    ----------
    system : a built-in system or a `PythonSystem`, default ``Pendulum()``
    n_trajectories, n_steps : int
    dt : float
    x0_low, x0_high : float or array_like (n_states,)
        Box of the uniform initial states.
    x0_noise_var : float
        Variance of Gaussian noise added to x0.
    input_kind : {"uniform", "bang"}
        u ~ U(u_low, u_high), or u in {u_low, u_high} with equal probability; redrawn every step.
    process_noise_var, measurement_noise_var : float or array_like (n_states,)
        See `koopfast.simulate`.
    seed : int
        Seeds the starts, the inputs and the noise.
    threads : int, optional

    Returns
    -------
    Dataset

    Raises
    ------
    InvalidInputError
        For a bad argument. DivergenceError if a trajectory becomes non-finite.
    """
    system = Pendulum() if system is None else system
    defaults = protocol(system)
    n_steps = defaults["n_steps"] if n_steps is None else n_steps
    dt = defaults["dt"] if dt is None else dt
    x0_low = defaults["x0_low"] if x0_low is None else x0_low
    x0_high = defaults["x0_high"] if x0_high is None else x0_high
    u_low = defaults["u_low"] if u_low is None else u_low
    u_high = defaults["u_high"] if u_high is None else u_high
    n_trajectories = as_count("n_trajectories", n_trajectories)
    n_steps = as_count("n_steps", n_steps)
    dt = as_positive("dt", dt)
    seed = as_seed("seed", seed)
    if input_kind not in INPUT_KINDS:
        raise InvalidInputError(f"input_kind: expected one of {INPUT_KINDS}, got {input_kind!r}")
    bounds = np.broadcast_arrays(*(np.asarray(b, dtype=np.float64) for b in (x0_low, x0_high, u_low, u_high)))
    if (
        not all(np.all(np.isfinite(b)) for b in bounds)
        or np.any(bounds[0] > bounds[1])
        or np.any(bounds[2] > bounds[3])
    ):
        raise InvalidInputError("x0_low/x0_high/u_low/u_high: expected finite bounds with low <= high")
    if not (np.isfinite(x0_noise_var) and x0_noise_var >= 0):
        raise InvalidInputError(f"x0_noise_var: expected a finite variance >= 0, got {x0_noise_var!r}")

    rng = np.random.default_rng(seed)
    n, m = system.n_states, system.n_inputs
    x0 = rng.uniform(np.asarray(x0_low, float), np.asarray(x0_high, float), size=(n_trajectories, n))
    if x0_noise_var > 0:
        x0 += rng.normal(0.0, np.sqrt(x0_noise_var), size=x0.shape)
    shape = (n_trajectories, n_steps, m)
    if input_kind == "uniform":
        u = rng.uniform(np.asarray(u_low, float), np.asarray(u_high, float), size=shape)
    else:
        u = np.where(rng.random(shape) < 0.5, np.asarray(u_low, float), np.asarray(u_high, float))
    x = simulate(
        system,
        x0,
        u,
        dt,
        process_noise_var=process_noise_var,
        measurement_noise_var=measurement_noise_var,
        seed=seed,
        threads=threads,
        on_diverge="raise",
    )
    as_list = lambda v: np.asarray(v, dtype=np.float64).tolist()  # noqa: E731  (a scalar stays a scalar)
    config = {
        "n_trajectories": n_trajectories,
        "n_steps": n_steps,
        "dt": dt,
        "x0_low": as_list(x0_low),
        "x0_high": as_list(x0_high),
        "x0_noise_var": float(x0_noise_var),
        "input_kind": input_kind,
        "u_low": as_list(u_low),
        "u_high": as_list(u_high),
        "process_noise_var": as_list(process_noise_var),
        "measurement_noise_var": as_list(measurement_noise_var),
        "seed": seed,
    }
    return Dataset(x, u, dt, system, config, np.arange(n_trajectories, dtype=np.int64))
