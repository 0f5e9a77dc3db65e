"""The default model (`train_default`, `koopfast train`): RLDK on a random Fourier dictionary tuned
to the user's data and the network ensemble, beside the least-squares models RLDK should contain
(DMDc, and EDMDc on that tuned dictionary), the best of them by the training's validation score
(where that is a tie, by its pure lifted prediction: `SCORE_TIE`) among those that pass the control
checks a controller relies on (`control_checks`).

RLDK's lifting [x; ψ(x̃); f(x̃)] contains DMDc's (x) and the EDMDc's (x and the dictionary f), so with
its least-squares [K B] it can fit the training pairs at least as well as either; whether it
predicts better on the user's data is measured, not assumed, and where it does not the baseline is
kept."""

from __future__ import annotations

import math
import sys
import warnings
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from .._defaults import DEFAULT_MEMBERS
from ..baselines import (
    Moments,
    dictionary_model,
    fit_dmdc,
    intercept,
    normal_equations,
    regularised,
    solve_normal_equations,
    tune_edmdc_features,
    validation_error,
)
from ..data import Dataset
from ..errors import ControlCheckWarning, ControlDesignError, InvalidInputError, TrainingDivergedError, TrainingWarning
from ..koopman_model import KoopmanModel
from ..standardise import Standardisation
from ..validation import validation_windows, window_rmse
from . import clock
from .budget import SCORING_S, TUNING_SHARE, Budget, holds_refit, network_share, refit_seconds_needed
from .config import TrainConfig, TrainResult
from .ensemble import train_members
from .lstsq import fit_stable_rows
from .networks import ModelConfig, to_koopman_model
from .refit import linear_growth, stable_radius
from .trainer import OnEpoch, data_horizon

# The dictionary's grid (`tune_edmdc_features`'s own), tuned on the training trajectories, or on a
# sample of them of about `TUNING_PAIRS` one-step pairs (at least `TUNING_MIN_TRAJECTORIES`
# trajectories) where there are more: a sample of a tenth took the noisy pendulum's grid from 31 to
# 4 s, but on fewer pairs the larger dictionaries overfit and lose the tuning. A second ridge costs
# a solve and a score per setting, not a fit (under 1 s on the DC motor; docs/studies/results.md,
# "The default model against its baselines").
TUNING_FEATURES = (50, 100, 200)
TUNING_LENGTH_SCALES = (0.5, 1.0, 2.0)
TUNING_RIDGES = (1e-8, 1e-5)
TUNING_PAIRS = 250_000
TUNING_MIN_TRAJECTORIES = 50
# Sizes and length scales the tuning fits again on every pair (each ridge) where it tuned on a
# sample, and scores again: the sample's pick and the next best. On the DC motor the sample ranked
# the pick of the grid over every pair second.
FINALISTS = 2
# Settings whose validation scores are within this fraction of the best are a tie, and the simplest
# of them is kept (`simplest_of_tie`): fewest features, then the smoothest (longest length scale),
# then the smaller ridge. On the noisy pendulum the grid's best scores differ by less than 0.03 %
# and the lowest moved with the noise (RLDK on it 0.0126 at 2 s with 7 separatrix misses in one
# seed, against 0.0099 and 2 on the smoother one), and of two ridges tied there the larger
# predicted 2 s ahead twice as badly (0.0244 against 0.0119); on the noise-free DC motor the
# settings that predicted better held out scored 0.086–0.32 % lower.
TUNING_TIE = 5e-4
# Where the tuning's pick lies on its grid's edge, the search steps past it (`widen_search`): a
# length scale halved or doubled (within WIDEST_LENGTH_SCALES), twice the features (up to
# MAX_FEATURES, and no more than the sample's pairs over PAIRS_PER_FEATURE), a ridge ×1000 (up to
# MAX_RIDGE); at most WIDENINGS steps, each fitting one size and length scale, so that its cost is
# counted, and under a time budget none whose size's observable-row bound (`bound_seconds`) would
# end the tuning past its share (`budget.TUNING_SHARE`). 800 features took the 8-state chain of
# benches/bench_default_plants.py to 122 s of a 60 s budget (the observable rows' bound on
# 800 × 800), so one doubling of the grid's largest is the most.
WIDENINGS = 4
WIDEST_LENGTH_SCALES = (0.0625, 16.0)
MAX_FEATURES = 400
PAIRS_PER_FEATURE = 50
MAX_RIDGE = 1e-2
# The observable rows' bound (`bound_observable_rows`) of a dictionary costs about this many dense
# eigenvalue solves of its K: 33.5 s against 0.094 s for one solve at 400 features on
# InvertedPendulum-v5's data (2-core EPYC without AVX-512), 30 times that dictionary's fit.
BOUND_EIGVALS = 360
# RLDK's learned observables beside the dictionary: 4 beat 16 there (docs/studies/training.md).
DEFAULT_OBSERVABLES = 4
# The default network's fit: ridge 1e-8, the tuning grid's smaller; ρ(K) keeps the "auto" bound, its
# stable-rows solve limited to what the budget leaves (then projected into the bound).
DEFAULT_TRAIN: dict[str, Any] = {"ridge": 1e-8}
# A pure lifted rollout counts as bounded while every state stays within this many times the
# data's own largest standardised excursion.
LIFTED_BOUND = 10.0
# Trajectories of the validation set the lifted rollouts of `control_checks` start from.
CHECK_TRAJECTORIES = 50
# Scores within this fraction of each other are ties (the rollout fit's probe acts on no less:
# rollout_fit.PROBE_GAIN). A candidate tied with the best validation score is kept instead where its
# lifted score (pure lifted rollouts over the training horizon: what a lifted MPC predicts with) is
# lower by more than this: on the DC motor's delay data (T3) the ensemble's corrected score was
# 0.6–0.7 % better and its lifted one 22–27 % worse, and its MPC broke the output bound the dictionary's
# held (docs/studies/results.md, "The default model against its baselines").
SCORE_TIE = 0.02


