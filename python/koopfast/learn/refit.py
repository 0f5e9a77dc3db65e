"""The final least-squares refit of K and B on all training pairs, in float64, and the bound on
ρ(K) it can keep (`stable_radius`)."""

from __future__ import annotations

import copy
import math
import warnings
from dataclasses import replace

import numpy as np
import torch

from ..data import Dataset
from ..errors import SpectralRadiusWarning
from . import clock
from .budget import Budget
from .lstsq import fit_stable_rows
from .networks import KoopmanNet, to_koopman_model
from .rollout_fit import PROBE_GAIN, PROBE_ITERATIONS, RolloutFit, fit_state_rows

AUTO_RADIUS = 0.999


def stable_radius(setting: float | str | None, linear_growth: float | None = None) -> float | None:
    """The spectral-radius bound of the final refit for `setting` (`TrainConfig.spectral_radius`).

    ``"auto"`` is 0.999, or `linear_growth` where that is above 1: the largest real eigenvalue of
    the plain linear least-squares fit x⁺ = A x + B u on the same pairs (DMDc; `refit` computes it
    with `linear_growth`). A learned K scatters eigenvalues of its observables just outside the unit
    circle, pure lifted rollouts grow from them, and a lifted LQR design spends its gain on them, so
    the refit moves only observable rows to keep them within the bound. A plant that diverges from
    its equilibrium (a real eigenvalue above 1: the cart-pole upright, 1.037 per step) keeps that
    growth: a bound of 0.999 there let the observables cancel the growing mode, and pure lifted
    rollouts under-predicted the fall (docs/studies/training.md). An oscillating pair just outside the circle
    (the undamped pendulum's linear fit: 1.0003) is a fitting artefact, and the bound stays 0.999.
    A chain of integrators can also show as a real eigenvalue above 1 (the planar quadrotor of
    `examples/own_plant.py`: 1.010) and loosen the bound. `None` keeps plain least squares.

    Parameters
    ----------
    setting : float, "auto" or None
        `TrainConfig.spectral_radius`.
    linear_growth : float, optional
        The linear fit's largest real eigenvalue (for ``"auto"``).

    Returns
    -------
    float or None
        The bound, or None for none.
    """
    if setting == "auto":
        return linear_growth if linear_growth is not None and linear_growth > 1.0 else AUTO_RADIUS
    return None if setting is None else float(setting)


def linear_growth(gram: torch.Tensor, rhs: torch.Tensor, n_states: int, n_lifted: int) -> float:
    """The largest real eigenvalue (0 if none is positive) of A in the linear least-squares fit
    x⁺ = A x + B u from the normal equations of [z; u] → z (`gram`, `rhs`) of a lifting whose first
    `n_states` entries are the state."""
    idx = torch.cat([torch.arange(n_states), torch.arange(n_lifted, gram.shape[0])]).to(gram.device)
    theta = torch.linalg.solve(gram[idx][:, idx], rhs[idx, :n_states])
    eig = torch.linalg.eigvals(theta.T[:, :n_states])
    # LAPACK returns a real matrix's real eigenvalues with an imaginary part of exactly zero.
    real = eig.real[eig.imag == 0]
    return float(real.max().clamp(min=0.0)) if len(real) else 0.0


def _warn_if_missed(spectral_radius: float, bound: float) -> None:
    """`SpectralRadiusWarning` if ρ(K) = `spectral_radius` is above `bound`."""
    if spectral_radius > bound:
        warnings.warn(
            f"the refit cannot meet its spectral-radius bound: rho(K) = {spectral_radius:.6g} > {bound:g} "
            f"(by {spectral_radius - bound:.2g}) because the state rows it keeps (all a corrected rollout "
            "reads) hold a mode outside the bound that no choice of the observable rows moves; pure "
            "lifted rollouts may grow",
            SpectralRadiusWarning,
            stacklevel=3,
        )


