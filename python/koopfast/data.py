"""Datasets of controlled trajectories: generated ones (the paper's protocol and each built-in
system's own), your own measured ones (`Dataset.from_trajectories`, lists of different lengths
welcome), seeded splits, and files.

Trajectories are stored end to end, without padding or truncation: ``x_flat`` holds every state of
trajectory 0, then of trajectory 1, …; ``u_flat`` every input likewise; ``lengths`` the number of
steps of each. When all have the same length, ``x`` and ``u`` are the batch-major 3-D views
``(n_trajectories, n_steps + 1, n_states)`` and ``(n_trajectories, n_steps, n_inputs)``.

The file format is in `koopfast.dataset_file` (and docs/data.md); `generate_dataset` is in
`koopfast.generate`.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from ._arguments import as_positive, as_seed
from ._core import InvalidInputError
from ._types import ArrayLike, PathLike, System
from .dataset_file import read_dataset, write_dataset
from .systems import default_names, is_builtin


def _trajectory_list(name: str, value, extra: int) -> list[np.ndarray]:
    """`value` (a 3-D array or a sequence of 2-D arrays) as a list of 2-D float64 arrays."""
    if isinstance(value, np.ndarray) and value.ndim == 3:
        items = list(value)
    elif isinstance(value, (list, tuple)):
        items = list(value)
    else:
        shape = getattr(value, "shape", None)
        raise InvalidInputError(
            f"{name}: expected a 3-D array (trajectories, steps{extra}, size) or a list of 2-D arrays, got "
            f"{type(value).__name__}{f' of shape {shape}' if shape is not None else ''}"
        )
    out = []
    for i, item in enumerate(items):
        try:
            arr = np.asarray(item, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"{name}[{i}]: could not convert to a float64 array ({exc})") from None
        if arr.ndim == 1:
            arr = arr[:, None]
        if arr.ndim != 2:
            raise InvalidInputError(f"{name}[{i}]: expected a 2-D array (steps{extra}, size), got shape {arr.shape}")
        out.append(arr)
    return out


def _check_finite(name: str, arr: np.ndarray, i: int) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        step, col = np.argwhere(bad)[0]
        raise InvalidInputError(
            f"{name}: trajectory {i} has a non-finite value ({arr[step, col]}) at step {step}, entry {col}"
        )


class Dataset:
    """Trajectories of one system with their inputs (and, if generated, the recipe that made them).

    Parameters
    ----------
    x : array (n_trajectories, n_steps + 1, n_states), or a list of (n_steps_i + 1, n_states) arrays
    u : array (n_trajectories, n_steps, n_inputs), or a list of (n_steps_i, n_inputs) arrays
    dt : float, > 0
    system : the plant: a built-in system, a `PythonSystem`, or None (measured data)
    config : dict, the arguments of `generate_dataset` (empty for your own data)
    indices : trajectory numbers within the full set (default 0, 1, …)
    state_names, input_names : names of the states and inputs (default from the system, else x0, x1, … / u0, …)

    Raises `InvalidInputError` naming the argument (and, for NaN or inf, the trajectory and step)
    for anything inconsistent: ``len(x_i) != len(u_i) + 1``, different state or input sizes,
    a size that does not match `system`, dt <= 0, or a non-finite value.
    """

    def __init__(self, x, u, dt, system=None, config=None, indices=None, *, state_names=None, input_names=None):
        self.dt = as_positive("dt", dt)
        self.system = system
        self.config = dict(config or {})
        if (
            isinstance(x, np.ndarray)
            and isinstance(u, np.ndarray)
            and x.ndim == 3
            and u.ndim == 3
            and x.dtype.kind in "biuf"
        ):
            if x.shape[0] != u.shape[0] or x.shape[1] != u.shape[1] + 1:
                raise InvalidInputError(
                    "x/u: expected x (n_trajectories, n_steps + 1, "
                    "n_states) and u (n_trajectories, n_steps, n_inputs), "
                    f"got {x.shape} and {u.shape}"
                )
            xs = np.ascontiguousarray(x, dtype=np.float64)
            us = np.ascontiguousarray(u, dtype=np.float64)
            for name, arr in (("x", xs), ("u", us)):
                if not np.all(np.isfinite(arr)):
                    i = int(np.flatnonzero(~np.isfinite(arr).all(axis=(1, 2)))[0])
                    _check_finite(name, arr[i], i)
            self.x_flat = xs.reshape(-1, xs.shape[2])
            self.u_flat = us.reshape(-1, us.shape[2])
            self.lengths = np.full(xs.shape[0], us.shape[1], dtype=np.int64)
        else:
            xl, ul = _trajectory_list("x", x, " + 1"), _trajectory_list("u", u, "")
            if len(xl) != len(ul):
                raise InvalidInputError(f"x/u: {len(xl)} state trajectories but {len(ul)} input trajectories")
            for i, (xi, ui) in enumerate(zip(xl, ul)):
                if len(xi) != len(ui) + 1:
                    raise InvalidInputError(
                        f"x[{i}]/u[{i}]: a trajectory of {len(ui)} inputs needs {len(ui) + 1} states, got {len(xi)}"
                    )
                if xi.shape[1] != xl[0].shape[1] or ui.shape[1] != ul[0].shape[1]:
                    raise InvalidInputError(
                        f"x[{i}]/u[{i}]: {xi.shape[1]} states and {ui.shape[1]} inputs, trajectory 0 has "
                        f"{xl[0].shape[1]} and {ul[0].shape[1]}"
                    )
                _check_finite("x", xi, i)
                _check_finite("u", ui, i)
            n = xl[0].shape[1] if xl else (system.n_states if system is not None else 1)
            m = ul[0].shape[1] if ul else (system.n_inputs if system is not None else 1)
            self.x_flat = np.concatenate(xl) if xl else np.zeros((0, n))
            self.u_flat = np.concatenate(ul) if ul else np.zeros((0, m))
            self.lengths = np.array([len(ui) for ui in ul], dtype=np.int64)
        if system is not None and (self.n_states != system.n_states or self.n_inputs != system.n_inputs):
            raise InvalidInputError(
                f"system: {system.name} has {system.n_states} states and {system.n_inputs} inputs, the data "
                f"{self.n_states} and {self.n_inputs}"
            )
        self.indices = (
            np.arange(len(self.lengths), dtype=np.int64) if indices is None else np.asarray(indices, dtype=np.int64)
        )
        if self.indices.shape != self.lengths.shape:
            raise InvalidInputError(
                f"indices: expected {len(self.lengths)} trajectory numbers, got shape {self.indices.shape}"
            )
        self._x_start = np.concatenate([[0], np.cumsum(self.lengths + 1)]).astype(np.int64)
        self._u_start = np.concatenate([[0], np.cumsum(self.lengths)]).astype(np.int64)
        defaults = default_names(system, self.n_states, self.n_inputs)
        self.state_names = self._names("state_names", state_names, defaults[0], self.n_states)
        self.input_names = self._names("input_names", input_names, defaults[1], self.n_inputs)

    @staticmethod
    def _names(what: str, names, default: list[str], size: int) -> list[str]:
        if names is None:
            return list(default)
        names = [str(v) for v in names]
        if len(names) != size or len(set(names)) != size:
            raise InvalidInputError(f"{what}: expected {size} distinct names, got {names}")
        return names

    @classmethod
    def from_trajectories(
        cls,
        x: ArrayLike,
        u: ArrayLike,
        dt: float,
        *,
        state_names: list[str] | None = None,
        input_names: list[str] | None = None,
        system: System | None = None,
    ) -> Dataset:
        """Your own trajectories as a dataset.

        x : list of arrays (n_steps_i + 1, n_states), one per trajectory, of any lengths, or one
            array (n_trajectories, n_steps + 1, n_states); u likewise with n_steps_i rows, where
            u_i[k] is the input held over [t_k, t_k+1). Stored as given: no padding, no truncation.
        dt : the sampling interval. system : the plant if known (a built-in system or a
            `PythonSystem`); it is recorded in files and in models trained on the data.
        """
        return cls(x, u, dt, system, {}, None, state_names=state_names, input_names=input_names)

    # --- shape ---------------------------------------------------------------------------------
    @property
    def n_trajectories(self) -> int:
        return len(self.lengths)

    @property
    def n_states(self) -> int:
        return self.x_flat.shape[1]

    @property
    def n_inputs(self) -> int:
        return self.u_flat.shape[1]

    @property
    def equal_lengths(self) -> bool:
        return len(self.lengths) == 0 or bool(np.all(self.lengths == self.lengths[0]))

    @property
    def n_steps(self) -> int:
        """Steps of the longest trajectory (of every one, when all have the same length)."""
        return int(self.lengths.max()) if len(self.lengths) else 0

    def __len__(self) -> int:
        return self.n_trajectories

    @property
    def x(self) -> np.ndarray:
        """States (n_trajectories, n_steps + 1, n_states), a view; only when all lengths are equal."""
        self._require_equal_lengths("x")
        return self.x_flat.reshape(self.n_trajectories, self.n_steps + 1, self.n_states)

    @property
    def u(self) -> np.ndarray:
        """Inputs (n_trajectories, n_steps, n_inputs), a view; only when all lengths are equal."""
        self._require_equal_lengths("u")
        return self.u_flat.reshape(self.n_trajectories, self.n_steps, self.n_inputs)

    def _require_equal_lengths(self, what: str) -> None:
        if not self.equal_lengths:
            raise InvalidInputError(
                f"{what}: the trajectories have different lengths ({self.lengths.min()}–{self.lengths.max()} steps); "
                "use trajectory(i), x_flat/u_flat or pairs()"
            )

    def trajectory(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(states (n_steps_i + 1, n_states), inputs (n_steps_i, n_inputs)) of trajectory i (views)."""
        return self.x_flat[self._x_start[i] : self._x_start[i + 1]], self.u_flat[
            self._u_start[i] : self._u_start[i + 1]
        ]

    def spread_windows(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """`count` trajectories spread evenly through the set (all of them where it holds no more) as
        states (b, T + 1, n) and inputs (b, T, m), each cut to the shortest of them (whole
        trajectories when all have the same length): validation windows. Spread, not the first
        `count`, so that data joined from several runs in order (random forcing, then closed-loop
        episodes) is scored on every run."""
        n = len(self)
        spread = np.linspace(0, n - 1, max(count, 1)).round().astype(np.int64)
        part = self.subset(np.arange(n) if count >= n else np.unique(spread))
        steps = int(part.lengths.min())
        xs = np.stack([part.trajectory(i)[0][: steps + 1] for i in range(len(part))])
        us = np.stack([part.trajectory(i)[1][:steps] for i in range(len(part))])
        return xs, us

    def window_starts(self, i: int | np.ndarray):
        """Offsets into ``x_flat`` and ``u_flat`` where trajectory (or trajectories) i begin."""
        return self._x_start[i], self._u_start[i]

    def pair_indices(self) -> tuple[np.ndarray, np.ndarray]:
        """Indices (into ``x_flat``, into ``u_flat``) of every one-step pair: x_flat[s] and
        u_flat[k] lead to x_flat[s + 1]."""
        k = np.arange(len(self.u_flat), dtype=np.int64)
        traj = np.repeat(np.arange(self.n_trajectories, dtype=np.int64), self.lengths)
        return k + traj, k

    def pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every one-step pair: (x_k (N, n_states), u_k (N, n_inputs), x_{k+1} (N, n_states))."""
        s, k = self.pair_indices()
        return self.x_flat[s], self.u_flat[k], self.x_flat[s + 1]

    def subset(self, indices: ArrayLike) -> Dataset:
        """The trajectories at positions `indices` (into this dataset)."""
        idx = np.asarray(indices, dtype=np.int64)
        x: np.ndarray | list[np.ndarray]
        u: np.ndarray | list[np.ndarray]
        if self.equal_lengths and len(self.lengths):
            x, u = self.x[idx], self.u[idx]
        else:
            x, u = [self.trajectory(i)[0] for i in idx], [self.trajectory(i)[1] for i in idx]
        return Dataset(
            x,
            u,
            self.dt,
            self.system,
            self.config,
            self.indices[idx],
            state_names=self.state_names,
            input_names=self.input_names,
        )

    def split(self, train: float = 0.8, validation: float = 0.1, test: float = 0.1, seed: int = 0) -> DatasetSplit:
        """Split by trajectory into train/validation/test with a seeded shuffle.

        Counts are ``round(n·train)``, ``round(n·validation)`` and the rest.
        """
        fractions = {"train": train, "validation": validation, "test": test}
        for name, f in fractions.items():
            if not (isinstance(f, (int, float)) and 0.0 <= f <= 1.0):
                raise InvalidInputError(f"{name}: expected a fraction in [0, 1], got {f!r}")
        if abs(train + validation + test - 1.0) > 1e-9:
            raise InvalidInputError(f"train + validation + test must be 1, got {train + validation + test}")
        n = self.n_trajectories
        order = np.random.default_rng(as_seed("seed", seed)).permutation(n)
        n_train, n_val = round(n * train), round(n * validation)
        n_val = min(n_val, n - n_train)
        parts = np.split(order, [n_train, n_train + n_val])
        return DatasetSplit(*(self.subset(np.sort(p)) for p in parts))

    def regenerate(self) -> Dataset:
        """Rebuild these trajectories from `config` (bit-identical on the same software)."""
        if not self.config or not is_builtin(self.system):
            raise InvalidInputError(
                "regenerate: only a dataset made by generate_dataset for a built-in system can be regenerated"
            )
        # An import circle on purpose: the generator makes Datasets, and a Dataset regenerates
        # itself through it; imported here, the two modules load in either order.
        from .generate import generate_dataset

        return generate_dataset(self.system, **self.config).subset(self.indices)

    def summary(self) -> str:
        """A few lines describing the dataset."""
        c = self.config
        steps = f"{self.n_steps} steps" if self.equal_lengths else f"{self.lengths.min()}–{self.lengths.max()} steps"
        name = repr(self.system) if self.system is not None else "measured data"
        lines = [
            f"{name}: {self.n_trajectories} trajectories x {steps}, dt = {self.dt}",
            f"  x {self.x_flat.shape}, u {self.u_flat.shape} (end to end), "
            f"float64, {(self.x_flat.nbytes + self.u_flat.nbytes) / 1e6:.1f} MB",
        ]
        if c:
            lines.append(
                f"  inputs {c.get('input_kind')} in [{c.get('u_low')}, {c.get('u_high')}], "
                f"process noise var {c.get('process_noise_var')}, "
                f"measurement noise var {c.get('measurement_noise_var')}"
            )
        for s, state in enumerate(self.state_names):
            xs = self.x_flat[:, s]
            lines.append(f"  {state}: min {xs.min():+.3f}  max {xs.max():+.3f}  std {xs.std():.3f}")
        return "\n".join(lines)

    def save(self, path: PathLike) -> Path:
        """Write the dataset to `path` (.npz, format in docs/data.md), atomically."""
        return write_dataset(self, path)

    @classmethod
    def load(cls, path: PathLike) -> Dataset:
        """Read a file written by `save` (format version 1 or 2); raises `FileFormatError` for anything else."""
        return read_dataset(path, cls)


class DatasetSplit(NamedTuple):
    """Train/validation/test parts of a dataset (`Dataset.split`).

    Parameters
    ----------
    train, validation, test : Dataset
        The parts, by trajectory.
    """

    train: Dataset
    validation: Dataset
    test: Dataset


def load_dataset(path: PathLike) -> Dataset:
    """Read a dataset file written by `Dataset.save`.

    Parameters
    ----------
    path : path
        The .npz file.

    Returns
    -------
    Dataset

    Raises
    ------
    FileNotFoundError, FileFormatError
        For a missing, or a truncated, corrupt or foreign file.
    """
    return Dataset.load(path)