@dataclass
class Candidate:
    """One model the default compares: its name, the model, the seconds it took to make, and its
    settings."""

    name: str
    model: KoopmanModel | None  # None: not trained (no budget left) or its training diverged
    seconds: float
    settings: dict = field(default_factory=dict)


def control_checks(model: KoopmanModel, data: Dataset) -> dict:
    """What a controller designed on `model` relies on, checked on `data` (validation trajectories):

    - ``"stabilisable"``: LQR on its linearisation at x_eq (`design_lqr`, ``design="linearised"``,
      Q = I, R = I) exists, so (A, B) there is stabilisable;
    - ``"lifted_bounded"``: its pure lifted rollouts (z⁺ = K z + B u + c, no re-lifting: what a
      lifted MPC predicts with) from the first states of up to `CHECK_TRAJECTORIES` trajectories
      spread through `data`, under their own inputs and for their whole length, stay within
      `LIFTED_BOUND` times the data's largest standardised excursion. Where the data show an
      open-loop unstable plant (DMDc's largest real eigenvalue above 1: the cart-pole upright,
      data under a stabilising feedback), whose every good model must grow under replayed inputs,
      the rollouts are closed instead by that LQR and must stay
      within the bound so; ``"lifted_check"`` says which.

    Parameters
    ----------
    model : KoopmanModel
        The candidate.
    data : Dataset
        Validation trajectories.

    Returns
    -------
    dict
        Both flags, ``"passed"`` (both), and ``"reason"`` (why not, or "").
    """
    from ..control import design_lqr
    from ..loops import closed_loop

    reasons = []
    try:
        lqr = design_lqr(model, design="linearised", method="discrete")
        stabilisable = True
    except ControlDesignError as exc:
        lqr, stabilisable = None, False
        reasons.append(f"its linearisation at x_eq is not stabilisable ({exc})")
    x, u = data.spread_windows(min(CHECK_TRAJECTORIES, len(data)))
    mean, std = data.x_flat.mean(axis=0), data.x_flat.std(axis=0)
    scale = np.where(std > 0, std, 1.0)
    reach = LIFTED_BOUND * float(np.max(np.abs((data.x_flat - mean) / scale)))

    def excursion_of(states: np.ndarray) -> float:
        with np.errstate(all="ignore"):
            return float(np.max(np.abs((states - mean) / scale)))

    excursion = excursion_of(model.rollout(x[:, 0], u, correct=False, on_diverge="ignore"))
    lifted_check = "open loop"
    growth = open_loop_growth(data)
    if not excursion <= reach and growth > 1.0 and lqr is not None:
        # An unstable plant's model must grow under replayed inputs: what a controller needs is
        # that its prediction stays bounded under the feedback designed on it.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a diverged rollout is the check's finding, not a warning
            run = closed_loop(model, lqr, x[:, 0], u.shape[1], on_diverge="ignore")
        excursion = excursion_of(run.states)
        lifted_check = f"under its LQR (an open-loop unstable plant: DMDc's real eigenvalue {growth:.4g})"
    lifted_bounded = bool(np.isfinite(excursion) and excursion <= reach)
    if not lifted_bounded:
        reasons.append(
            f"its pure lifted rollouts ({lifted_check}) leave the data's range (standardised excursion "
            f"{excursion:.3g} > {reach:.3g})"
        )
    return {
        "stabilisable": stabilisable,
        "lifted_bounded": lifted_bounded,
        "lifted_check": lifted_check,
        "passed": stabilisable and lifted_bounded,
        "reason": "; ".join(reasons),
    }