def refit(
    model: KoopmanNet,
    dataset: Dataset,
    ridge: float = 1e-9,
    chunk: int = 1000,
    radius: float | str | None = None,
    time_limit_s: float | None = None,
    rollout: RolloutFit | None = None,
) -> float:
    """Refit model.K, model.B on every one-step pair of `dataset` in float64; returns cond(G).

    Works on accumulated normal equations, chunk by chunk, so memory stays bounded. With `radius`,
    ρ(K) ≤ radius is enforced by `fit_stable_rows`, moving only the rows a corrected rollout does
    not read (RLDK: the observable rows; the autoencoder decodes all of z, so all its rows move);
    ``radius="auto"`` is resolved by `stable_radius` with this data's linear fit (RLDK; 0.999 for
    the autoencoder, whose z does not hold the state). The result meets the bound unless the kept
    state rows hold a mode outside it that the observable rows cannot move (`fit_stable_rows`);
    then `SpectralRadiusWarning` says so and by how much.
    An RLDK of several members (`train_ensemble`) gets as state rows the average of the members'
    own least-squares fits, each on its block of observables, and each member's observable rows
    fitted on that member's block alone (zero elsewhere), as it would fit them alone.
    `time_limit_s` bounds the whole refit's stable-rows solve (see `fit_stable_rows`).
    With `rollout` (an RLDK), the state rows are then refitted on multi-step corrected rollouts
    (`rollout_fit.fit_state_rows`, kept only where that lowers the validation score) and the
    observable rows fitted around them as above; where ρ(K) then misses `radius` by more than
    with the least-squares state rows, those are kept instead (``rollout.outcome["reason"]``).

    Parameters
    ----------
    model : KoopmanNet
        The model whose K and B are refitted in place.
    dataset : Dataset
        Its training trajectories.
    ridge : float
        The least squares' ridge.
    chunk : int
        Trajectories lifted at a time.
    radius : float, "auto" or None
        The bound on ρ(K) (None: plain least squares).
    time_limit_s : float, optional
        The stable-rows solve's time limit.
    rollout : RolloutFit, optional
        A rollout fit of the state rows to run after.

    Returns
    -------
    float
        The condition number of the Gram matrix.

    Warns
    -----
    SpectralRadiusWarning
        Where the bound cannot be met.
    """
    budget = Budget(time_limit_s)
    device = model.K.device
    p, m = model.n_lifted, dataset.n_inputs
    gram = torch.zeros(p + m, p + m, dtype=torch.float64, device=device)
    rhs = torch.zeros(p + m, p, dtype=torch.float64, device=device)
    count = 0
    # The lifting of every state runs in the Rust engine, members one after another: it is most of
    # the refit's time, and several times faster there than in torch.
    native = to_koopman_model(model, dataset.dt).native()
    with torch.no_grad():
        for i in range(0, len(dataset), chunk):
            part = dataset.subset(np.arange(i, min(i + chunk, len(dataset))))
            z = native.lift(part.x_flat, None)
            z = torch.from_numpy(z).to(device)
            s_idx, k_idx = (torch.from_numpy(v).to(device) for v in part.pair_indices())
            w = torch.cat([z[s_idx], torch.as_tensor(part.u_flat, device=device)[k_idx]], dim=1)
            gram += w.T @ w
            rhs += w.T @ z[s_idx + 1]
            count += w.shape[0]
        gram = gram / count + ridge * torch.eye(p + m, dtype=torch.float64, device=device)
        n_fixed, rhs = model.n_read_by_correction, rhs / count
        if radius == "auto":
            rldk = model.config.kind == "rldk"
            radius = stable_radius("auto", linear_growth(gram, rhs, model.config.n_states, p) if rldk else None)
        radius = stable_radius(radius)
        blocks = _member_blocks(model, gram.shape[0])
        fixed = None
        if blocks is not None:  # each member's state rows as it would fit them alone, averaged
            blocks = [b.to(device) for b in blocks]
            fixed = torch.zeros(gram.shape[0], n_fixed, dtype=torch.float64, device=device)
            for b in blocks:
                fixed[b] += torch.linalg.solve(gram[b][:, b], rhs[b, :n_fixed]) / len(blocks)
    least_squares_rows = fixed
    if rollout is not None:
        fixed = _rollout_state_rows(model, gram, rhs, fixed, rollout)

    def solve(state_rows: torch.Tensor | None) -> torch.Tensor:
        """Θ (p + m, p) with `state_rows` (None: fitted too), the other rows within the bound."""
        if radius is None and blocks is None:
            theta = torch.linalg.solve(gram, rhs)
            if state_rows is not None:
                theta[:, :n_fixed] = state_rows
            return theta
        left = budget.left()
        if blocks is None:
            assert radius is not None
            return fit_stable_rows(gram, rhs, n_fixed=n_fixed, radius=radius, fixed=state_rows, time_limit_s=left)
        # Each member's observable rows fitted on its own block.
        k = model.config.n_observables
        groups = [(n_fixed + i * k + torch.arange(k, device=device), b) for i, b in enumerate(blocks)]
        return fit_stable_rows(
            gram,
            rhs,
            n_fixed=n_fixed,
            radius=math.inf if radius is None else radius,
            fixed=state_rows,
            groups=groups,
            time_limit_s=left,
        )

    with torch.no_grad():
        theta = solve(fixed)
        if rollout is not None and rollout.outcome.get("kept") and radius is not None:
            theta = _within_the_bound(theta, p, radius, lambda: solve(least_squares_rows), rollout)
        eig = torch.linalg.eigvalsh(gram)
        model.K.copy_(theta.T[:, :p])
        model.B.copy_(theta.T[:, p:])
    if radius is not None:
        _warn_if_missed(float(torch.linalg.eigvals(model.K).abs().max()), radius)
    return float(eig[-1] / eig[0])


