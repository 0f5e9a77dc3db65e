"""The training objectives: the loss of one batch, by ``TrainConfig.objective``.

A batch is `batch_size` windows (x_k … x_{k+H}, u_k … u_{k+H−1}) of the training trajectories
(`Batch`); [K B] comes from the `Operator` the trainer hands in: fitted on the batch's one-step
pairs by differentiable least squares (`fit_koopman`), or its trained parameters
(``operator="trained"``).

``"corrected"`` (RLDK's, `corrected_loss`): roll the model out H steps from x_k with per-step
correction (re-lifting) using the true input at every step; the loss is the weighted mean squared
state error against x_{k+1..k+H} (normalised per state), plus optional terms:

- ``linearity_weight``: one-step lifted error ||K Φ(x_k) + B u_k − Φ(x_{k+1})||²;
- ``reconstruction_weight`` (autoencoder): ||dec(enc(x)) − x||²;
- ``lifted_weight``: the same H-step state error for the pure lifted rollout (no re-lifting), which
  makes the lifted dynamics themselves consistent;
- ``stability_weight``: Σ relu(|λ_i(K)| − 1)², keeping pure lifted rollouts bounded.

``"lusch"`` (the autoencoder's default, `TrainConfig.autoencoder`; `lusch_loss`): the deep-Koopman
objective of Lusch et al. (2018) with control entering as z⁺ = K z + B u: the weighted sum of the
reconstruction error ||dec(enc(x)) − x||² over the window, the H-step prediction error of the pure
lifted rollout ||dec(z_h) − x_{k+h}||², its latent linearity error ||z_h − enc(x_{k+h})||² and an
L∞ term (the largest reconstruction and one-step errors of the batch), and with
``corrected_weight`` RLDK's corrected H-step error as well. ``warmup_epochs`` train the
reconstruction alone.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from .config import TrainConfig
from .lstsq import KoopmanFit
from .networks import KoopmanNet
from .windows import masked_mean

# [K B] for a batch from its lifted one-step pairs (z_k, u_k, z_{k+1}), and the least-squares fit
# it came from (None: trained parameters).
Operator = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor, KoopmanFit | None]]

# States lifted at a time. A batch's 125,000 states as one tensor make each layer's output a fresh
# 32 MB block, which malloc maps from the system and page-faults on at every use; pieces this size
# reuse the heap (docs/studies/performance.md: about a fifth off the lift, a tenth off the backward pass).
LIFT_CHUNK = 16384


@dataclass
class Batch:
    """Windows x (b, h+1, n), u (b, h, m), which of their h steps are data (b, h; None: all), the
    step weights of the horizon (h,) and the epoch they are trained in."""

    x: torch.Tensor
    u: torch.Tensor
    valid: torch.Tensor | None
    step_weights: torch.Tensor
    epoch: int


def lift_states(model: KoopmanNet, x: torch.Tensor) -> torch.Tensor:
    """Φ of states x (..., n), lifted `LIFT_CHUNK` states at a time; returns (..., p)."""
    flat = x.reshape(-1, x.shape[-1])
    return torch.cat([model.lift(part) for part in flat.split(LIFT_CHUNK)]).reshape(*x.shape[:-1], -1)


def lifted_pairs(model: KoopmanNet, x: torch.Tensor, u: torch.Tensor, valid: torch.Tensor | None = None):
    """Lifted one-step pairs of windows x (b, T+1, n), u (b, T, m); with `valid` (b, T), only the
    pairs it marks. Also returns the lifted windows (b, T+1, p)."""
    z = lift_states(model, x)
    return (*_flat_pairs(z, u, valid), z)


def _flat_pairs(z: torch.Tensor, u: torch.Tensor, valid: torch.Tensor | None):
    """The one-step pairs (z_k, u_k, z_{k+1}) of lifted windows z (b, T+1, p), u (b, T, m), each
    (N, ·); with `valid` (b, T), only the pairs it marks."""
    p, m = z.shape[-1], u.shape[-1]
    z_k, u_k, z_next = z[:, :-1].reshape(-1, p), u.reshape(-1, m), z[:, 1:].reshape(-1, p)
    if valid is not None:
        keep = valid.reshape(-1)
        z_k, u_k, z_next = z_k[keep], u_k[keep], z_next[keep]
    return z_k, u_k, z_next


def fit_windows(cfg: TrainConfig, x: torch.Tensor, u: torch.Tensor, valid: torch.Tensor | None):
    """The batch's first ``cfg.lstsq_windows`` windows (all if None) of states (or lifted states)
    x, inputs u and mask `valid`: the ones the least squares fits [K B] on. Windows are drawn
    independently, so the first ones are a random sample."""
    n = cfg.lstsq_windows
    return x[:n], u[:n], None if valid is None else valid[:n]


def stability_penalty(cfg: TrainConfig, K: torch.Tensor) -> torch.Tensor:
    """``stability_weight`` · Σ relu(|λ_i(K)| − 1)²; NaN for a non-finite K (LAPACK's eigenvalue
    routine can crash the process on one), which the training recovers from (`Trainer._recover`)."""
    if not bool(torch.isfinite(K).all()):
        return K.new_tensor(float("nan"))
    return cfg.stability_weight * (torch.relu(torch.linalg.eigvals(K).abs() - 1.0) ** 2).sum()


def step_means(sq: torch.Tensor, valid: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Per-step means of squared errors `sq` (b, h, n) over the windows `valid` (b, h) marks, and
    which steps any window reaches (None: every window has every step)."""
    if valid is None:
        return sq.mean(dim=(0, 2)), None
    counts = valid.sum(dim=0)
    sums = torch.where(valid[..., None], sq, torch.zeros((), dtype=sq.dtype, device=sq.device)).sum(dim=(0, 2))
    return sums / (counts.clamp(min=1) * sq.shape[-1]), counts > 0


