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
    """Windows of `steps` steps from every `stride`-th state of `count` trajectories of `dataset`
    spread evenly through those that hold a window (`Dataset.spread_windows`' spread), each cut
    within its own length, so that short, ragged episodes are scored where they hold a window, as
    held-out data scores them; `steps` is at most the longest trajectory's length. With `steps`
    None: one window per trajectory, from its first state to its end, of those with at least
    `horizon` steps (of all of them where none has), cut to the shortest of them.
    Arrays (b, h+1, n) and (b, h, m)."""
    if steps is None:
        long_enough = np.flatnonzero(dataset.lengths >= horizon)
        if 0 < len(long_enough) < len(dataset):
            dataset = dataset.subset(long_enough)
        return dataset.spread_windows(count)
    steps = min(steps, int(dataset.lengths.max()))
    held = dataset.subset(np.flatnonzero(dataset.lengths >= steps))
    spread = np.unique(np.linspace(0, len(held) - 1, max(count, 1)).round().astype(np.int64))
    chosen = range(len(held)) if count >= len(held) else spread
    # Ordered by start, then trajectory.
    windows = sorted((k, int(i)) for i in chosen for k in range(0, int(held.lengths[i]) - steps + 1, stride))
    x = np.stack([held.trajectory(i)[0][k : k + steps + 1] for k, i in windows])
    u = np.stack([held.trajectory(i)[1][k : k + steps] for k, i in windows])
    return x, u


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
