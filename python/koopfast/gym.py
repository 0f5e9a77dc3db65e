"""Gymnasium environments as koopfast plants (the optional extra ``koopfast[gym]``).

- `plant(env)`: a `GymPlant`, a `PythonSystem` whose step sets a private copy of the environment
  to the given physical state, advances it by one environment step under the given input, and reads
  the state back. MuJoCo environments: the state is [qpos; qvel] (and the actuator activations,
  where the model has any), set with `set_state` after a reset of the simulator's data, so a step
  depends on (x, u) alone. Classic-control environments with a continuous action: their ``state``
  array (Pendulum-v1: [θ, θ̇] with θ = 0 upright). The environment's identity (id, version,
  parameters, package versions) and its input bounds go into the plant's metadata, so model files
  record them.
- `collect(env, n_trajectories, policy=None)`: episodes of the environment, from its own resets, up
  to termination, truncation or `max_steps`, as a ragged `Dataset` of the physical states and the
  inputs applied. Inputs: uniform on the action box, or a policy (e.g. a stabilising feedback) plus
  Gaussian noise.

``import koopfast`` does not import gymnasium; this module does.
"""

from __future__ import annotations

import copy
import json
import numbers
from collections.abc import Callable
from typing import Any

import numpy as np

from ._core import InvalidInputError
from .data import Dataset
from .systems import PythonSystem

# The names of classic-control states, by environment name (without the version).
CLASSIC_STATE_NAMES = {
    "Pendulum": ["theta", "theta_dot"],
    "MountainCarContinuous": ["position", "velocity"],
}


__all__ = ["GymPlant", "collect", "plant", "reset_states"]


def _gymnasium():
    try:
        import gymnasium
    except ImportError:
        raise ImportError("koopfast.gym needs gymnasium: pip install 'koopfast[gym]'") from None
    return gymnasium


def _make(env) -> Any:
    """An environment from an id or an environment (used as given)."""
    if isinstance(env, str):
        try:
            return _gymnasium().make(env)
        except Exception as exc:  # gymnasium raises its own errors for unknown ids and missing packages
            raise InvalidInputError(f"env: cannot make {env!r} ({type(exc).__name__}: {exc})") from None
    if not hasattr(env, "unwrapped") or not hasattr(env, "action_space"):
        raise InvalidInputError(f"env: expected a gymnasium environment or its id, got {type(env).__name__}")
    return env


def _identity(env) -> tuple[str, dict]:
    """(name, metadata) of an environment: its id, version and parameters."""
    gymnasium = _gymnasium()
    spec = env.spec
    name = spec.id if spec is not None else type(env.unwrapped).__name__
    meta: dict = {"env_id": name, "gymnasium": gymnasium.__version__}
    if spec is not None:
        meta["version"] = spec.version
        meta["kwargs"] = json.loads(json.dumps(spec.kwargs, default=repr))
    if _is_mujoco(env.unwrapped):
        import mujoco

        meta["mujoco"] = mujoco.__version__
    return name, meta


def _is_mujoco(raw) -> bool:
    return all(hasattr(raw, a) for a in ("model", "data", "set_state", "do_simulation", "frame_skip"))


def _box(env) -> tuple[np.ndarray, np.ndarray]:
    space = env.action_space
    if type(space).__name__ != "Box" or len(space.shape) != 1:
        raise InvalidInputError(
            f"env: {_identity(env)[0]} has a {type(space).__name__} action space; a koopfast plant takes "
            "continuous inputs (a one-dimensional Box)"
        )
    return np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)