def _window_states(valid: torch.Tensor | None) -> torch.Tensor | None:
    """Which of a window's H + 1 states are data, from which of its H steps are (b, H)."""
    return None if valid is None else torch.cat([torch.ones_like(valid[:, :1]), valid], dim=1)


def corrected_loss(model: KoopmanNet, cfg: TrainConfig, batch: Batch, operator: Operator) -> torch.Tensor:
    """RLDK's recursive multi-step loss of `batch` and its optional terms (the module docstring)."""
    xw, uw, valid = batch.x, batch.u, batch.valid
    h = uw.shape[1]

    def weighted(pred: torch.Tensor) -> torch.Tensor:
        """The step-weighted mean of the normalised squared state error of a rollout."""
        means, reached = step_means(((pred - xw[:, 1:]) / model.norm_std) ** 2, valid)
        w = batch.step_weights[:h] if reached is None else batch.step_weights[:h] * reached
        return (w / w.sum() * means).sum()

    # Only the fit's windows are lifted for the least squares (and the one-step terms).
    fw, fu, fv = fit_windows(cfg, xw, uw, valid)
    z, uu, z_next, z_all = lifted_pairs(model, fw, fu, fv)
    K, B, fit = operator(z, uu, z_next)
    loss = weighted(model.rollout(xw[:, 0], uw, correct=True, K=K, B=B)[:, 1:])
    if cfg.lifted_weight:
        loss = loss + cfg.lifted_weight * weighted(model.rollout(xw[:, 0], uw, correct=False, K=K, B=B)[:, 1:])
    if cfg.linearity_weight:
        loss = loss + cfg.linearity_weight * ((model.step(z, uu, K, B) - z_next) ** 2).mean()
    if hasattr(model, "decoder") and cfg.reconstruction_weight:
        states = _window_states(fv)
        recon = model.project(z_all)
        loss = loss + cfg.reconstruction_weight * masked_mean(((recon - fw) / model.norm_std) ** 2, states)
    if cfg.stability_weight:
        loss = loss + stability_penalty(cfg, K if fit is None else fit.K)
    return loss


def lusch_loss(model: KoopmanNet, cfg: TrainConfig, batch: Batch, operator: Operator) -> torch.Tensor:
    """The deep-Koopman loss of Lusch et al. with control of `batch` (the module docstring)."""
    xw, uw, valid = batch.x, batch.u, batch.valid
    scaled = lambda pred, target: (pred - target) / model.norm_std  # noqa: E731
    z_all = lift_states(model, xw)
    recon = scaled(model.project(z_all), xw)
    loss = cfg.reconstruction_weight * masked_mean(recon**2, _window_states(valid))
    if batch.epoch < cfg.warmup_epochs:
        return loss
    K, B, fit = operator(*_flat_pairs(*fit_windows(cfg, z_all, uw, valid)))
    zs, zk = [], z_all[:, 0]
    for k in range(uw.shape[1]):
        zk = model.step(zk, uw[:, k], K, B)
        zs.append(zk)
    lifted = torch.stack(zs, dim=1)
    prediction = scaled(model.project(lifted), xw[:, 1:])
    loss = loss + cfg.prediction_weight * masked_mean(prediction**2, valid)
    loss = loss + cfg.linearity_weight * masked_mean((lifted - z_all[:, 1:]) ** 2, valid)
    if cfg.infinity_weight:
        loss = loss + cfg.infinity_weight * (recon[:, 0].abs().max() + prediction[:, 0].abs().max())
    if cfg.corrected_weight:
        corrected = model.rollout(xw[:, 0], uw, correct=True, K=K, B=B)[:, 1:]
        loss = loss + cfg.corrected_weight * masked_mean(scaled(corrected, xw[:, 1:]) ** 2, valid)
    if cfg.stability_weight:
        loss = loss + stability_penalty(cfg, K if fit is None else fit.K)
    return loss


OBJECTIVES: dict[str, Callable[[KoopmanNet, TrainConfig, Batch, Operator], torch.Tensor]] = {
    "corrected": corrected_loss,
    "lusch": lusch_loss,
}