def open_loop_growth(data: Dataset) -> float:
    """The largest real eigenvalue of DMDc's A on `data` (0 if none is positive): above 1, the data
    show a plant that diverges from where it is open loop (as `refit.linear_growth` measures it; an
    oscillating pair just outside the circle is a fitting artefact and does not count)."""
    eig = np.linalg.eigvals(fit_dmdc(data).K)
    real = eig.real[eig.imag == 0]
    return float(max(real.max(), 0.0)) if len(real) else 0.0


def tune_dictionary(
    train_set: Dataset,
    validation_set: Dataset,
    config: TrainConfig,
    x_eq: list[float] | None,
) -> Candidate:
    """The random Fourier dictionary tuned over `TUNING_FEATURES` × `TUNING_LENGTH_SCALES` ×
    `TUNING_RIDGES` on the training trajectories by the training's validation score: on a sample of
    about `TUNING_PAIRS` pairs where there are more, whose pick and next best sizes and length
    scales (`FINALISTS` in all) are then fitted on every pair with each ridge and scored again; of a
    tie of scores the simplest (`simplest_of_tie`). Where the sample's pick lies on the grid's edge
    the search steps past it first (`widen_search`; ``settings["search_path"]``). The pick, fitted
    on every pair."""
    t0 = clock.now()
    # The whole search runs in the training data's standardised frame (`koopfast.standardise`).
    frame = Standardisation.of(train_set, x_eq)
    user_train, train_set, validation_set = train_set, frame.dataset(train_set), frame.dataset(validation_set)
    share = TUNING_PAIRS / max(int(train_set.lengths.sum()), 1)
    count = min(len(train_set), max(TUNING_MIN_TRAJECTORIES, math.ceil(share * len(train_set))))
    chosen = np.sort(np.random.default_rng(config.seed).choice(len(train_set), count, replace=False))
    _, grid = tune_edmdc_features(
        train_set.subset(chosen),
        validation_set,
        "fourier",
        TUNING_FEATURES,
        TUNING_LENGTH_SCALES,
        TUNING_RIDGES,
        seed=config.seed,
        threads=config.threads,
        steps=config.validation_horizon,
    )
    sample = train_set.subset(chosen)

    def evaluate(size: int, scale: float, ridges: tuple[float, ...]) -> list[dict]:
        return tune_edmdc_features(
            sample, validation_set, "fourier", (size,), (scale,), ridges,
            seed=config.seed, threads=config.threads, steps=config.validation_horizon,
        )[1]  # fmt: skip

    budget = config.time_budget_s
    bounds: dict[int, float] = {}  # bound_seconds by lifted size, each measured once

    def may_widen(at: dict) -> bool:
        if budget is None:
            return True
        size = at["n_features"] + train_set.n_states
        bounds.setdefault(size, bound_seconds(size))
        return clock.now() - t0 + bounds[size] < TUNING_SHARE * budget

    path = widen_search(grid, evaluate, min(MAX_FEATURES, int(sample.lengths.sum()) // PAIRS_PER_FEATURE), may_widen)
    sampled = count < len(train_set)
    pick = simplest_of_tie(grid)
    # The finalists: the sample's pick and the next best sizes and length scales.
    sizes = [(pick["n_features"], pick["length_scale"])]
    for row in sorted(grid, key=lambda r: r["validation_rmse"]):
        if len(sizes) < (FINALISTS if sampled else 1) and (row["n_features"], row["length_scale"]) not in sizes:
            sizes.append((row["n_features"], row["length_scale"]))
    fits, finalists = {}, []
    for size, scale in sizes:
        t_fit = clock.now()
        model = dictionary_model(train_set, "fourier", size, scale, config.seed, frame.x_eq)
        moments = normal_equations(model, train_set, config.threads)
        fits[size, scale] = (model, moments, clock.now() - t_fit)
        for ridge in TUNING_RIDGES if sampled else ():
            solve_normal_equations(model, moments, ridge)
            score = validation_error(model, validation_set, threads=config.threads, steps=config.validation_horizon)
            finalists.append({"n_features": size, "length_scale": scale, "ridge": ridge, "validation_rmse": score})
    if finalists:
        pick = simplest_of_tie(finalists)
    model, moments, gram_s = fits[pick["n_features"], pick["length_scale"]]
    ridge = pick["ridge"]
    t_fit = clock.now()
    solve_normal_equations(model, moments, ridge)
    radii = bound_observable_rows(model, moments, ridge)
    model = frame.to_user(model, data=user_train)
    settings = {
        "n_features": model.info["n_features"],
        "length_scale": model.info["length_scale"],
        "ridge": ridge,
        "seed": config.seed,
        "tuned_on_trajectories": count,
        "spectral_radius": radii,
        "fit_s": gram_s + clock.now() - t_fit,
        "grid": grid,
        "search_path": path,
        "finalists": finalists,
    }
    return Candidate("EDMDc (tuned Fourier features)", model, clock.now() - t0, settings)


def _report(config: TrainConfig, line: str) -> None:
    """One line of `train_default`'s progress (which candidate it is on, what it kept), where
    ``config.progress`` asks for progress; beside the training's bars, not through them."""
    if config.progress:
        from tqdm.auto import tqdm

        tqdm.write(f"train_default: {line}", file=sys.stderr)


def bound_seconds(size: int) -> float:
    """The expected seconds of `bound_observable_rows` on a dictionary whose K is `size` square:
    `BOUND_EIGVALS` times one eigenvalue solve of that size, timed on the training clock."""
    k = torch.randn(size, size, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    t0 = clock.now()
    torch.linalg.eigvals(k)
    return BOUND_EIGVALS * (clock.now() - t0)


def widen_search(grid: list[dict], evaluate, max_features: int, may_widen=lambda at: True) -> list[dict]:
    """Steps the dictionary search past its grid's edge while its pick lies there (`WIDENINGS`).

    Parameters
    ----------
    grid : list of dict
        The tuning rows so far (`tune_edmdc_features`' grid); the new rows are appended.
    evaluate : callable
        ``evaluate(n_features, length_scale, ridges)`` gives the rows of one size and length scale
        with each of `ridges`.
    max_features : int
        The most features the data support.
    may_widen : callable, optional
        ``may_widen(at)``, asked before each step with its setting (``n_features``,
        ``length_scale``, ``ridge``): False skips that step (the budget's share would not hold it).

    Returns
    -------
    list of dict
        The path taken: per step, which setting was widened, to what, and the best score there.
    """
    path: list[dict] = []
    low, high = WIDEST_LENGTH_SCALES
    while len(path) < WIDENINGS:
        pick = simplest_of_tie(grid)
        sizes, scales, ridges = (sorted({r[k] for r in grid}) for k in ("n_features", "length_scale", "ridge"))
        steps = []
        if pick["length_scale"] == scales[0] and scales[0] / 2 >= low:
            steps.append(("length_scale", scales[0] / 2))
        if pick["length_scale"] == scales[-1] and scales[-1] * 2 <= high:
            steps.append(("length_scale", scales[-1] * 2))
        if pick["n_features"] == sizes[-1] and sizes[-1] * 2 <= max_features:
            steps.append(("n_features", sizes[-1] * 2))
        if pick["ridge"] == ridges[-1] and ridges[-1] * 1e3 <= MAX_RIDGE:
            steps.append(("ridge", ridges[-1] * 1e3))
        if not steps:
            break
        taken = len(path)
        for name, value in steps[: WIDENINGS - len(path)]:
            at = {**pick, name: value}
            if not may_widen(at):
                continue
            rows = evaluate(at["n_features"], at["length_scale"], (value,) if name == "ridge" else tuple(ridges))
            grid.extend(rows)
            path.append({"widened": name, "to": value, "best_there": min(r["validation_rmse"] for r in rows)})
        if len(path) == taken:
            break
    return path


def simplest_of_tie(rows: list[dict]) -> dict:
    """Of the dictionary settings `rows` (each with ``"n_features"``, ``"length_scale"``,
    ``"ridge"`` and ``"validation_rmse"``), the simplest of those within `TUNING_TIE` of the
    lowest score: fewest features, then the longest length scale, then the smaller ridge.

    Parameters
    ----------
    rows : list of dict
        Tuning rows (`tune_edmdc_features`' grid), non-empty.

    Returns
    -------
    dict
        The row kept.
    """
    lowest = min(r["validation_rmse"] for r in rows)
    tied = [r for r in rows if r["validation_rmse"] <= (1 + TUNING_TIE) * lowest]
    return min(tied, key=lambda r: (r["n_features"], -r["length_scale"], r["ridge"]))


def bound_observable_rows(model: KoopmanModel, moments: Moments, ridge: float) -> dict:
    """Moves the observable rows of the dictionary `model` (fitted on the normal equations'
    `moments` with `ridge`, `solve_normal_equations`) so that ρ(K) keeps the refit's ``"auto"``
    bound (`stable_radius`: 0.999, or the data's real linear growth), as RLDK's refit does: its
    state rows, all a corrected rollout reads, are unchanged, and its pure lifted rollouts stop
    growing. One penalty run of
    `fit_stable_rows`, then its projection into the bound. Returns ρ before and after and the bound."""
    n, p = model.n_states, model.n_lifted
    g, r = torch.from_numpy(regularised(moments.gram, ridge)), torch.from_numpy(moments.cross)
    bound = stable_radius("auto", linear_growth(g, r, n, p))
    assert bound is not None  # "auto" is always a number
    before = float(np.abs(np.linalg.eigvals(model.K)).max())
    if before > bound:
        state_rows = torch.from_numpy(np.concatenate([model.K[:n], model.B[:n]], axis=1).T.copy())
        theta = fit_stable_rows(g, r, n_fixed=n, radius=bound, fixed=state_rows, time_limit_s=0.0).numpy()
        model.K, model.B = theta.T[:, :p].copy(), theta.T[:, p:].copy()
        model.c[n:] = intercept(model, moments)[n:]
    return {"before": before, "after": float(np.abs(np.linalg.eigvals(model.K)).max()), "bound": bound}


def choose(rows: list[dict], among: list[int]) -> int:
    """The candidate to keep: of `among` (indices into `rows`, each with ``"validation_score"`` and
    ``"lifted_score"``), the lowest validation score, unless some within `SCORE_TIE` of it have a
    lifted score lower than its own by more than `SCORE_TIE`; then the lowest lifted score of those.

    Parameters
    ----------
    rows : list of dict
        The candidates' records.
    among : list of int
        The ones that may be kept (non-empty).

    Returns
    -------
    int
        The index of the one kept.
    """
    best = min(among, key=lambda i: rows[i]["validation_score"])
    tied = [
        i
        for i in among
        if rows[i]["validation_score"] <= (1 + SCORE_TIE) * rows[best]["validation_score"]
        and rows[i]["lifted_score"] * (1 + SCORE_TIE) < rows[best]["lifted_score"]
    ]
    return min(tied, key=lambda i: rows[i]["lifted_score"]) if tied else best


def default_model_config(train_set: Dataset, dictionary: dict, x_eq: list[float] | None = None) -> ModelConfig:
    """The default RLDK of `train_set`'s sizes on the tuned `dictionary` (`tune_dictionary`'s
    settings): the default 64×64 tanh network with `DEFAULT_OBSERVABLES` learned observables."""
    return ModelConfig(
        n_states=train_set.n_states,
        n_inputs=train_set.n_inputs,
        n_observables=DEFAULT_OBSERVABLES,
        x_eq=x_eq,
        fourier_features=dictionary["n_features"],
        fourier_length_scale=dictionary["length_scale"],
        fourier_seed=dictionary["seed"],
    )


def network_fit_seconds(dictionary: dict, net_config: ModelConfig, members: int) -> float:
    """The seconds of a least-squares fit on every pair of a network's lifting, from the tuned
    dictionary's (``dictionary["fit_s"]`` of ``dictionary["n_features"]`` features): the normal
    equations cost the square of the lifted size, and the network ensemble has no dictionary (a
    400-feature one had kept it untrained on the 8-state chain of benches/bench_default_plants.py).

    Parameters
    ----------
    dictionary : dict
        `tune_dictionary`'s settings.
    net_config : ModelConfig
        The network.
    members : int
        Its members.

    Returns
    -------
    float
    """
    n = net_config.n_states
    lifted = n + members * net_config.n_observables + net_config.fourier_features
    return dictionary["fit_s"] * (lifted / (n + dictionary["n_features"])) ** 2


def _train_network(
    name: str,
    net_config: ModelConfig,
    cfg: TrainConfig,
    members: int,
    train_set: Dataset,
    validation_set: Dataset,
    fit_s: float,
    on_epoch: OnEpoch | None,
) -> tuple[Candidate, TrainResult]:
    """One network of the default, trained on `cfg`'s budget where that holds its final refit and
    a few batches (`refit_seconds_needed` from the dictionary's fit `fit_s`); otherwise, or where
    its training diverges, a candidate without a model that says why."""
    t0 = clock.now()
    settings = {"model_config": net_config.to_dict(), "members": members}
    needed = refit_seconds_needed(fit_s)
    horizon = data_horizon(cfg.horizon, train_set.lengths)
    if not holds_refit(cfg.time_budget_s, fit_s):
        # Trained anyway it would overrun the budget by its refit.
        reason = (
            f"not trained: {cfg.time_budget_s:.1f} s of the budget were left, less than the {needed:.1f} s "
            "its final refit and a few batches need"
        )
        return Candidate(name, None, 0.0, {**settings, "not_made": reason}), TrainResult(
            stop_reason=reason, horizon=horizon
        )
    try:
        net, result = train_members(members, net_config, train_set, validation_set, cfg, on_epoch)
    except TrainingDivergedError as exc:
        # The baselines stand without it; the user hears why.
        warnings.warn(f"train_default: {name} was given up, the other candidates stand: {exc}", TrainingWarning, 3)
        return Candidate(name, None, clock.now() - t0, {**settings, "not_made": str(exc)}), TrainResult(
            stop_reason=str(exc), horizon=horizon
        )
    settings["train_config"] = cfg.to_dict()
    return Candidate(name, to_koopman_model(net, train_set.dt, data=train_set), clock.now() - t0, settings), result


def train_default(
    train_set: Dataset,
    validation_set: Dataset,
    config: TrainConfig | None = None,
    *,
    model_config: ModelConfig | None = None,
    members: int = 1,
    on_epoch: OnEpoch | None = None,
) -> tuple[KoopmanModel, TrainResult]:
    """The default model of `train_set`: the best of DMDc, EDMDc on a tuned random Fourier
    dictionary, RLDK on that dictionary and the network ensemble (``ModelConfig()``, two members),
    by the training's validation score, among those that pass `control_checks`. A candidate within
    `SCORE_TIE` (2 %) of the best score is kept instead where its lifted score, the RMSE of pure
    lifted rollouts over the training horizon (what a lifted MPC predicts with), is lower by more
    than that.

    Parameters
    ----------
    train_set, validation_set : Dataset
        The user's training and validation trajectories (e.g. ``data.split()``).
    config : TrainConfig, optional
        The networks' training settings (default `TrainConfig()`; the RLDK on the dictionary with
        `DEFAULT_TRAIN` on top). ``time_budget_s`` is the whole default's, its shares set at the
        start (`budget.network_share`): the dictionary's tuning and the least-squares fits have
        ``budget.TUNING_SHARE`` of it, ``budget.SCORING_S`` is kept for the scoring, and the
        networks share the rest equally, each less only where the stages before it overran theirs,
        so that on a slower CPU the networks keep their time. A network is trained where its share
        holds its final refit and a few batches (``budget.refit_seconds_needed``); otherwise it is
        not, the record says why, and its share goes to the next network.
    model_config : ModelConfig, optional
        The one RLDK to train instead of the two networks (e.g. a network of your own); it is
        trained with `config` as given.
    members : int
        Members of `model_config`'s ensemble (`train_model`).
    on_epoch : callable, optional
        Called after each of the networks' epochs, as `train`'s.

    Returns
    -------
    model : KoopmanModel
        The model kept. Its ``info["default"]`` records every candidate (name, validation and
        lifted scores, control checks, seconds, settings) and the one kept.
    result : TrainResult
        The training record of the network kept (of the first network where a baseline is
        kept), with ``candidates`` and ``kept`` as in the model's info.

    Raises
    ------
    InvalidInputError
        A `model_config` that is not an RLDK or whose sizes differ from the data's.

    Warns
    -----
    ControlCheckWarning
        Where no candidate passes `control_checks`: the best-scoring one is kept all the same.
    """
    base = config or TrainConfig()
    budget = Budget(base.time_budget_s)
    if model_config is not None and (
        model_config.kind != "rldk"
        or (model_config.n_states, model_config.n_inputs) != (train_set.n_states, train_set.n_inputs)
    ):
        raise InvalidInputError(
            f"model_config: expected an RLDK of {train_set.n_states} states and {train_set.n_inputs} inputs "
            f"(the data's), got kind {model_config.kind!r} of {model_config.n_states} and {model_config.n_inputs}"
        )
    x_eq = None if model_config is None else model_config.x_eq
    t0 = clock.now()
    dmdc = Candidate("DMDc", fit_dmdc(train_set), clock.now() - t0)
    _report(base, f"DMDc fitted ({dmdc.seconds:.1f} s); tuning the Fourier dictionary")
    dictionary = tune_dictionary(train_set, validation_set, base, x_eq)
    picked = dictionary.settings
    _report(
        base,
        f"dictionary tuned ({dictionary.seconds:.1f} s): {picked['n_features']} features, "
        f"length scale {picked['length_scale']:g}, ridge {picked['ridge']:g}",
    )
    if model_config is None:
        # RLDK on the dictionary, and the network ensemble without one: on noise-free simulator data
        # (InvertedPendulum-v5, the cart-pole's feedback episodes) the second predicts and controls
        # better, on the noisy pendulum the first (docs/models_default.md).
        networks = [
            ("RLDK", default_model_config(train_set, dictionary.settings, x_eq), replace(base, **DEFAULT_TRAIN), 1),
            ("RLDK ensemble", ModelConfig(n_states=train_set.n_states, n_inputs=train_set.n_inputs, x_eq=x_eq),
             base, DEFAULT_MEMBERS),
        ]  # fmt: skip
    else:
        networks = [("RLDK", model_config, config or TrainConfig.for_kind("rldk"), members)]
    results: dict[str, TrainResult] = {}
    rldks = []
    fixed_share = network_share(budget, len(networks))
    handed_on = 0.0  # the share of a network too short for its refit, for the next one
    for i, (name, net_config, cfg, count) in enumerate(networks):
        if fixed_share is not None:
            # Its share set at the start, or less where the stages before overran theirs.
            left = budget.share(len(networks) - i, keep=SCORING_S)
            assert left is not None  # a limited budget
            cfg = replace(cfg, time_budget_s=min(fixed_share + handed_on, left))
        seconds = "" if cfg.time_budget_s is None else f" ({cfg.time_budget_s:.1f} s)"
        _report(base, f"training {name}{seconds}, candidate {i + 3} of {len(networks) + 2}")
        fit_s = network_fit_seconds(dictionary.settings, net_config, count)
        candidate, results[name] = _train_network(
            name, net_config, cfg, count, train_set, validation_set, fit_s, on_epoch
        )
        handed_on = 0.0 if holds_refit(cfg.time_budget_s, fit_s) else cfg.time_budget_s or 0.0
        rldks.append(candidate)
    candidates = [dmdc, dictionary, *rldks]

    # One score for all: the same windows, each state scaled by the training data's σ (DMDc's own
    # model has none).
    std = train_set.x_flat.std(axis=0)
    scale = np.where(std > 0, std, 1.0)
    first = results[networks[0][0]]
    windows = validation_windows(validation_set, base.validation_trajectories, first.horizon, base.validation_horizon)
    # The lifted score's windows: the training horizon, one after another.
    lifted_windows = validation_windows(
        validation_set, base.validation_trajectories, first.horizon, first.horizon, stride=first.horizon
    )
    threads = torch.get_num_threads()
    rows: list[dict[str, Any]] = []
    for c in candidates:
        if c.model is None:
            score = lifted = math.inf
            reason = c.settings["not_made"]
            checks = {"stabilisable": False, "lifted_bounded": False, "passed": False, "reason": reason}
        else:
            score = window_rmse(c.model, *windows, threads, scale=scale)
            lifted = window_rmse(c.model, *lifted_windows, threads, scale=scale, correct=False)
            checks = control_checks(c.model, validation_set)
        rows.append(
            {
                "name": c.name,
                "kind": "rldk" if c.model is None else c.model.kind,
                "validation_score": score,
                "lifted_score": lifted,
                "checks": checks,
                "seconds": c.seconds,
                "settings": {k: v for k, v in c.settings.items() if k != "grid"},
            }
        )
    passing = [i for i, r in enumerate(rows) if r["checks"]["passed"] and math.isfinite(r["validation_score"])]
    if not passing:
        warnings.warn(
            "no candidate passes the control checks ("
            + "; ".join(f"{r['name']}: {r['checks']['reason']}" for r in rows)
            + "); the best-scoring one is kept",
            ControlCheckWarning,
            stacklevel=2,
        )
        passing = [i for i, c in enumerate(candidates) if c.model is not None]
    best = choose(rows, passing)
    kept = candidates[best]
    scores = ", ".join(f"{r['name']} {r['validation_score']:.4g}" for r in rows)
    _report(base, f"kept {kept.name} (validation scores: {scores})")
    # The training record of the network kept, else of the first network.
    result = results.get(kept.name, first)
    record = {"candidates": rows, "kept": kept.name, "dictionary_grid": dictionary.settings["grid"]}
    model = kept.model
    assert model is not None  # a candidate without a model scores inf and fails its checks
    model.info = {**model.info, "train_config": base.to_dict(), "default": record}
    result.candidates, result.kept = rows, kept.name
    result.candidate_models = {c.name: c.model for c in candidates if c.model is not None}
    result.wall_time_s = budget.elapsed()
    return model, result