def probe_rollout_fit(model: KoopmanNet, rollout: RolloutFit) -> bool:
    """Under ``rollout_fit_iterations="auto"``, whether `rollout` is to run after training `model`
    (part-way trained): a short fit of the state rows of a copy of it, its rows fitted by least
    squares on the probe's trajectories, must lower the validation score by `PROBE_GAIN`. The
    probe's scores and seconds go into ``rollout.outcome["probe"]``; a fit turned down gets
    `RolloutFit.decline`."""
    assert rollout.probe is not None  # probed once, under "auto"
    t = clock.now()
    probe, trial = rollout.probe, copy.deepcopy(model).double()
    refit(trial, probe.refit_sample, ridge=probe.ridge)
    short = replace(
        rollout, windows=probe.windows, iterations=PROBE_ITERATIONS, time_limit_s=None, probe=None, outcome={}
    )
    fit_state_rows(trial, short)
    before, after = short.outcome["validation_before"], short.outcome["validation_after"]
    outcome = {"validation_before": before, "validation_after": after, "seconds": clock.now() - t}
    if after <= (1 - PROBE_GAIN) * before:
        rollout.probe, rollout.outcome = None, {"probe": outcome}
        return True
    rollout.decline(outcome)
    return False


def _within_the_bound(theta: torch.Tensor, p: int, radius: float, least_squares, rollout: RolloutFit) -> torch.Tensor:
    """`theta` (with the rollout fit's state rows), or `least_squares()` (with the least-squares
    rows) where the fit's rows make ρ(K) miss `radius` by more than those do; the fit is then not
    kept."""
    fitted = float(torch.linalg.eigvals(theta.T[:, :p]).abs().max())
    if fitted <= radius:
        return theta
    fallback = least_squares()
    plain = float(torch.linalg.eigvals(fallback.T[:, :p]).abs().max())
    if plain >= fitted:
        return theta
    rollout.outcome.update(kept=False, spectral_radius=fitted, reason=f"rho(K) = {fitted:.4g} > {radius:g}")
    return fallback


def _rollout_state_rows(
    model: KoopmanNet, gram: torch.Tensor, rhs: torch.Tensor, fixed: torch.Tensor | None, rollout: RolloutFit
) -> torch.Tensor | None:
    """The state rows as Θ columns (p + m, n) after the rollout fit starting from the least-squares
    ones (`fixed`, or the plain solution), or `fixed` where the fit is not kept."""
    n, p = model.n_read_by_correction, model.n_lifted
    start = torch.linalg.solve(gram, rhs[:, :n]) if fixed is None else fixed
    with torch.no_grad():
        model.K[:n], model.B[:n] = start.T[:, :p], start.T[:, p:]
    rows = fit_state_rows(model, rollout)
    return fixed if rows is None else rows.T.contiguous()


def _member_blocks(model: KoopmanNet, size: int) -> list[torch.Tensor] | None:
    """Per member of a several-member RLDK, the indices of [x; ψ_i; u] in [z; u] (length `size`);
    None for a single network."""
    members = model.config.members
    if model.config.kind != "rldk" or members == 1:
        return None
    n, k, p = model.config.n_states, model.config.n_observables, model.n_lifted
    return [torch.cat([torch.arange(n), n + i * k + torch.arange(k), torch.arange(p, size)]) for i in range(members)]
