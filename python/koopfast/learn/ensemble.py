"""Ensembles: several RLDK networks trained in turn on shares of one budget and merged into one
RLDK, and `train_members`, which builds and trains one network or ensemble from its config."""

from __future__ import annotations

import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from .._defaults import DEFAULT_MEMBERS
from ..data import Dataset
from ..errors import BudgetWarning
from ..standardise import Standardisation
from ..validation import validation_windows, window_rmse
from . import clock
from .budget import (
    MAX_RESERVE,
    ROLLOUT_FIT_SHARE,
    VALIDATION_ROLLOUT_S,
    Budget,
    merge_rest_seconds,
    merge_seconds,
)
from .config import TrainConfig, TrainResult
from .networks import RLDK, KoopmanNet, ModelConfig, build_model, stack_members, to_koopman_model
from .refit import refit
from .rollout_fit import RolloutFit
from .rollout_fit import seconds as rollout_fit_seconds
from .trainer import OnEpoch, Trainer, data_horizon, train


def train_members(
    members: int,
    model_config: ModelConfig,
    train_set: Dataset,
    validation_set: Dataset,
    config: TrainConfig,
    on_epoch: OnEpoch | None,
) -> tuple[KoopmanNet, TrainResult]:
    """Build and train the network of `model_config` under `config`: one by `train` (weights
    seeded with ``config.seed``), or with ``members > 1`` an RLDK of that many by
    `train_ensemble`; `on_epoch` (or None) as theirs. `train_model` is this with defaults and the
    choice of an architecture search on top.

    The network trains in the standardised frame of `train_set` (`koopfast.standardise`), anchored
    at the config's x_eq where given, else at `koopfast.standardise.default_anchor`; it keeps the
    frame (``net.frame``), and `to_koopman_model` gives its model in the user's units."""
    frame = Standardisation.of(train_set, model_config.x_eq)
    framed = replace(model_config, x_eq=frame.x_eq.tolist())
    train_frame, validation_frame = frame.dataset(train_set), frame.dataset(validation_set)
    net: KoopmanNet
    if members > 1:
        net, result = train_ensemble(framed, train_frame, validation_frame, config, members=members, on_epoch=on_epoch)
    else:
        net = build_model(framed, seed=config.seed)
        result = train(net, train_frame, validation_frame, config, on_epoch=on_epoch)
    net.frame = frame
    return net, result


# Trajectories the merge's cost is measured on. On 100, the refit's fixed costs made the estimate
# 1.7× the refit of 6400; from 400 on, its time grows in proportion (docs/studies/performance.md).
MERGE_SAMPLE = 400


def _merge_costs(
    model_config: ModelConfig, train_set: Dataset, members: int, rollout: RolloutFit | None
) -> tuple[float, float]:
    """The merge's costs, measured on this machine: `refit` of `members` untrained members (which
    cost what trained ones do) on `MERGE_SAMPLE` trajectories, scaled to the whole training set, and
    the `rollout` fit's expected seconds if any (0 where its "auto" probe is yet to decide)."""
    sample = train_set.subset(np.arange(min(MERGE_SAMPLE, len(train_set))))
    probe = stack_members([build_model(model_config, seed=i) for i in range(members)])
    t = clock.now()
    refit(probe, sample)
    refit_all = (clock.now() - t) * len(train_set) / len(sample)
    rollout_s = 0.0 if rollout is None or rollout.probe is not None else rollout_fit_seconds(probe, rollout)
    return refit_all, rollout_s


