"""Choosing the architecture by the validation score: `train_architectures` trains a small set of
candidates on shares of one time budget, locally one after another or as Ray tasks side by side,
and keeps the one whose corrected rollouts score best on the user's own validation trajectories
(`koopfast.validation`, the score that ranks models like the held-out test at 2 s); and
`train_model`, a model from its config, by a search or as given (`train_members`)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch

from .._defaults import DEFAULT_MEMBERS
from .._ray import start_ray
from ..data import Dataset
from ..errors import InvalidInputError
from ..validation import validation_windows, window_rmse
from .budget import Budget
from .config import TrainConfig, TrainResult
from .ensemble import train_members
from .networks import KoopmanNet, ModelConfig, to_koopman_model
from .trainer import OnEpoch

RUNNERS = ("local", "ray")


@dataclass(frozen=True)
class Architecture:
    """One candidate of `train_architectures`.

    Parameters
    ----------
    name : str
        Its name in the results.
    model : dict
        Overrides of the base `ModelConfig`.
    members : int
        Its ensemble's members.
    train : dict
        Overrides of the `TrainConfig`.
    """

    name: str
    model: dict = field(default_factory=dict)
    members: int = 1
    train: dict = field(default_factory=dict)


# The candidates `architectures="auto"` tries, each a whole network (the base config gives the
# sizes of the state and input and x_eq): koopfast's default ensemble, one network of that size,
# the paper's network, and one network with fixed random Fourier features beside its learned
# observables (the best lever of docs/studies/results.md, fitted as it was measured: ridge 1e-8 and plain
# least squares, since bounding ρ(K) over 100 more observable rows costs minutes).
_DEFAULT_NET = {"hidden": [64, 64], "activation": "tanh", "n_observables": 16}
ARCHITECTURES: dict[str, Architecture] = {
    a.name: a
    for a in (
        Architecture("ensemble", model=_DEFAULT_NET, members=DEFAULT_MEMBERS),
        Architecture("single", model=_DEFAULT_NET),
        Architecture("paper", model={"hidden": [6] * 8, "activation": "selu", "n_observables": 2}),
        Architecture(
            "fourier",
            model={**_DEFAULT_NET, "fourier_features": 100, "fourier_length_scale": 1.0},
            train={"ridge": 1e-8, "spectral_radius": None},
        ),
    )
}


def resolve_architectures(architectures: str | Sequence[str | Architecture]) -> list[Architecture]:
    """The candidates named by `architectures`: "auto" (all of `ARCHITECTURES`), or a list of names
    of `ARCHITECTURES` and `Architecture` objects; `InvalidInputError` naming the argument otherwise."""
    if isinstance(architectures, str):
        if architectures != "auto":
            raise InvalidInputError(f"architectures: expected 'auto' or a list of candidates, got {architectures!r}")
        return list(ARCHITECTURES.values())
    chosen = []
    for a in architectures:
        if isinstance(a, Architecture):
            chosen.append(a)
        elif a in ARCHITECTURES:
            chosen.append(ARCHITECTURES[a])
        else:
            raise InvalidInputError(
                f"architectures: expected names among {sorted(ARCHITECTURES)} or Architecture objects, got {a!r}"
            )
    names = [a.name for a in chosen]
    if not chosen or len(set(names)) != len(names):
        raise InvalidInputError(f"architectures: expected one or more candidates with distinct names, got {names}")
    return chosen


def _train_one(
    architecture: Architecture,
    base: ModelConfig,
    train_set: Dataset,
    validation_set: Dataset,
    config: TrainConfig,
    on_epoch: OnEpoch | None = None,
) -> tuple[KoopmanNet, TrainResult]:
    """Train one candidate (`train_members` on the base config with its overrides)."""
    model_config = replace(base, **architecture.model)
    cfg = replace(config, **architecture.train)
    return train_members(architecture.members, model_config, train_set, validation_set, cfg, on_epoch)


def train_architectures(
    model_config: ModelConfig,
    train_set: Dataset,
    validation_set: Dataset,
    config: TrainConfig | None = None,
    architectures: str | Sequence[str | Architecture] = "auto",
    *,
    runner: str = "local",
    address: str | None = None,
    on_epoch: OnEpoch | None = None,
    on_candidate: Callable[[str, KoopmanNet, TrainResult], None] | None = None,
) -> tuple[KoopmanNet, TrainResult]:
    """Train each candidate of `architectures` (see `resolve_architectures`) on `model_config` with
    its overrides, and return the one with the lowest validation score, with its `TrainResult`
    whose ``architectures`` records every candidate tried (name, overrides, score, epochs, seconds,
    why it stopped) and ``architecture`` the one kept.

    The score is `window_rmse` of each trained model over the same windows of `validation_set`
    (``config.validation_trajectories`` trajectories, ``config.validation_horizon`` steps), so the
    candidates are compared on equal terms. ``config.time_budget_s`` is the whole search's:
    ``runner="local"`` trains the candidates one after another on equal shares of what is left;
    ``runner="ray"`` runs them as Ray tasks (`address`, else a local Ray) of ``config.threads``
    (default 1) CPUs each, in as many rounds as the cluster's CPUs need, each task getting the
    budget over the rounds. With ``config.checkpoint``, candidate NAME checkpoints to
    ``stem.NAME.suffix``. `on_epoch` runs on the local runner only; `on_candidate(name, net,
    result)` runs for every trained candidate before the choice (e.g. to keep them all). Ctrl-C
    ends the search at the current candidate, which keeps what it trained.

    Parameters
    ----------
    model_config : ModelConfig
        A single-member RLDK base config (the data's sizes and x_eq).
    train_set, validation_set : Dataset
        Training and validation trajectories.
    config : TrainConfig, optional
        The settings and the whole search's budget.
    architectures : "auto" or list of str or Architecture
        The candidates (`ARCHITECTURES` by name, or your own).
    runner : {"local", "ray"}
        One after another, or as Ray tasks.
    address : str, optional
        A Ray cluster (default a local Ray).
    on_epoch, on_candidate : callable, optional
        Called after every epoch, and for every trained candidate.

    Returns
    -------
    net : KoopmanNet
        The candidate kept.
    result : TrainResult
        Its record, with ``architectures`` and ``architecture``.

    Raises
    ------
    InvalidInputError
        A base config that is not a single RLDK, an unknown candidate or runner.
    """
    cfg = config or TrainConfig()
    if model_config.kind != "rldk" or model_config.members != 1:
        raise InvalidInputError("model_config: the candidates are RLDK models; give a single-member RLDK base config")
    candidates = resolve_architectures(architectures)
    if runner not in RUNNERS:
        raise InvalidInputError(f"runner: expected one of {RUNNERS}, got {runner!r}")
    budget = Budget(cfg.time_budget_s)

    def config_of(architecture: Architecture, share: float | None) -> TrainConfig:
        checkpoint = None
        if cfg.checkpoint:
            path = Path(cfg.checkpoint)
            checkpoint = str(path.with_name(f"{path.name.split('.')[0]}.{architecture.name}{''.join(path.suffixes)}"))
        return replace(cfg, time_budget_s=share, checkpoint=checkpoint)

    trained: list[tuple[Architecture, KoopmanNet, TrainResult]] = []
    if runner == "local":
        for i, architecture in enumerate(candidates):
            share = budget.share(len(candidates) - i)
            net, result = _train_one(
                architecture, model_config, train_set, validation_set, config_of(architecture, share), on_epoch
            )
            trained.append((architecture, net, result))
            if "interrupted" in result.stop_reason:
                break
    else:
        ray = start_ray("runner", address)
        per_task = cfg.threads or 1
        slots = max(1, int(ray.cluster_resources().get("CPU", 1)) // per_task)
        rounds = math.ceil(len(candidates) / slots)
        share = budget.part(1 / rounds)  # the tasks of a round train side by side
        task = ray.remote(num_cpus=per_task)(_train_one)
        shared = [ray.put(v) for v in (model_config, train_set, validation_set)]
        refs = [
            task.remote(a, *shared, replace(config_of(a, share), threads=per_task, progress=False)) for a in candidates
        ]
        for a, ref in zip(candidates, refs):
            net, result = ray.get(ref)
            trained.append((a, net, result))

    windows = validation_windows(
        validation_set, cfg.validation_trajectories, trained[0][2].horizon, cfg.validation_horizon
    )
    if on_candidate is not None:
        for architecture, net, result in trained:
            on_candidate(architecture.name, net, result)
    # inf where a rollout diverged
    scores = [
        window_rmse(to_koopman_model(net, train_set.dt), *windows, torch.get_num_threads()) for _, net, _ in trained
    ]
    tried = [
        {
            "name": architecture.name,
            "model": architecture.model,
            "members": architecture.members,
            "train": architecture.train,
            "validation_score": score,
            "epochs": len(result.history),
            "wall_time_s": result.wall_time_s,
            "stop_reason": result.stop_reason,
        }
        for (architecture, _, result), score in zip(trained, scores)
    ]
    best = min(range(len(trained)), key=scores.__getitem__)
    _, net, result = trained[best]
    result.architectures, result.architecture = tried, trained[best][0].name
    result.wall_time_s = budget.elapsed()
    return net, result


def train_model(
    model_config: ModelConfig,
    train_set: Dataset,
    validation_set: Dataset,
    config: TrainConfig | None = None,
    members: int = 1,
    on_epoch: OnEpoch | None = None,
    architectures: str | Sequence[str | Architecture] | None = None,
) -> tuple[KoopmanNet, TrainResult]:
    """Build and train a model from its config: one network by `train` (weights seeded with
    ``config.seed``, default settings `TrainConfig.for_kind`), or with ``members > 1`` an RLDK of
    that many by `train_ensemble`; `on_epoch` as theirs. With `architectures` ("auto" or a list of
    candidates), `train_architectures` on `model_config` chooses by the validation score instead
    (each candidate brings its own member count).

    Parameters
    ----------
    model_config : ModelConfig
        The network (for a search: the base config of the candidates).
    train_set, validation_set : Dataset
        Training and validation trajectories.
    config : TrainConfig, optional
        Default `TrainConfig.for_kind` of the kind.
    members : int
        Networks of an RLDK ensemble.
    on_epoch : callable, optional
        Called as ``on_epoch(model, result)`` after every epoch.
    architectures : "auto" or list, optional
        Search over these candidates instead.

    Returns
    -------
    net : KoopmanNet
        The trained model.
    result : TrainResult
        Its training record.
    """
    if architectures is not None:
        return train_architectures(model_config, train_set, validation_set, config, architectures, on_epoch=on_epoch)
    cfg = config or TrainConfig.for_kind(model_config.kind)
    return train_members(members, model_config, train_set, validation_set, cfg, on_epoch)
