"""Checks of a training run's model, data and settings, before anything trains: each a clear
`InvalidInputError` (a `ValueError`) naming the setting."""

from __future__ import annotations

import math
import numbers

import torch

from .._core import InvalidInputError
from ..data import Dataset
from .config import TrainConfig
from .networks import KoopmanNet, ModelConfig
from .objectives import OBJECTIVES


def check_data(config: ModelConfig, dataset: Dataset, what: str) -> None:
    if not isinstance(dataset, Dataset):
        raise InvalidInputError(f"{what}: expected a koopfast Dataset, got {type(dataset).__name__}")
    if len(dataset) == 0:
        raise InvalidInputError(f"{what}: has no trajectories")
    if (config.n_states, config.n_inputs) != (dataset.n_states, dataset.n_inputs):
        raise InvalidInputError(
            f"model_config: built for {config.n_states} states and {config.n_inputs} inputs, {what} has "
            f"{dataset.n_states} and {dataset.n_inputs}; use "
            f"ModelConfig(n_states={dataset.n_states}, n_inputs={dataset.n_inputs}, ...)"
        )


# Settings that count something (an integer >= 1), and weights and factors (finite, >= 0).
COUNTS = ("batch_size", "batches_per_epoch", "max_epochs", "patience", "validation_trajectories", "refit_trajectories")
WEIGHTS = (
    "weight_decay", "ridge", "linearity_weight", "lifted_weight", "reconstruction_weight", "stability_weight",
    "prediction_weight", "infinity_weight", "corrected_weight",
)  # fmt: skip


def check_config(model: KoopmanNet, cfg: TrainConfig, train_set: Dataset, validation_set: Dataset) -> None:
    for name in (*COUNTS, "rollout_fit_windows"):
        if not _is_count(getattr(cfg, name)):
            raise InvalidInputError(f"{name}: expected an integer >= 1, got {getattr(cfg, name)!r}")
    for name in WEIGHTS:
        if not _real(getattr(cfg, name)) or not getattr(cfg, name) >= 0:
            raise InvalidInputError(f"{name}: expected a finite number >= 0, got {getattr(cfg, name)!r}")
    if not _real(cfg.lr) or not cfg.lr > 0:
        raise InvalidInputError(f"lr: expected a finite number > 0, got {cfg.lr!r}")
    if not _real(cfg.lr_final_fraction) or not 0 < cfg.lr_final_fraction <= 1:
        raise InvalidInputError(f"lr_final_fraction: expected a number in (0, 1], got {cfg.lr_final_fraction!r}")
    if not _real(cfg.horizon_decay) or not cfg.horizon_decay > 0:
        raise InvalidInputError(f"horizon_decay: expected a finite number > 0, got {cfg.horizon_decay!r}")
    if model.config.members != 1:
        raise InvalidInputError(
            f"members: a model of {model.config.members} members is trained by train_ensemble, one member at a time"
        )
    if cfg.keep not in ("best", "last"):
        raise InvalidInputError(f"keep: expected 'best' or 'last', got {cfg.keep!r}")
    for name, value, allowed in (
        ("objective", cfg.objective, tuple(OBJECTIVES)),
        ("operator", cfg.operator, ("lstsq", "trained")),
    ):
        if value not in allowed:
            raise InvalidInputError(f"{name}: expected one of {allowed}, got {value!r}")
    if cfg.horizon_start is not None and not 1 <= cfg.horizon_start <= (cfg.horizon or cfg.horizon_start):
        raise InvalidInputError(
            f"horizon_start: expected None or 1 <= horizon_start <= horizon, got {cfg.horizon_start}"
        )
    if cfg.warmup_epochs < 0:
        raise InvalidInputError(f"warmup_epochs: expected >= 0, got {cfg.warmup_epochs}")
    if cfg.dtype not in ("float64", "float32"):
        raise InvalidInputError(f"dtype: expected 'float64' or 'float32', got {cfg.dtype!r}")
    check_data(model.config, train_set, "train_set")
    check_data(model.config, validation_set, "validation_set")
    _check_optional_count("horizon", cfg.horizon, "from the data")
    _check_optional_count("lstsq_windows", cfg.lstsq_windows, "every window")
    _check_optional_count("validation_horizon", cfg.validation_horizon, "whole trajectories")
    _check_rollout_fit(model, cfg)
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise InvalidInputError("device: CUDA was asked for but is not available")
    _check_optional_count("threads", cfg.threads, "chosen from the machine's load")


def _check_rollout_fit(model: KoopmanNet, cfg: TrainConfig) -> None:
    iterations = cfg.rollout_fit_iterations
    if iterations == "auto":  # where the fit applies; the checks below are for a fit asked for by count
        iterations = 0
    elif isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
        raise InvalidInputError(
            f"rollout_fit_iterations: expected 'auto' or an integer >= 0 (0: no rollout fit), got {iterations!r}"
        )
    if iterations and model.config.kind != "rldk":
        raise InvalidInputError(
            "rollout_fit_iterations: the rollout fit refits the state rows an RLDK's corrected rollout reads; "
            f"a model of kind {model.config.kind!r} has none (use 0)"
        )
    if iterations and cfg.operator != "lstsq":
        raise InvalidInputError(
            f"rollout_fit_iterations: the rollout fit follows the least-squares refit, which operator={cfg.operator!r} "
            "does not make (use 0)"
        )


def _is_count(value) -> bool:
    """`value` is an integer >= 1 (numpy's too; not a bool)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool) and int(value) >= 1


def _real(value) -> bool:
    """`value` is a finite int or float (not a bool)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def _check_optional_count(name: str, value, none_means: str) -> None:
    """`value` must be None or an integer >= 1 (not a bool)."""
    if value is not None and not _is_count(value):
        raise InvalidInputError(f"{name}: expected None ({none_means}) or an integer >= 1, got {value!r}")
