"""Datasets of controlled trajectories: generated ones (the paper's protocol and each built-in
system's own), your own measured ones (`Dataset.from_trajectories`, lists of different lengths
welcome), seeded splits, and files.

Trajectories are stored end to end, without padding or truncation: ``x_flat`` holds every state of
trajectory 0, then of trajectory 1, …; ``u_flat`` every input likewise; ``lengths`` the number of
steps of each. When all have the same length, ``x`` and ``u`` are the batch-major 3-D views
``(n_trajectories, n_steps + 1, n_states)`` and ``(n_trajectories, n_steps, n_inputs)``.

File format (``.npz``, an uncompressed NumPy zip archive, read with ``allow_pickle=False``),
version 2 (version 1 files, with 3-D ``x`` and ``u`` and no ``lengths``, are read too):

=========  ==========================================  =========================================
member     dtype / shape                               meaning
=========  ==========================================  =========================================
x          float64 (total states, n_states)             every trajectory's states, end to end
u          float64 (total steps, n_inputs)              every trajectory's inputs, end to end
lengths    int64 (n_trajectories,)                      steps of each trajectory
indices    int64 (n_trajectories,)                      trajectory numbers in the full set
meta       0-d unicode string                            JSON: format, format_version, system,
                                                         dt, state_names, input_names, config
=========  ==========================================  =========================================

``system`` is a built-in system's ``{name, parameters}``, a custom one's ``{name, custom: true,
metadata}`` or null. For a generated dataset, ``config`` holds every argument of
:func:`generate_dataset`, so ``Dataset.regenerate()`` rebuilds the same arrays bit for bit.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from . import __version__
from ._core import InvalidInputError, Pendulum
from ._io import atomic_write
from ._validate import as_count, as_positive, as_seed
from .errors import FileFormatError
from .simulate import simulate
from .systems import default_names, is_builtin, make_system, protocol, system_to_dict

FORMAT = "koopfast.dataset"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
INPUT_KINDS = ("uniform", "bang")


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
    def from_trajectories(cls, x, u, dt, *, state_names=None, input_names=None, system=None) -> Dataset:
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

    def subset(self, indices) -> Dataset:
        """The trajectories at positions `indices` (into this dataset)."""
        idx = np.asarray(indices, dtype=np.int64)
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

    def save(self, path) -> Path:
        """Write the dataset to `path` (.npz, format in the module docstring), atomically."""
        meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "koopfast_version": __version__,
            "system": system_to_dict(self.system),
            "dt": self.dt,
            "state_names": self.state_names,
            "input_names": self.input_names,
            "config": self.config,
        }
        arrays = {
            "x": self.x_flat,
            "u": self.u_flat,
            "lengths": self.lengths,
            "indices": self.indices,
            "meta": np.array(json.dumps(meta)),
        }
        return atomic_write(path, lambda f: np.savez(f, **arrays))

    @classmethod
    def load(cls, path) -> Dataset:
        """Read a file written by `save` (format version 1 or 2); raises `FileFormatError` for anything else."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"dataset file not found: {path}")
        try:
            with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
                missing = {"x", "u", "indices", "meta"} - set(z.files)
                if missing:
                    raise FileFormatError(f"{path}: not a koopfast dataset (missing {sorted(missing)})")
                meta = json.loads(str(z["meta"][()]))
                x, u, indices = z["x"], z["u"], z["indices"]
                lengths = z["lengths"] if "lengths" in z.files else None
        except FileFormatError:
            raise
        except Exception as exc:  # noqa: BLE001
            # A damaged archive surfaces as many exception types (zipfile, zlib, numpy's header parser,
            # NotImplementedError for a mangled zip version, MemoryError for a mangled size): all mean corrupt.
            raise FileFormatError(f"{path}: unreadable or corrupt dataset file ({exc})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise FileFormatError(
                f"{path}: not a koopfast dataset (format {meta.get('format') if isinstance(meta, dict) else None!r})"
            )
        version = meta.get("format_version")
        if version not in READABLE_VERSIONS:
            raise FileFormatError(
                f"{path}: dataset format version {version!r}, this koopfast reads {list(READABLE_VERSIONS)}"
            )
        try:
            system = None if meta.get("system") is None else make_system(meta["system"])
            if x.dtype != np.float64 or u.dtype != np.float64 or indices.dtype != np.int64:
                raise InvalidInputError(
                    f"dtypes {x.dtype}, {u.dtype}, {indices.dtype}; expected float64, float64, int64"
                )
            if version == 1:
                return cls(x, u, float(meta["dt"]), system, meta["config"], indices)
            if (
                lengths is None
                or lengths.dtype != np.int64
                or lengths.ndim != 1
                or np.any(lengths < 0)
                or x.ndim != 2
                or u.ndim != 2
                or len(u) != lengths.sum()
                or len(x) != lengths.sum() + len(lengths)
            ):
                raise InvalidInputError(f"x {x.shape}, u {u.shape} and lengths do not describe whole trajectories")
            cuts_x, cuts_u = np.cumsum(lengths + 1)[:-1], np.cumsum(lengths)[:-1]
            return cls(
                np.split(x, cuts_x),
                np.split(u, cuts_u),
                float(meta["dt"]),
                system,
                meta.get("config", {}),
                indices,
                state_names=meta.get("state_names"),
                input_names=meta.get("input_names"),
            )
        except (InvalidInputError, KeyError, TypeError, ValueError) as exc:
            raise FileFormatError(f"{path}: inconsistent dataset file ({exc})") from None


class DatasetSplit(NamedTuple):
    """Train/validation/test parts of a dataset."""

    train: Dataset
    validation: Dataset
    test: Dataset


def generate_dataset(
    system=None,
    *,
    n_trajectories: int = 8000,
    n_steps: int | None = None,
    dt: float | None = None,
    x0_low=None,
    x0_high=None,
    x0_noise_var: float = 1e-3,
    input_kind: str = "uniform",
    u_low=None,
    u_high=None,
    process_noise_var=1e-3,
    measurement_noise_var=0.0,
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
        u = rng.uniform(u_low, u_high, size=shape)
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


def load_dataset(path) -> Dataset:
    """Read a dataset file; see `Dataset.load`."""
    return Dataset.load(path)
