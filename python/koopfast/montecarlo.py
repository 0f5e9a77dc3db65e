"""Monte-Carlo closed loops: a model + controller over many starts and noise draws, in chunks.

`monte_carlo` splits the starts into chunks of `chunk_size`; each chunk is one `closed_loop` call
in the Rust core with its own noise seed (``seed`` and the chunk's index), and returns only its
per-trajectory cost, settling time and divergence, so the states never cross a process boundary.
``runner="local"`` runs the chunks one after another in this process (the Rust core's threads
within each); ``runner="ray"`` runs each as a Ray task of one CPU and one Rust thread (an existing
cluster at `address` or ``RAY_ADDRESS``, else a local Ray on this machine's cores). The chunks and
their seeds do not depend on the runner or the thread count, so neither changes the result.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._arguments import as_count, as_float_array, as_seed
from ._core import InvalidInputError
from ._ray import start_ray
from ._types import ArrayLike, System, Variance
from .feedback import Controller, check_on_failure, report_solver_failures
from .koopman_model import KoopmanModel
from .loops import closed_loop
from .systems import protocol

RUNNERS = ("local", "ray")
QUANTILES = (0.05, 0.5, 0.95, 0.99)


@dataclass
class MonteCarloResult:
    """Closed-loop statistics over `n_trajectories` runs of `seconds` each: the fraction settled
    (within ``settle_tol`` of the reference until the end) and diverged, quantiles of the settling
    time (settled runs) and of the cost (finite ones), the worst runs by cost (diverged first),
    and every run's x0, cost and settling time (NaN: not settled)."""

    n_trajectories: int
    seconds: float
    settled_fraction: float
    diverged_fraction: float
    settling_time_quantiles: dict[str, float]
    cost_quantiles: dict[str, float]
    worst: list[dict]
    chunks: int
    runner: str
    x0: np.ndarray = field(repr=False)
    cost: np.ndarray = field(repr=False)
    settling_time: np.ndarray = field(repr=False)
    solver_failures: np.ndarray = field(repr=False)
    solver_failed_fraction: float = 0.0

    def summary(self) -> dict:
        """Everything but the per-run arrays, JSON-ready."""
        arrays = ("x0", "cost", "settling_time", "solver_failures")
        return {k: v for k, v in self.__dict__.items() if k not in arrays}


def _starts(x0, n_starts, x0_low, x0_high, system: System, seed: int) -> np.ndarray:
    if x0 is not None:
        if n_starts is not None or x0_low is not None or x0_high is not None:
            raise InvalidInputError("x0: give the starts or n_starts (with x0_low/x0_high), not both")
        x0 = as_float_array("x0", x0)
        if x0.ndim != 2 or x0.shape[1] != system.n_states or not len(x0):
            raise InvalidInputError(f"x0: expected starts of shape (batch, {system.n_states}), got {x0.shape}")
        return x0
    if n_starts is None:
        raise InvalidInputError("n_starts: give the number of random starts, or the starts as x0")
    box = protocol(system)
    lo = box["x0_low"] if x0_low is None else as_float_array("x0_low", x0_low)
    hi = box["x0_high"] if x0_high is None else as_float_array("x0_high", x0_high)
    return np.random.default_rng(seed).uniform(lo, hi, (as_count("n_starts", n_starts, minimum=1), system.n_states))


def _chunk(job: dict, model, controller, system) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One chunk's closed loop: (cost, settling time, diverged step, failed solves) per trajectory."""
    res = closed_loop(
        model, controller, job["x0"], job["n_steps"], system=system, seed=job["seed"], on_diverge="ignore",
        on_failure="ignore", threads=job["threads"], **job["options"],
    )  # fmt: skip
    return res.cost, res.settling_time, res.diverged, res.solver_failures


def _run_on_ray(jobs: list[dict], shared: tuple, address: str | None) -> list:
    """The chunks as Ray tasks of one CPU and one Rust thread each; the model, controller and
    plant are put in the object store once and passed by reference."""
    ray = start_ray("runner", address)
    task = ray.remote(num_cpus=1)(_chunk)
    refs = [ray.put(obj) for obj in shared]
    return ray.get([task.remote({**job, "threads": 1}, *refs) for job in jobs])


