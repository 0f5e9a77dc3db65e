"""The validation score of every model kind, from a user's own (noisy) trajectories.

`validation_windows` cuts rollout windows of `steps` steps from every `VALIDATION_STRIDE`-th state of
the validation trajectories; `window_rmse` is the RMSE of a model's corrected rollouts over them,
states scaled by the model's σ. Process noise adds the same error to every model's score; over
short windows from many starts it stays small next to the model's own, where over whole noisy
trajectories it swamps it (docs/training.md, "The validation score").
"""

from __future__ import annotations

import numpy as np

from .data import Dataset
from .koopman_model import KoopmanModel

# Validation rollouts start at every VALIDATION_STRIDE-th state of the validation trajectories.
VALIDATION_STRIDE = 5
# Steps of each validation rollout (`TrainConfig.validation_horizon`, `baselines.validation_error`).
VALIDATION_STEPS = 10


def validation_windows(
    dataset: Dataset,
    count: int,
    horizon: int = 1,
    steps: int | None = VALIDATION_STEPS,
    stride: int = VALIDATION_STRIDE,
) -> tuple[np.ndarray, np.ndarray]:
    """Windows of `steps` steps from every `stride`-th state (None: one window per
    trajectory, from its first state to its end) of `count` trajectories of `dataset` spread evenly
    through those with at least `horizon` steps (through all of them where none has;
    `Dataset.spread_windows`), those cut to the shortest of them.
    Arrays (b, h+1, n) and (b, h, m); h is at most that shortest length."""
    long_enough = np.flatnonzero(dataset.lengths >= horizon)
    if 0 < len(long_enough) < len(dataset):
        dataset = dataset.subset(long_enough)
    x, u = dataset.spread_windows(count)
    T = u.shape[1]
    if steps is None or steps >= T:
        return x, u
    starts = range(0, T - steps + 1, stride)
    return np.concatenate([x[:, k : k + steps + 1] for k in starts]), np.concatenate(
        [u[:, k : k + steps] for k in starts]
    )


def window_rmse(
    model: KoopmanModel,
    x: np.ndarray,
    u: np.ndarray,
    threads: int | None = None,
    scale: np.ndarray | None = None,
    correct: bool = True,
) -> float:
    """RMSE, states scaled by `scale` (default the model's σ), of its corrected rollouts (`correct`
    False: pure lifted ones) of windows x (b, h+1, n), u (b, h, m) from their first states, over
    their h steps; inf if any rollout diverged. Models of different kinds are compared with one
    `scale` (e.g. the training data's σ)."""
    pred = model.rollout(x[:, 0], u, correct=correct, threads=threads, on_diverge="ignore")
    scale = model.norm_std if scale is None else scale
    with np.errstate(over="ignore", invalid="ignore"):  # an overflowing rollout scores inf
        err = ((pred[:, 1:] - x[:, 1:]) / scale) ** 2
    return float(np.sqrt(err.mean())) if np.all(np.isfinite(err)) else float("inf")
