"""Plants measured through outputs: delay-embedded states, and the closed loop on them.

Where only outputs y = C x of a plant are measured, a model is learned on the delay-embedded state

    ζ_k = [y_k; u_{k−1}; y_{k−1}; …; u_{k−d}; y_{k−d}]

(the order of Korda & Mezić 2018), which `delay_dataset` builds from measured trajectories; any
koopfast model and controller then work on ζ. A cost or a bound on the output is one on ζ's first
q entries: e.g. ``design_mpc(model, Q=[1, 0, 0], x_min=[-0.4, -inf, -inf], x_max=[0.4, inf, inf])``
for one output and one delay. `delay_session` steps such a controller from measured outputs in
your own loop: it keeps the past outputs and inputs of every trajectory and gives the controller
ζ_k at every step. `delay_closed_loop` runs that session on a plant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._arguments import as_count, as_float_array
from ._core import InvalidInputError
from ._types import ArrayLike, System
from .data import Dataset
from .feedback import Controller, check_on_failure, report_solver_failures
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

    Parameters
    ----------
    y : list of arrays or array
        (T_i + 1, n_outputs) per trajectory, or one array (n_trajectories, T + 1, n_outputs).
    u : list of arrays or array
        The inputs likewise, with T_i rows (u_i[k] held over [t_k, t_k+1)).
    dt : float
        The sample time.
    delays : int
        d >= 0, the past outputs and inputs in ζ. Each trajectory loses its first d steps (ζ needs
        d past samples).
    output_names, input_names : list of str, optional
        Names of the outputs and inputs (ζ's names are made from them).

    Returns
    -------
    Dataset
        Trajectories of ζ under the inputs.

    Raises
    ------
    InvalidInputError
        Mismatched shapes, or a trajectory with no step left after the delays.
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


class DelaySession:
    """A controller designed on a delay-embedded model (states ζ) stepped by your own loop from
    the measured outputs y alone: built by `delay_session`.

    ``session(y)`` takes the outputs y_k (n_outputs,), or (batch, n_outputs), and gives u_k. It
    keeps each trajectory's past outputs and inputs and forms ζ_k from them; for the first
    `delays` calls, while ζ's past fills, it gives `u_past` (as `delay_closed_loop` does before
    the controller acts). The controller's own memory (an MPC's last input, warm start, reference
    time) is kept by the `ControllerSession` inside, `session.controller_session`.

    Parameters
    ----------
    model : KoopmanModel
        The model on ζ the controller was designed for.
    controller : Controller
        The controller.
    n_outputs : int
        Outputs measured per step.
    delays : int
        The delays of ζ (the model's).
    u_past : array_like, optional
        The input while ζ's past fills (default 0).
    batch : int
        Trajectories stepped together.
    threads : int, optional
        Rust threads for a batch.
    on_failure : {"warn", "raise", "ignore"}
        As `Controller.session`'s.

    Attributes
    ----------
    embedded : ndarray or None
        The ζ the controller saw at the last call (None while the past fills).

    Raises
    ------
    InvalidInputError
        A model whose state is not ζ of these sizes.
    """

    def __init__(
        self,
        model: KoopmanModel,
        controller: Controller,
        n_outputs: int,
        *,
        delays: int = 1,
        u_past: ArrayLike | None = None,
        batch: int = 1,
        threads: int | None = None,
        on_failure: str = "warn",
    ) -> None:
        self.delays = as_count("delays", delays, minimum=0)
        self.n_outputs = as_count("n_outputs", n_outputs, minimum=1)
        m = model.n_inputs
        size = embedded_size(self.n_outputs, m, self.delays)
        if model.n_states != size:
            raise InvalidInputError(
                f"model: a model on ζ of {self.n_outputs} outputs, {m} inputs and {self.delays} delays has "
                f"{size} states, this one {model.n_states}"
            )
        self.u_past = np.zeros(m) if u_past is None else np.broadcast_to(as_float_array("u_past", u_past), (m,))
        self.controller_session = controller.session(batch, threads=threads, on_failure=on_failure)
        self.batch = self.controller_session.batch
        self.reset()

    def reset(self) -> None:
        """Back to an empty past: the next `delays` calls give `u_past` again."""
        self.controller_session.reset()
        self._outputs: list[np.ndarray] = []  # newest first
        self._inputs: list[np.ndarray] = []
        self.embedded: np.ndarray | None = None

    def peek(self, y: ArrayLike) -> np.ndarray | None:
        """The ζ a call with outputs `y` would give the controller, without stepping (None while
        the past fills)."""
        outputs = [self._rows(y)] + self._outputs[: self.delays]
        if len(outputs) <= self.delays:
            return None
        parts = [outputs[0]]
        for lag in range(1, self.delays + 1):
            parts += [self._inputs[lag - 1], outputs[lag]]
        return np.ascontiguousarray(np.concatenate(parts, axis=1))

    def __call__(self, y: ArrayLike) -> np.ndarray:
        """The input(s) u_k at the measured outputs y_k; advances one step."""
        one = np.ndim(y) == 1
        zeta = self.peek(y)
        self._outputs = [self._rows(y)] + self._outputs[: self.delays]
        u = np.tile(self.u_past, (self.batch, 1)) if zeta is None else self.controller_session(zeta)
        self.embedded = zeta
        self._inputs = [u] + self._inputs[: max(self.delays - 1, 0)]
        return u[0] if one else u

    def applied(self, u: ArrayLike) -> None:
        """Tell the session the input actually applied at the last call (see
        `ControllerSession.applied`): ζ's past and the controller's memory take it."""
        rows = np.broadcast_to(np.atleast_2d(as_float_array("u", u)), (self.batch, len(self.u_past))).copy()
        if self._inputs:
            self._inputs[0] = rows
        if self.embedded is not None:
            self.controller_session.applied(rows)

    def _rows(self, y: ArrayLike) -> np.ndarray:
        rows = np.atleast_2d(as_float_array("y", y))
        if rows.shape != (self.batch, self.n_outputs) or not np.all(np.isfinite(rows)):
            raise InvalidInputError(
                f"y: expected finite outputs ({self.batch}, {self.n_outputs}) (or ({self.n_outputs},) for one "
                f"trajectory), got shape {np.shape(y)}"
            )
        return rows


def delay_session(
    model: KoopmanModel,
    controller: Controller,
    n_outputs: int,
    *,
    delays: int = 1,
    u_past: ArrayLike | None = None,
    batch: int = 1,
    threads: int | None = None,
    on_failure: str = "warn",
) -> DelaySession:
    """`controller` (designed for `model`, a model on ζ) stepped by your own loop from measured
    outputs: see `DelaySession`.

    Parameters
    ----------
    model : KoopmanModel
        A model on the delay-embedded state ζ (`delay_dataset`).
    controller : Controller
        A controller designed for `model`.
    n_outputs : int
        The measured outputs q.
    delays : int
        d, as in `delay_dataset`.
    u_past : array_like, optional
        The input given while ζ's past fills (default 0).
    batch : int
        Trajectories stepped together.
    threads, on_failure
        As `Controller.session`.

    Returns
    -------
    DelaySession
    """
    return DelaySession(
        model, controller, n_outputs, delays=delays, u_past=u_past, batch=batch, threads=threads, on_failure=on_failure
    )


@dataclass
class DelayLoopResult:
    """A closed loop on measured outputs: the plant's states (batch, n_steps + 1, n), its outputs
    (batch, n_steps + 1, q), the embedded states the controller saw (batch, n_steps + 1, size),
    the inputs (batch, n_steps, m) and per trajectory the steps whose controller's solve failed;
    step 0 is the first the controller acts at (the start advanced by `delays` steps of the past
    input).

    Parameters
    ----------
    states, outputs, embedded, inputs : ndarray
        As above.
    dt : float
        The step.
    solver_failures : ndarray of int
        (batch,) failed solves per trajectory.
    """

    states: np.ndarray
    outputs: np.ndarray
    embedded: np.ndarray
    inputs: np.ndarray
    dt: float
    solver_failures: np.ndarray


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
    on_failure: str = "warn",
) -> DelayLoopResult:
    """Run `controller` (designed for `model`, a model on ζ) on `system` from its states `x0`
    (batch, n) for `n_steps` steps, measuring y = `output` · x (output: (q, n)).

    As in Korda & Mezić's examples, each start first runs `delays` steps of the input `u_past`
    (default 0) to fill ζ's past. The controller is a `DelaySession`, so it keeps each
    trajectory's memory (warm starts, the last input, a reference trajectory's time) across the
    steps as in your own loop; the plant is stepped with `koopfast.simulate` (RK4 for a built-in
    system or a `PythonSystem`'s own step).

    Parameters
    ----------
    model : KoopmanModel
        The model on ζ.
    controller : Controller
        Designed for `model`.
    system : System
        The plant.
    x0 : array_like
        The plant's start states (batch, n).
    n_steps : int
        Steps the controller acts.
    output : array_like
        The output map C (q, n): y = C x.
    delays : int
        ζ's delays (the model's).
    u_past : array_like, optional
        The input before the controller acts (default 0).
    threads : int, optional
        Rust threads.
    on_failure : {"warn", "raise", "ignore"}
        As in `koopfast.closed_loop`.

    Returns
    -------
    DelayLoopResult

    Raises
    ------
    InvalidInputError
        Sizes that do not fit (the output map, the starts, the model's inputs).
    SolverError
        Under ``on_failure="raise"``.
    """
    check_on_failure(on_failure)
    n_steps = as_count("n_steps", n_steps, minimum=1)
    C = np.atleast_2d(as_float_array("output", output))
    x = np.atleast_2d(as_float_array("x0", x0)).copy()
    n, m = system.n_states, system.n_inputs
    q = C.shape[0]
    if C.shape != (q, n) or x.shape[1:] != (n,):
        raise InvalidInputError(f"output, x0: expected (n_outputs, {n}) and (batch, {n}), got {C.shape} and {x.shape}")
    if model.n_inputs != m:
        raise InvalidInputError(f"model: has {model.n_inputs} inputs, the system {m}")
    session = DelaySession(
        model, controller, q, delays=delays, u_past=u_past, batch=len(x), threads=threads, on_failure="ignore"
    )
    step = lambda x, u: simulate(system, x, u[:, None], model.dt, on_diverge="ignore")[:, 1]  # noqa: E731
    for _ in range(session.delays):
        x = step(x, session(x @ C.T))
    states, embedded, inputs = [x], [], []
    for _ in range(n_steps):
        u = session(x @ C.T)
        assert session.embedded is not None  # ζ's past is full after the warm-up
        embedded.append(session.embedded)
        x = step(x, u)
        states.append(x)
        inputs.append(u)
    last = session.peek(x @ C.T)
    assert last is not None
    embedded.append(last)
    failures = session.controller_session.failed_steps
    report_solver_failures(failures, on_failure)
    S = np.stack(states, axis=1)
    return DelayLoopResult(S, S @ C.T, np.stack(embedded, axis=1), np.stack(inputs, axis=1), model.dt, failures)