def _quantiles(values: np.ndarray) -> dict[str, float]:
    return {f"q{round(q * 100):02d}": float(np.quantile(values, q)) for q in QUANTILES} if values.size else {}


def monte_carlo(
    model: KoopmanModel,
    controller: Controller,
    system: System,
    n_steps: int,
    *,
    x0: ArrayLike | None = None,
    n_starts: int | None = None,
    x0_low: ArrayLike | None = None,
    x0_high: ArrayLike | None = None,
    process_noise_var: Variance = 0.0,
    measurement_noise_var: Variance = 0.0,
    u_max: ArrayLike | None = None,
    settle_tol: float = 0.05,
    seed: int = 0,
    chunk_size: int = 2000,
    n_worst: int = 5,
    runner: str = "local",
    address: str | None = None,
    threads: int | None = None,
    on_failure: str = "warn",
) -> MonteCarloResult:
    """`controller` on the plant `system` from `x0`, or from `n_starts` starts uniform in
    [x0_low, x0_high] (default: the system's protocol box) drawn from `seed`, for `n_steps` steps,
    with the given noise; see the module docstring for `runner`, `address` and the chunks.
    `threads` is the Rust core's per chunk with ``runner="local"`` (with Ray each task has one).
    Runs with steps whose controller's solve failed are counted (`solver_failures`,
    `solver_failed_fraction`) and, per ``on_failure``, warned of or raised after the run."""
    check_on_failure(on_failure)
    if runner not in RUNNERS:
        raise InvalidInputError(f"runner: expected one of {RUNNERS}, got {runner!r}")
    n_steps, chunk_size = as_count("n_steps", n_steps, minimum=1), as_count("chunk_size", chunk_size, minimum=1)
    seed = as_seed("seed", seed)
    starts = _starts(x0, n_starts, x0_low, x0_high, system, seed)
    options = dict(
        process_noise_var=process_noise_var, measurement_noise_var=measurement_noise_var, u_max=u_max,
        settle_tol=settle_tol,
    )  # fmt: skip
    seeds = np.random.SeedSequence(seed).spawn((len(starts) + chunk_size - 1) // chunk_size)
    jobs = [
        {"x0": starts[i : i + chunk_size], "n_steps": n_steps, "seed": int(s.generate_state(1)[0]),
         "threads": threads, "options": options}
        for i, s in zip(range(0, len(starts), chunk_size), seeds)
    ]  # fmt: skip
    shared = (model, controller, system)
    # Bad options fail here, in this process, before any chunk runs elsewhere.
    _chunk({**jobs[0], "x0": starts[:1], "n_steps": 1, "threads": 1}, *shared)
    parts = [_chunk(job, *shared) for job in jobs] if runner == "local" else _run_on_ray(jobs, shared, address)
    cost, settle, diverged, failures = (np.concatenate([p[i] for p in parts]) for i in range(4))
    report_solver_failures(failures, on_failure)
    finite, settled = np.isfinite(cost), np.isfinite(settle)
    # Diverged runs first, then by cost, highest first.
    order = np.lexsort((-cost, diverged < 0))[: as_count("n_worst", n_worst, minimum=0)]
    worst = [
        {"x0": starts[i].tolist(), "cost": float(cost[i]), "settling_time": float(settle[i]),
         "diverged_step": int(diverged[i])}
        for i in order
    ]  # fmt: skip
    return MonteCarloResult(
        n_trajectories=len(starts),
        seconds=n_steps * model.dt,
        settled_fraction=float(settled.mean()),
        diverged_fraction=float((diverged >= 0).mean()),
        settling_time_quantiles=_quantiles(settle[settled]),
        cost_quantiles=_quantiles(cost[finite]),
        worst=worst,
        chunks=len(jobs),
        runner=runner,
        x0=starts,
        cost=cost,
        settling_time=settle,
        solver_failures=failures,
        solver_failed_fraction=float((failures > 0).mean()),
    )
