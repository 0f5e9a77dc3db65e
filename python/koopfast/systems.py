"""Controlled systems: the built-in ones (implemented in Rust), your own plant in Python
(`PythonSystem`), each system's data protocol and names, and the records files keep of them."""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ._core import CartPole, DcMotor, Duffing, InvalidInputError, Pendulum, VanDerPol

if TYPE_CHECKING:
    from ._types import System

SYSTEMS = {cls().name: cls for cls in (Pendulum, VanDerPol, Duffing, CartPole, DcMotor)}

# State and input names of the built-in systems (files, evaluation reports, the CLI).
NAMES = {
    "pendulum": (["theta", "theta_dot"], ["torque"]),
    "van_der_pol": (["x", "x_dot"], ["force"]),
    "duffing": (["x", "x_dot"], ["force"]),
    "cart_pole": (["p", "p_dot", "theta", "theta_dot"], ["force"]),
    "dc_motor": (["current", "speed"], ["control"]),
}

# Data protocols: where `generate_dataset` draws starts and inputs, and for how long. The pendulum's
# is the paper's. The cart-pole's covers the upright (θ = 0), where its controller has to work:
# starts within 0.3 rad of it and half-second trajectories, which random inputs of ±10 N (about
# the 20 N a stabilising controller may use) keep mostly within reach of that region. A
# "separatrix" ({"state": s, "bound": b}) tells `koopfast.evaluate` to report apart the
# trajectories that leave |x_s| <= b: the pendulum's going over the top. "control" holds the
# defaults of `koopfast control` (state weight Q, input bound, starts): the pendulum's are the
# paper's six starts and the LQR tuned to settle them within 4 s under |u| <= 5; a system without
# them gets Q = I, no bound and six starts in the inner half of its start box.
PROTOCOLS: dict[str, dict[str, Any]] = {
    "pendulum": {
        "control": {
            "Q": [40.0, 4.0],
            "u_max": 5.0,
            "starts": [[1.4021, -1.013], [1.0, 0.0], [-1.5, 1.0], [0.5, 1.5], [2.0, 2.0], [-2.0, -0.5]],
        },
        "x0_low": -2.0,
        "x0_high": 2.0,
        "u_low": -1.0,
        "u_high": 1.0,
        "n_steps": 200,
        "dt": 0.01,
        "separatrix": {"state": 0, "bound": math.pi},
    },
    "van_der_pol": {"x0_low": -2.0, "x0_high": 2.0, "u_low": -1.0, "u_high": 1.0, "n_steps": 200, "dt": 0.01},
    "duffing": {"x0_low": -2.0, "x0_high": 2.0, "u_low": -1.0, "u_high": 1.0, "n_steps": 200, "dt": 0.01},
    "cart_pole": {
        "x0_low": [-0.5, -0.5, -0.3, -0.5],
        "x0_high": [0.5, 0.5, 0.3, 0.5],
        "u_low": -10.0,
        "u_high": 10.0,
        "n_steps": 50,
        "dt": 0.01,
    },
    # Korda & Mezić's motor data: starts and inputs uniform in the scaled box, 10 s trajectories.
    "dc_motor": {"x0_low": -1.0, "x0_high": 1.0, "u_low": -1.0, "u_high": 1.0, "n_steps": 1000, "dt": 0.01},
}
GENERIC_PROTOCOL = {"x0_low": -1.0, "x0_high": 1.0, "u_low": -1.0, "u_high": 1.0, "n_steps": 200, "dt": 0.01}


