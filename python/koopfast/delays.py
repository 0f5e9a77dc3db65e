"""Plants measured through outputs: delay-embedded states, and the closed loop on them.

Where only outputs y = C x of a plant are measured, a model is learned on the delay-embedded state

    ζ_k = [y_k; u_{k−1}; y_{k−1}; …; u_{k−d}; y_{k−d}]

(the order of Korda & Mezić 2018), which `delay_dataset` builds from measured trajectories; any
koopfast model and controller then work on ζ. A cost or a bound on the output is one on ζ's first
q entries: e.g. ``design_mpc(model, Q=[1, 0, 0], x_min=[-0.4, -inf, -inf], x_max=[0.4, inf, inf])``
for one output and one delay. `delay_closed_loop` runs such a controller on the plant itself:
it measures y, keeps the past outputs and inputs of every trajectory, and gives the controller
ζ_k at every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._core import InvalidInputError
from ._types import ArrayLike, System
from ._validate import as_count, as_float_array, as_threads
from .data import Dataset
from .feedback import Controller
from .koopman_model import KoopmanModel
from .simulate import simulate


def embedded_size(n_outputs: int, n_inputs: int, delays: int) -> int:
    """The size of ζ: (d + 1) q + d m."""
    return (delays + 1) * n_outputs + delays * n_inputs


def embed(y: np.ndarray, u: np.ndarray, delays: int) -> tuple[np.ndarray, np.ndarray]:
    """One trajectory's ζ_d … ζ_T `(T − d + 1, size)` from outputs `y` `(T + 1, q)` and inputs `u`
    `(T, m)`, with the inputs u_d … u_{T−1} that act on them."""
    parts = [y[delays:]]
    for lag in range(1, delays + 1):
        parts += [u[delays - lag : len(u) - lag + 1], y[delays - lag : len(y) - lag]]
    return np.concatenate(parts, axis=1), u[delays:]


def embedded_names(output_names: list[str], input_names: list[str], delays: int) -> list[str]:
    """ζ's entries' names: y, then u[k-1], y[k-1], … ."""
    names = list(output_names)
    for lag in range(1, delays + 1):
        names += [f"{v}[k-{lag}]" for v in input_names] + [f"{v}[k-{lag}]" for v in output_names]
    return names


def delay_dataset(
    y: ArrayLike,
    u: ArrayLike,
    dt: float,
    delays: int = 1,
    *,
    output_names: list[str] | None = None,
    input_names: list[str] | None = None,
) -> Dataset:
    """Measured outputs as a dataset of delay-embedded states ζ (see the module docstring).

    y : list of arrays (T_i + 1, n_outputs), one per trajectory, or one array (n_trajectories,
        T + 1, n_outputs); u likewise with T_i rows (u_i[k] held over [t_k, t_k+1)).
    delays : d >= 0, the past outputs and inputs in ζ. Each trajectory loses its first d steps (ζ
        needs d past samples); one with no step left is refused.
    """
    delays = as_count("delays", delays, minimum=0)

    def trajectories(name: str, value) -> list[np.ndarray]:
        single = isinstance(value, np.ndarray) and value.ndim == 2
        return [as_float_array(name, t) for t in ([value] if single else list(value))]

    ys, us = trajectories("y", y), trajectories("u", u)
    if len(ys) != len(us) or not ys:
        raise InvalidInputError(f"y, u: expected the same number of trajectories (>= 1), got {len(ys)} and {len(us)}")
    zetas, inputs = [], []
    for i, (yi, ui) in enumerate(zip(ys, us)):
        if yi.ndim != 2 or ui.ndim != 2 or len(yi) != len(ui) + 1:
            raise InvalidInputError(
                f"y, u: trajectory {i} must be (T + 1, n_outputs) and (T, n_inputs), got {yi.shape} and {ui.shape}"
            )
        if len(ui) <= delays:
            raise InvalidInputError(f"y: trajectory {i} has {len(ui)} steps, too few for {delays} delays")
        z, v = embed(yi, ui, delays)
        zetas.append(z)
        inputs.append(v)
    q, m = ys[0].shape[1], us[0].shape[1]
    outputs = output_names or [f"y{j}" for j in range(q)]
    names = embedded_names(outputs, input_names or [f"u{j}" for j in range(m)], delays)
    return Dataset.from_trajectories(zetas, inputs, dt, state_names=names, input_names=input_names)


@dataclass
class DelayLoopResult:
    """A closed loop on measured outputs: the plant's states (batch, n_steps + 1, n), its outputs
    (batch, n_steps + 1, q), the embedded states the controller saw (batch, n_steps + 1, size) and
    the inputs (batch, n_steps, m); step 0 is the first the controller acts at (the start
    advanced by `delays` steps of the past input)."""

    states: np.ndarray
    outputs: np.ndarray
    embedded: np.ndarray
    inputs: np.ndarray
    dt: float


def delay_closed_loop(
    model: KoopmanModel,
    controller: Controller,
    system: System,
    x0: ArrayLike,
    n_steps: int,
    output: ArrayLike,
    *,
    delays: int = 1,
    u_past: ArrayLike | None = None,
    threads: int | None = None,
) -> DelayLoopResult:
    """Run `controller` (designed for `model`, a model on ζ) on `system` from its states `x0`
    (batch, n) for `n_steps` steps, measuring y = `output` · x (output: (q, n)).

    As in Korda & Mezić's examples, each start first runs `delays` steps of the input `u_past`
    (default 0) to fill ζ's past. The controller keeps each trajectory's memory (warm starts, the
    last input, a reference trajectory's time) across the steps; the plant is stepped with
    `koopfast.simulate` (RK4 for a built-in system or a `PythonSystem`'s own step).
    """
    delays = as_count("delays", delays, minimum=0)
    n_steps = as_count("n_steps", n_steps, minimum=1)
    C = np.atleast_2d(as_float_array("output", output))
    x = np.atleast_2d(as_float_array("x0", x0)).copy()
    n, m = system.n_states, system.n_inputs
    q = C.shape[0]
    if C.shape != (q, n) or x.shape[1:] != (n,):
        raise InvalidInputError(f"output, x0: expected (n_outputs, {n}) and (batch, {n}), got {C.shape} and {x.shape}")
    size = embedded_size(q, m, delays)
    if (model.n_states, model.n_inputs) != (size, m):
        raise InvalidInputError(
            f"model: a model on ζ of {q} outputs, {m} inputs and {delays} delays has {size} states and {m} inputs, "
            f"this one {model.n_states} and {model.n_inputs}"
        )
    past = np.zeros(m) if u_past is None else np.broadcast_to(as_float_array("u_past", u_past), (m,))
    batch, dt = len(x), model.dt
    step = lambda x, u: simulate(system, x, u[:, None], dt, on_diverge="ignore")[:, 1]  # noqa: E731
    ys, us = [x @ C.T], []
    for _ in range(delays):
        x = step(x, np.tile(past, (batch, 1)))
        ys.append(x @ C.T)
        us.append(np.tile(past, (batch, 1)))
    history_y, history_u = ys[::-1], us[::-1]  # newest first

    def zeta() -> np.ndarray:
        parts = [history_y[0]]
        for lag in range(1, delays + 1):
            parts += [history_u[lag - 1], history_y[lag]]
        return np.ascontiguousarray(np.concatenate(parts, axis=1))

    native = model.native()
    law = controller.native_law(model, controller.targets(model))
    run = native.law_run(law, batch)
    threads = as_threads(threads)
    states, embedded, inputs = [x], [zeta()], []
    everyone = list(range(batch))
    for k in range(n_steps):
        u = np.asarray(native.law_run_inputs(law, run, embedded[-1], everyone, k, threads))
        x = step(x, u)
        history_y = [x @ C.T] + history_y[:delays]
        history_u = [u] + history_u[: max(delays - 1, 0)]
        states.append(x)
        embedded.append(zeta())
        inputs.append(u)
    S = np.stack(states, axis=1)
    return DelayLoopResult(S, S @ C.T, np.stack(embedded, axis=1), np.stack(inputs, axis=1), dt)