def train_ensemble(
    model_config: ModelConfig,
    train_set: Dataset,
    validation_set: Dataset,
    config: TrainConfig | None = None,
    members: int = DEFAULT_MEMBERS,
    on_epoch: OnEpoch | None = None,
) -> tuple[RLDK, TrainResult]:
    """Train `members` RLDK networks independently and merge them into one RLDK.

    Member i is `train` with seed ``config.seed + i`` and an equal share of the time budget (less a
    reserve for the merge, measured on this machine before training: `budget.merge_seconds`); the
    merged model's ψ is the members' ψ side by side and its state rows are the average of the
    members' least-squares fits,
    so its corrected one-step map is the mean of theirs. Averaging cuts the part of the error that
    differs from run to run, which on noisy data is most of it (docs/training.md). `refit` then
    fits the observable rows on all observables, within ``config.spectral_radius``.

    Returns the merged model and a `TrainResult` whose history runs through the members in turn
    (entries carry ``"member"``), ending with the merged model's validation RMSE. With
    ``config.checkpoint``, member i writes its own (``name.member{i}.npz``); resuming is per member
    with `train`. Ctrl-C ends training at the current member, which keeps its best weights, and
    merges the members trained so far. Under ``rollout_fit_iterations="auto"`` the probe runs on
    member 0 half-way through its share (`Trainer`); where it turns the fit on, the fit's time (at
    most `ROLLOUT_FIT_SHARE` of the budget) comes out of every member's share alike.

    Parameters
    ----------
    model_config : ModelConfig
        One member's RLDK network.
    train_set, validation_set : Dataset
        Training and validation trajectories.
    config : TrainConfig, optional
        Default `TrainConfig()`.
    members : int
        Networks trained and merged.
    on_epoch : callable, optional
        Called after every member's epochs.

    Returns
    -------
    net : RLDK
        The merged model.
    result : TrainResult

    Warns
    -----
    BudgetWarning
        Where the budget trains fewer members than asked.
    """
    cfg = config or TrainConfig()
    if members < 1:
        raise ValueError(f"members: expected >= 1, got {members}")
    if model_config.kind != "rldk" or model_config.members != 1:
        raise ValueError(
            "model_config: expected a single-member RLDK config (kind='rldk', members=1); members are set here"
        )
    budget = Budget(cfg.time_budget_s)
    horizon = data_horizon(cfg.horizon, train_set.lengths)
    val_windows = validation_windows(validation_set, cfg.validation_trajectories, horizon, cfg.validation_horizon)
    rollout = RolloutFit.for_training(cfg, "rldk", train_set, horizon, val_windows)
    declined: dict = {}  # the probe's record where it turns the fit down

    def reserve_of(merge_s: float) -> float:
        part = budget.part(MAX_RESERVE)
        return 0.0 if part is None else min(merge_s, part)

    merge_s = merge_rest = 0.0  # the merge's seconds kept back, and its expected seconds besides the rollout fit
    if budget.limited:
        refit_all, rollout_s = _merge_costs(model_config, train_set, members, rollout)
        merge_s, merge_rest = merge_seconds(refit_all, members, rollout_s), merge_rest_seconds(refit_all, members)
    reserve = reserve_of(merge_s)
    nets: list[KoopmanNet] = []
    results: list[TrainResult] = []
    for i in range(members):
        left = budget.left(keep=reserve)
        if left is not None and left <= 0 and nets:
            break
        share = budget.share(members - i, keep=reserve)
        checkpoint = None
        if cfg.checkpoint:
            path = Path(cfg.checkpoint)
            checkpoint = str(path.with_name(f"{path.stem}.member{i}{path.suffix}"))
        member_cfg = replace(cfg, seed=cfg.seed + i, time_budget_s=share, checkpoint=checkpoint)
        net = build_model(model_config, seed=cfg.seed + i)
        probing = rollout is not None and rollout.probe is not None
        trainer = Trainer(
            net, train_set, validation_set, member_cfg, final_refit=False, rollout_probe=rollout if probing else None
        )
        res = trainer.fit(on_epoch)
        nets.append(net)
        results.append(res)
        if probing and rollout is not None:
            if rollout.declined:
                declined, rollout = rollout.outcome, None
            elif (max_seconds := budget.part(ROLLOUT_FIT_SHARE)) is not None:
                # Member 0 kept back its share of the fit's time; the later members keep back the rest.
                rollout.max_seconds = max_seconds
                rollout_s = min(rollout_fit_seconds(stack_members([net] * members), rollout), max_seconds)
                merge_s += rollout_s  # the fit's own time limit bounds it: no margin
                reserve = reserve_of(merge_s)
        if res.stop_reason.startswith("interrupted"):
            break

    if len(nets) < members and not (results and results[-1].stop_reason.startswith("interrupted")):
        warnings.warn(
            f"time budget of {cfg.time_budget_s} s trained only {len(nets)} of {members} ensemble members "
            f"(the merge keeps {reserve:.1f} s); give a larger budget or fewer members",
            BudgetWarning,
            stacklevel=2,
        )
    model = stack_members(nets)
    t_refit = clock.now()
    # What is left of the budget, less the merged model's validation rollout.
    left = budget.left(keep=VALIDATION_ROLLOUT_S)
    if rollout is not None and left is not None:
        # The rollout fit stops in time for the rest of the merge (its expected seconds).
        rollout.limit(left - merge_rest)
    condition = refit(model, train_set, ridge=cfg.ridge, radius=cfg.spectral_radius, time_limit_s=left, rollout=rollout)
    refit_s = clock.now() - t_refit
    val = window_rmse(to_koopman_model(model, train_set.dt), *val_windows, torch.get_num_threads())

    history, offset = [], 0.0
    for i, res in enumerate(results):
        history += [{**h, "member": i, "time_s": h["time_s"] + offset} for h in res.history]
        offset += res.wall_time_s
    wall = budget.elapsed()
    history.append(
        {"epoch": len(history), "member": "merged", "loss": None, "validation_rmse": val, "time_s": wall, "lr": None}
    )
    reasons = "; ".join(f"member {i}: {r.stop_reason}" for i, r in enumerate(results))
    result = TrainResult(
        history=history,
        best_epoch=len(history) - 1,
        best_validation_rmse=val,
        wall_time_s=wall,
        stop_reason=f"{len(results)} members merged ({reasons})",
        condition_number=condition,
        spectral_radius=float(torch.linalg.eigvals(model.K).abs().max()),
        refit_s=refit_s,
        horizon=results[0].horizon,
        rollout_fit=declined if rollout is None else rollout.outcome,
    )
    return model, result
