"""Windows of a dataset's trajectories as tensors: what a training batch and the final rollout fit
(`koopfast.learn.rollout_fit`) roll out."""

from __future__ import annotations

import numpy as np
import torch

from ..data import Dataset


class WindowSampler:
    """Windows (x_k … x_{k+H}, u_k … u_{k+H−1}) of `horizon` steps of `data`'s trajectories on
    `device` in `dtype`. Every window of H steps is equally likely; a shorter trajectory is one
    window of its length, its missing steps masked (``masked`` says whether any is)."""

    def __init__(self, data: Dataset, horizon: int, device: torch.device, dtype: torch.dtype):
        self.data, self.horizon, self.device = data, horizon, device
        self.windows = np.where(data.lengths >= horizon, data.lengths - horizon + 1, data.lengths > 0)
        self.cumulative = np.cumsum(self.windows)
        self.masked = bool(np.any(data.lengths < horizon))
        self.lengths = torch.as_tensor(data.lengths, device=device)
        starts = data.window_starts(np.arange(len(data)))
        self.x_start, self.u_start = (torch.as_tensor(v, device=device) for v in starts)
        self.x = torch.as_tensor(data.x_flat, device=device, dtype=dtype)
        self.u = torch.as_tensor(data.u_flat, device=device, dtype=dtype)

    def sample(self, count: int, rng: np.random.Generator):
        """`count` windows drawn by `rng`: x (b, H+1, n), u (b, H, m), and which of their H steps
        are data (b, H), None where every window is whole."""
        data, H, device = self.data, self.horizon, self.device
        if data.equal_lengths and not self.masked:
            drawn = rng.integers(0, len(data), count)
            offset = rng.integers(0, data.n_steps - H + 1, count)
        else:
            window = rng.integers(0, self.cumulative[-1], count)
            drawn = np.searchsorted(self.cumulative, window, side="right")
            offset = window - (self.cumulative[drawn] - self.windows[drawn])
        traj, start = torch.as_tensor(drawn, device=device), torch.as_tensor(offset, device=device)
        steps = start[:, None] + torch.arange(H + 1, device=device)[None, :]
        valid = None
        if self.masked:  # a short window repeats its last state and input past its end
            end = self.lengths[traj][:, None]
            valid = steps[:, :H] < end
            steps = torch.minimum(steps, end)
        u_steps = steps[:, :H] if valid is None else torch.minimum(steps[:, :H], steps[:, -1:] - 1)
        return (
            self.x[self.x_start[traj][:, None] + steps],
            self.u[self.u_start[traj][:, None] + u_steps],
            valid,
        )


def masked_mean(sq: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    """The mean of `sq` (b, h, ...) over the windows' steps that `valid` (b, h) marks."""
    if valid is None:
        return sq.mean()
    per_step = sq.reshape(*sq.shape[:2], -1)
    zero = torch.zeros((), dtype=sq.dtype, device=sq.device)
    return torch.where(valid[..., None], per_step, zero).sum() / (valid.sum() * per_step.shape[-1])