class _State:
    """Reads and sets the physical state of one (unwrapped) environment."""

    def __init__(self, env):
        raw = env.unwrapped
        self.raw, self.mujoco = raw, _is_mujoco(raw)
        if self.mujoco:
            model = raw.model
            self.nq, self.nv, self.na = model.nq, model.nv, model.na
            self.n = self.nq + self.nv + self.na
            return
        if getattr(raw, "state", None) is None:
            env.reset(seed=0)  # classic control creates its state at the first reset
        if isinstance(getattr(raw, "state", None), np.ndarray | tuple | list):
            self.n = int(np.size(raw.state))
        else:
            raise InvalidInputError(
                f"env: the state of {_identity(env)[0]} cannot be set: it is neither a MuJoCo environment "
                "(set_state, qpos, qvel) nor a classic-control one with a `state` array"
            )

    def names(self, env) -> list[str]:
        if not self.mujoco:
            base = _identity(env)[0].split("-v")[0]
            return CLASSIC_STATE_NAMES.get(base, [f"x{i}" for i in range(self.n)])
        import mujoco

        model = self.raw.model
        qpos, qvel = [f"qpos{i}" for i in range(self.nq)], [f"qvel{i}" for i in range(self.nv)]
        for j in range(model.njnt):
            joint = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
            if not joint:
                continue
            p0, v0 = model.jnt_qposadr[j], model.jnt_dofadr[j]
            p1 = model.jnt_qposadr[j + 1] if j + 1 < model.njnt else self.nq
            v1 = model.jnt_dofadr[j + 1] if j + 1 < model.njnt else self.nv
            for i in range(p0, p1):
                qpos[i] = joint if p1 - p0 == 1 else f"{joint}_{i - p0}"
            for i in range(v0, v1):
                qvel[i] = f"{joint}_dot" if v1 - v0 == 1 else f"{joint}_dot_{i - v0}"
        return qpos + qvel + [f"act{i}" for i in range(self.na)]

    def read(self) -> np.ndarray:
        raw = self.raw
        if self.mujoco:
            return np.concatenate([raw.data.qpos, raw.data.qvel, raw.data.act]).astype(np.float64)
        return np.asarray(raw.state, dtype=np.float64).ravel().copy()

    def set(self, x: np.ndarray) -> None:
        raw = self.raw
        if self.mujoco:
            import mujoco

            # A fresh data record: no warm start or time carried over, so a step is a function of x, u.
            mujoco.mj_resetData(raw.model, raw.data)
            if self.na:
                raw.data.act[:] = x[self.nq + self.nv :]
            raw.set_state(x[: self.nq], x[self.nq : self.nq + self.nv])
        else:
            raw.state = np.asarray(x, dtype=np.asarray(raw.state).dtype).reshape(np.shape(raw.state))

    def advance(self, u: np.ndarray) -> None:
        raw = self.raw
        if self.mujoco:
            raw.do_simulation(u, raw.frame_skip)
        else:
            raw.step(u.astype(np.asarray(raw.action_space.low).dtype))


