"""Training-state files (`Trainer.save` / `Trainer.resume`) and best-so-far model files."""

from __future__ import annotations

import copy
import dataclasses
import io
import json
import pickle
import zipfile

import torch

from .._io import atomic_write
from ..errors import CheckpointError
from .config import TrainConfig
from .networks import KoopmanNet, to_koopman_model

STATE_FORMAT, STATE_VERSION = "koopfast.train_state", 1
# Fields of `TrainConfig` that say how a run is executed or reported, not what it optimises: a
# resumed run may change these. Every other field must match the checkpoint's.
RUNTIME_FIELDS = frozenset({"time_budget_s", "device", "threads", "progress", "checkpoint"})
RESUME_KEYS = tuple(f.name for f in dataclasses.fields(TrainConfig) if f.name not in RUNTIME_FIELDS)


def write_model_file(model: KoopmanNet, fit, dt: float, path: str, info: dict) -> None:
    """`model` (float64, with K, B of `fit`) as a model file at `path`, written atomically."""
    snapshot = copy.deepcopy(model).to(torch.float64)
    with torch.no_grad():
        snapshot.K.copy_(fit.K)
        snapshot.B.copy_(fit.B)
    to_koopman_model(snapshot, dt, info).save(path)


def write_state(path: str, state: dict) -> None:
    """A trainer's state, written atomically (torch format, tensors and plain values only, so it
    loads with ``weights_only=True``)."""
    buf = io.BytesIO()
    torch.save({"format": STATE_FORMAT, "format_version": STATE_VERSION, **state}, buf)
    atomic_write(path, lambda f: f.write(buf.getvalue()))


def read_state(path: str, model_config: dict, config: dict, device) -> dict:
    """The state at `path`; `CheckpointError` if it is missing, corrupt, or was written for another
    model or other settings."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: training-state file not found") from None
    except (RuntimeError, pickle.UnpicklingError, zipfile.BadZipFile, EOFError, ValueError, OSError) as exc:
        raise CheckpointError(
            f"{path}: unreadable or corrupt training state ({type(exc).__name__}: {str(exc)[:200]})"
        ) from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise CheckpointError(f"{path}: not a koopfast training-state file")
    if state.get("format_version") != STATE_VERSION:
        raise CheckpointError(
            f"{path}: training-state version {state.get('format_version')!r}, this koopfast reads {STATE_VERSION}"
        )
    saved_cfg, saved_model = json.loads(state["config"]), json.loads(state["model_config"])
    if saved_model != model_config:
        raise CheckpointError(f"{path}: saved for model {saved_model}, not {model_config}")
    changed = [k for k in RESUME_KEYS if saved_cfg.get(k) != config[k]]
    if changed:
        differences = ", ".join(f"{k} ({saved_cfg.get(k)!r} -> {config[k]!r})" for k in changed)
        raise CheckpointError(f"{path}: training settings differ from the checkpoint's: {differences}")
    return state
