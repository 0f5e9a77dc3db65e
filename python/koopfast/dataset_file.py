"""The dataset file.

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
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

import numpy as np

from ._core import InvalidInputError, __version__
from ._io import atomic_write
from ._types import PathLike
from .errors import FileFormatError
from .systems import make_system, system_to_dict

if TYPE_CHECKING:
    from .data import Dataset

DatasetT = TypeVar("DatasetT")

FORMAT = "koopfast.dataset"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)


def write_dataset(dataset: Dataset, path: PathLike) -> Path:
    """Write `dataset` to `path`, atomically."""
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "koopfast_version": __version__,
        "system": system_to_dict(dataset.system),
        "dt": dataset.dt,
        "state_names": dataset.state_names,
        "input_names": dataset.input_names,
        "config": dataset.config,
    }
    arrays = {
        "x": dataset.x_flat,
        "u": dataset.u_flat,
        "lengths": dataset.lengths,
        "indices": dataset.indices,
        "meta": np.array(json.dumps(meta)),
    }
    return atomic_write(path, lambda f: np.savez(f, **arrays))


def read_dataset(path: PathLike, make: Callable[..., DatasetT]) -> DatasetT:
    """The dataset in a file `write_dataset` wrote, made by `make` (the `Dataset` class, whose
    arguments it takes: this module is the format alone, below `koopfast.data`);
    `FileFormatError` for anything else."""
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
            raise InvalidInputError(f"dtypes {x.dtype}, {u.dtype}, {indices.dtype}; expected float64, float64, int64")
        if version == 1:
            return make(x, u, float(meta["dt"]), system, meta["config"], indices)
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
        return make(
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
