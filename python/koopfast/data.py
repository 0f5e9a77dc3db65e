"""Datasets of controlled trajectories: the paper's protocol, seeded splits, and files.

File format (``.npz``, an uncompressed NumPy zip archive, read with ``allow_pickle=False``):

=========  ==========================================  =========================================
member     dtype / shape                               meaning
=========  ==========================================  =========================================
x          float64 (n_trajectories, n_steps + 1, n_states)  states, x[:, 0] = x0
u          float64 (n_trajectories, n_steps, n_inputs)      inputs, u[:, k] held over step k
indices    int64 (n_trajectories,)                      trajectory numbers in the generated set
meta       0-d unicode string                            JSON: format, format_version, system
                                                         {name, parameters}, dt, config
=========  ==========================================  =========================================

``config`` holds every argument of :func:`generate_dataset`, so ``Dataset.regenerate()`` rebuilds
the same arrays bit for bit.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from . import __version__
from ._core import InvalidInputError, Pendulum
from ._io import atomic_write
from ._validate import as_count, as_positive, as_seed
from .simulate import simulate
from .systems import make_system, system_to_dict

FORMAT = "koopfast.dataset"
FORMAT_VERSION = 1
INPUT_KINDS = ("uniform", "bang")


class FileFormatError(InvalidInputError):
    """A file is missing members, truncated, corrupt, or of another format or version."""


@dataclass(frozen=True, eq=False)
class Dataset:
    """Trajectories of one system with their inputs and the recipe that made them.

    Attributes
    ----------
    x : ndarray, shape (n_trajectories, n_steps + 1, n_states)
    u : ndarray, shape (n_trajectories, n_steps, n_inputs)
    dt : float
    system : the plant (e.g. `Pendulum`)
    config : dict, the arguments of `generate_dataset` that produced the full set
    indices : ndarray of int64, which trajectories of the full set these are
    """

    x: np.ndarray
    u: np.ndarray
    dt: float
    system: object
    config: dict
    indices: np.ndarray

    @property
    def n_trajectories(self) -> int:
        return self.x.shape[0]

    @property
    def n_steps(self) -> int:
        return self.u.shape[1]

    def __len__(self) -> int:
        return self.n_trajectories

    def subset(self, indices) -> "Dataset":
        """The trajectories at positions `indices` (into this dataset)."""
        idx = np.asarray(indices, dtype=np.int64)
        return Dataset(self.x[idx], self.u[idx], self.dt, self.system, self.config, self.indices[idx])

    def split(self, train: float = 0.8, validation: float = 0.1, test: float = 0.1, seed: int = 0) -> "DatasetSplit":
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

    def regenerate(self) -> "Dataset":
        """Rebuild these trajectories from `config` (bit-identical on the same software)."""
        return generate_dataset(self.system, **self.config).subset(self.indices)

    def summary(self) -> str:
        """A few lines describing the dataset."""
        c = self.config
        lines = [
            f"{self.system!r}: {self.n_trajectories} trajectories x {self.n_steps} steps, dt = {self.dt}",
            f"  x {self.x.shape}, u {self.u.shape}, float64, {(self.x.nbytes + self.u.nbytes) / 1e6:.1f} MB",
            f"  inputs {c.get('input_kind')} in [{c.get('u_low')}, {c.get('u_high')}], "
            f"process noise var {c.get('process_noise_var')}, measurement noise var {c.get('measurement_noise_var')}",
        ]
        for s in range(self.x.shape[2]):
            xs = self.x[:, :, s]
            lines.append(f"  state {s}: min {xs.min():+.3f}  max {xs.max():+.3f}  std {xs.std():.3f}")
        return "\n".join(lines)

    def save(self, path) -> Path:
        """Write the dataset to `path` (.npz, format in the module docstring), atomically."""
        meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "koopfast_version": __version__,
            "system": system_to_dict(self.system),
            "dt": self.dt,
            "config": self.config,
        }
        arrays = {"x": self.x, "u": self.u, "indices": self.indices, "meta": np.array(json.dumps(meta))}
        return atomic_write(path, lambda f: np.savez(f, **arrays))

    @classmethod
    def load(cls, path) -> "Dataset":
        """Read a file written by `save`; raises `FileFormatError` for anything else."""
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
        except FileFormatError:
            raise
        except Exception as exc:  # noqa: BLE001
            # A damaged archive surfaces as many exception types (zipfile, zlib, numpy's header parser,
            # NotImplementedError for a mangled zip version, MemoryError for a mangled size): all mean corrupt.
            raise FileFormatError(f"{path}: unreadable or corrupt dataset file ({exc})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise FileFormatError(f"{path}: not a koopfast dataset (format {meta.get('format') if isinstance(meta, dict) else None!r})")
        if meta.get("format_version") != FORMAT_VERSION:
            raise FileFormatError(f"{path}: dataset format version {meta.get('format_version')!r}, this koopfast reads {FORMAT_VERSION}")
        system = make_system(meta["system"]["name"], meta["system"]["parameters"])
        ok = (
            x.dtype == np.float64 and u.dtype == np.float64 and indices.dtype == np.int64
            and x.ndim == 3 and u.ndim == 3 and indices.ndim == 1
            and x.shape[0] == u.shape[0] == indices.shape[0] and x.shape[1] == u.shape[1] + 1
            and x.shape[2] == system.n_states and u.shape[2] == system.n_inputs
        )
        if not ok:
            raise FileFormatError(f"{path}: inconsistent arrays x {x.shape} {x.dtype}, u {u.shape} {u.dtype}, indices {indices.shape} {indices.dtype}")
        return cls(x, u, float(meta["dt"]), system, meta["config"], indices)


class DatasetSplit(NamedTuple):
    """Train/validation/test parts of a dataset."""

    train: Dataset
    validation: Dataset
    test: Dataset


def generate_dataset(
    system=None,
    *,
    n_trajectories: int = 8000,
    n_steps: int = 200,
    dt: float = 0.01,
    x0_low=-2.0,
    x0_high=2.0,
    x0_noise_var: float = 1e-3,
    input_kind: str = "uniform",
    u_low: float = -1.0,
    u_high: float = 1.0,
    process_noise_var=1e-3,
    measurement_noise_var=0.0,
    seed: int = 0,
    threads: int | None = None,
) -> Dataset:
    """Generate trajectories with random starts and random inputs; defaults are the paper's protocol.

    The defaults reproduce the authors' generator: the pendulum (g = 9.81, L = 5), 8000 starts
    x0 ~ U(-2, 2)^2 plus N(0, 1e-3) noise, 200 RK4 steps of dt = 0.01, u ~ U(-1, 1) redrawn every
    step (``input_kind="bang"`` draws ±1 instead, as the paper's text says), and process noise of
    variance 1e-3 added after every step.

    Parameters
    ----------
    system : a koopfast system, default ``Pendulum()``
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
    n_trajectories = as_count("n_trajectories", n_trajectories)
    n_steps = as_count("n_steps", n_steps)
    dt = as_positive("dt", dt)
    seed = as_seed("seed", seed)
    if input_kind not in INPUT_KINDS:
        raise InvalidInputError(f"input_kind: expected one of {INPUT_KINDS}, got {input_kind!r}")
    bounds = np.broadcast_arrays(*(np.asarray(b, dtype=np.float64) for b in (x0_low, x0_high, u_low, u_high)))
    if not all(np.all(np.isfinite(b)) for b in bounds) or np.any(bounds[0] > bounds[1]) or np.any(bounds[2] > bounds[3]):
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
        u = np.where(rng.random(shape) < 0.5, float(u_low), float(u_high))
    x = simulate(
        system, x0, u, dt,
        process_noise_var=process_noise_var,
        measurement_noise_var=measurement_noise_var,
        seed=seed,
        threads=threads,
        on_diverge="raise",
    )
    as_list = lambda v: v.tolist() if isinstance(v, np.ndarray) else v  # noqa: E731
    config = {
        "n_trajectories": n_trajectories, "n_steps": n_steps, "dt": dt,
        "x0_low": as_list(x0_low), "x0_high": as_list(x0_high), "x0_noise_var": float(x0_noise_var),
        "input_kind": input_kind, "u_low": float(u_low), "u_high": float(u_high),
        "process_noise_var": as_list(process_noise_var), "measurement_noise_var": as_list(measurement_noise_var),
        "seed": seed,
    }
    return Dataset(x, u, dt, system, config, np.arange(n_trajectories, dtype=np.int64))


def load_dataset(path) -> Dataset:
    """Read a dataset file; see `Dataset.load`."""
    return Dataset.load(path)