class GymPlant(PythonSystem):
    """A gymnasium environment as a plant (made by `plant`).

    Parameters
    ----------
    env : gymnasium.Env or str
        The environment or its id.

    Attributes
    ----------
    u_low, u_high : ndarray
        The action box, which the environment itself applies (it clips or clamps inputs outside it).
    env : gymnasium.Env
        The private copy it steps.
    env_dt : float
        The environment's step.

    Raises
    ------
    InvalidInputError
        Naming `env`, where the actions are not a continuous box or the state cannot be set.
    """

    def __init__(self, env):
        env = _make(env)
        self.u_low, self.u_high = _box(env)
        self.env_dt = float(env.unwrapped.dt)
        self.env = copy.deepcopy(env) if env.spec is None else _gymnasium().make(env.spec)
        self.env.reset(seed=0)
        self._state = _State(self.env)
        name, meta = _identity(env)
        meta.update({"dt": self.env_dt, "u_low": self.u_low.tolist(), "u_high": self.u_high.tolist()})
        super().__init__(
            n_states=self._state.n,
            n_inputs=len(self.u_low),
            name=name,
            step=self._step,
            state_names=self._state.names(self.env),
            input_names=_input_names(self.env, len(self.u_low)),
            metadata=meta,
        )

    def _step(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        if not np.isclose(dt, self.env_dt, rtol=1e-9, atol=0.0):
            raise InvalidInputError(f"dt: {self.name} advances by its own step of {self.env_dt:g} s, got {dt:g}")
        out = np.empty_like(x)
        for i in range(len(x)):
            self._state.set(x[i])
            self._state.advance(u[i])
            out[i] = self._state.read()
        return out

    @property
    def u_max(self) -> np.ndarray:
        """The largest input magnitude the action box allows in both directions, per input (for `design_lqr`)."""
        return np.minimum(-self.u_low, self.u_high)


def _input_names(env, m: int) -> list[str]:
    raw = env.unwrapped
    if _is_mujoco(raw):
        import mujoco

        names = [mujoco.mj_id2name(raw.model, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(raw.model.nu)]
        if len(names) == m and all(names):
            return names
    return ["torque"] if m == 1 and _identity(env)[0].startswith("Pendulum") else [f"u{i}" for i in range(m)]


def plant(env) -> GymPlant:
    """A gymnasium environment (or its id, e.g. ``"InvertedPendulum-v5"``) as a koopfast plant:
    `simulate`, `closed_loop` (with any controller) and `koopfast.plant_linearisation` run on it as
    on any `PythonSystem`. It steps its own copy of the environment (made again from its spec), so `env`
    itself is left alone.

    Parameters
    ----------
    env : gymnasium.Env or str
        The environment or its id.

    Returns
    -------
    GymPlant

    Raises
    ------
    InvalidInputError
        Naming `env`, where the actions are not a continuous box or the state cannot be set.
    """
    return GymPlant(env)


def reset_states(env, n: int, seed: int = 0, reset_options: dict | None = None) -> np.ndarray:
    """`n` physical states (n, n_states) as the environment's own reset draws them
    (``env.reset(seed=seed + i, options=reset_options)``): starts from the box an episode of
    `collect` starts in.

    Parameters
    ----------
    env : gymnasium.Env or str
        The environment or its id.
    n : int
        States drawn.
    seed : int
        The first reset's seed.
    reset_options : dict, optional
        Passed to ``env.reset``.

    Returns
    -------
    ndarray
        (n, n_states).

    Raises
    ------
    InvalidInputError
        For n < 1.
    """
    env = _make(env)
    state = _State(env)
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1:
        raise InvalidInputError(f"n: expected an integer >= 1, got {n!r}")
    out = []
    for i in range(int(n)):
        env.reset(seed=seed + i, options=reset_options)
        out.append(state.read())
    return np.array(out)


def collect(
    env,
    n_trajectories: int,
    policy: Callable[[np.ndarray], Any] | None = None,
    *,
    noise: float | None = None,
    max_steps: int | None = None,
    seed: int = 0,
    reset_options: dict | None = None,
) -> Dataset:
    """`n_trajectories` episodes of `env` (an environment or its id) as a ragged `Dataset`.

    Each episode starts from ``env.reset(seed=seed + i, options=reset_options)`` (the
    environment's own start distribution; Pendulum-v1, for one, takes ``{"x_init": θ_max,
    "y_init": θ̇_max}``) and runs ``env.step`` until it terminates, is truncated or has `max_steps`
    steps; the dataset holds the physical state (as `plant` reads it) and the input applied, with
    the plant's names and identity. The input at every step is ``policy(x)`` (a koopfast
    controller, say; without one, the centre of the action box) plus noise uniform in ±`noise` ×
    the box's half-width, clipped to the box. `noise` defaults to 1 without a policy (inputs uniform
    on the whole box) and 0.1 with one.

    Parameters
    ----------
    env : gymnasium.Env or str
        The environment or its id.
    n_trajectories : int
        Episodes.
    policy : callable, optional
        x ↦ u.
    noise : float, optional
        Input noise as a fraction of the box's half-width.
    max_steps : int, optional
        The longest episode.
    seed : int
        The first episode's reset seed.
    reset_options : dict, optional
        Passed to ``env.reset``.

    Returns
    -------
    Dataset

    Raises
    ------
    InvalidInputError
        Counts that are not positive integers, an environment that cannot be a plant.
    """
    env = _make(env)
    low, high = _box(env)
    state = _State(env)
    if isinstance(n_trajectories, bool) or not isinstance(n_trajectories, numbers.Integral) or n_trajectories < 1:
        raise InvalidInputError(f"n_trajectories: expected an integer >= 1, got {n_trajectories!r}")
    if max_steps is not None and (
        isinstance(max_steps, bool) or not isinstance(max_steps, numbers.Integral) or max_steps < 1
    ):
        raise InvalidInputError(f"max_steps: expected None or an integer >= 1, got {max_steps!r}")
    if policy is not None and not callable(policy):
        raise InvalidInputError(f"policy: expected None or a callable x -> u, got {type(policy).__name__}")
    if noise is None:
        noise = 1.0 if policy is None else 0.1
    if isinstance(noise, bool) or not (isinstance(noise, numbers.Real) and np.isfinite(noise) and noise >= 0):
        raise InvalidInputError(f"noise: expected None or a finite number >= 0, got {noise!r}")
    limit = max_steps if max_steps is not None else 100_000
    rng = np.random.default_rng(seed)
    centre, half = (high + low) / 2, (high - low) / 2
    xs, us = [], []
    for i in range(int(n_trajectories)):
        env.reset(seed=seed + i, options=reset_options)
        x, u = [state.read()], []
        for _ in range(limit):
            action = centre if policy is None else np.asarray(policy(x[-1]), dtype=np.float64).reshape(len(low))
            action = np.clip(action + noise * half * rng.uniform(-1.0, 1.0, len(low)), low, high)
            _, _, terminated, truncated, _ = env.step(action.astype(env.action_space.dtype))
            u.append(action)
            x.append(state.read())
            if terminated or truncated:
                break
        xs.append(np.array(x))
        us.append(np.array(u))
    system = GymPlant(env)
    return Dataset.from_trajectories(
        xs, us, system.env_dt, state_names=system.state_names, input_names=system.input_names, system=system
    )