class PythonSystem:
    """Your own plant: ẋ = rhs(x, u), integrated with the same classical RK4 and zero-order hold as
    the built-in systems (or advanced by your own discrete `step`).

    Parameters
    ----------
    rhs : callable(x (batch, n_states), u (batch, n_inputs)) -> ẋ (batch, n_states)
        Vectorised over the batch; float64 arrays in and out. Not needed when `step` is given.
    n_states, n_inputs : int
    name : str, recorded in dataset and model files (a custom system is recorded by name and `metadata`)
    step : callable(x, u, dt) -> x_next, optional
        A discrete map used instead of RK4 on `rhs` (a simulator, a sampled model).
    state_names, input_names : list of str, optional
    metadata : dict, optional
        Free JSON-serialisable parameters, stored with the name (and compared when a model is run
        on this plant).
    protocol : dict, optional
        Defaults for `generate_dataset` (keys of `koopfast.systems.PROTOCOLS` entries).

    Exceptions raised inside `rhs` or `step` reach the caller unchanged.
    """

    def __init__(
        self,
        rhs=None,
        n_states: int = 1,
        n_inputs: int = 1,
        *,
        name: str = "custom",
        step=None,
        state_names=None,
        input_names=None,
        metadata: dict | None = None,
        protocol: dict | None = None,
    ):
        if rhs is None and step is None:
            raise InvalidInputError(
                "rhs: a PythonSystem needs a right-hand side rhs(x, u) or a discrete step(x, u, dt)"
            )
        for what, f in (("rhs", rhs), ("step", step)):
            if f is not None and not callable(f):
                raise InvalidInputError(f"{what}: expected a callable, got {type(f).__name__}")
        for what, v in (("n_states", n_states), ("n_inputs", n_inputs)):
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise InvalidInputError(f"{what}: expected an integer >= 1, got {v!r}")
        if not isinstance(name, str) or not name or name in SYSTEMS:
            raise InvalidInputError(
                f"name: expected a non-empty name other than the built-in {sorted(SYSTEMS)}, got {name!r}"
            )
        self.rhs, self.step_fn = rhs, step
        self.n_states, self.n_inputs, self.name = int(n_states), int(n_inputs), name
        self.metadata = dict(metadata or {})
        self.state_names = list(state_names) if state_names is not None else [f"x{i}" for i in range(self.n_states)]
        self.input_names = list(input_names) if input_names is not None else [f"u{i}" for i in range(self.n_inputs)]
        self.protocol: dict = {**GENERIC_PROTOCOL, **(protocol or {})}

    def parameters(self) -> dict:
        return dict(self.metadata)

    def __repr__(self) -> str:
        return f"PythonSystem(name={self.name!r}, n_states={self.n_states}, n_inputs={self.n_inputs})"

    def _call(self, what: str, f, *args) -> np.ndarray:
        out = np.asarray(f(*args), dtype=np.float64)
        if out.shape != args[0].shape:
            raise InvalidInputError(
                f"{what}: {self.name}'s {what} returned shape {out.shape}, expected {args[0].shape}"
            )
        return out

    def advance(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """One step of length dt from states x (batch, n) under inputs u (batch, m) held over it."""
        if self.step_fn is not None:
            return self._call("step", self.step_fn, x, u, dt)
        f = lambda state: self._call("rhs", self.rhs, state, u)  # noqa: E731
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


@dataclass(frozen=True)
class RecordedSystem:
    """A custom system as a file records it: its name, sizes and metadata, without dynamics (to
    simulate it again, pass its `PythonSystem`)."""

    name: str
    n_states: int
    n_inputs: int
    metadata: dict = field(default_factory=dict)

    def parameters(self) -> dict:
        return dict(self.metadata)


def is_builtin(system: System) -> bool:
    return isinstance(system, tuple(SYSTEMS.values()))


def protocol(system: System) -> dict:
    """The data protocol (`generate_dataset` defaults) of a system."""
    if isinstance(system, PythonSystem):
        return dict(system.protocol)
    return dict(PROTOCOLS.get(system.name, GENERIC_PROTOCOL))


def default_names(system: System, n_states: int, n_inputs: int) -> tuple[list[str], list[str]]:
    """State and input names of `system` (x0, x1, … and u0, … when it has none)."""
    if system is not None and system.name in NAMES:
        return NAMES[system.name]
    if isinstance(system, PythonSystem):
        return system.state_names, system.input_names
    return [f"x{i}" for i in range(n_states)], [f"u{i}" for i in range(n_inputs)]


def make_system(name, parameters: dict | None = None):
    """Build a system from its name and parameter dict, or from its file record
    (`system_to_dict`): a built-in system, or a `RecordedSystem` for a custom one.

    Parameters
    ----------
    name : str or dict
        A built-in system's name (``"pendulum"``, ``"cartpole"``, …) or a file's record.
    parameters : dict, optional
        The system's parameters by name (default its own).

    Returns
    -------
    System

    Raises
    ------
    InvalidInputError
        For an unknown name or parameter.
    """
    if isinstance(name, dict):
        record = name
        if record.get("custom"):
            return RecordedSystem(
                str(record["name"]), int(record["n_states"]), int(record["n_inputs"]), dict(record.get("metadata", {}))
            )
        name, parameters = record.get("name"), record.get("parameters")
    if name not in SYSTEMS:
        raise InvalidInputError(f"system: unknown system {name!r}; expected one of {sorted(SYSTEMS)}")
    cls = SYSTEMS[name]
    parameters = dict(parameters or {})
    known = cls().parameters()
    unknown = sorted(set(parameters) - set(known))
    if unknown:
        raise InvalidInputError(f"{name}: unknown parameter(s) {unknown}; expected some of {list(known)}")
    return cls(**{k: float(v) for k, v in parameters.items()})


def system_to_dict(system: System) -> dict | None:
    """The JSON record of a system: {"name", "parameters"} for a built-in one, {"name", "custom":
    true, "n_states", "n_inputs", "metadata"} for your own, None for none."""
    if system is None:
        return None
    if is_builtin(system):
        return {"name": system.name, "parameters": dict(system.parameters())}
    return {
        "name": system.name,
        "custom": True,
        "n_states": system.n_states,
        "n_inputs": system.n_inputs,
        "metadata": system.parameters(),
    }


def same_system(recorded: dict | None, system: System) -> str | None:
    """Why `system` is not the plant a model was trained on (its record), or None if it is (or
    the model records none)."""
    if recorded is None:
        return None
    got = system_to_dict(system) or {}
    if got.get("name") != recorded.get("name"):
        return f"the model was trained on {recorded.get('name')!r}, not {got.get('name')!r}"
    want_params = recorded.get("metadata" if recorded.get("custom") else "parameters", {})
    have_params = got.get("metadata" if got.get("custom") else "parameters", {})
    if want_params != have_params:
        return f"the model was trained on {recorded.get('name')} with {want_params}, not {have_params}"
    return None
