"""Prediction accuracy of any model that rolls out, on fresh, noise-free test trajectories.

`fresh_trajectories` draws `n_starts` fresh x0 ~ U(x0_low, x0_high) (the system's protocol box) and
simulates the noise-free truth for `n_steps` steps with u = 0 and with u uniform in the protocol's
input range; `evaluate` predicts them with the corrected and the pure lifted rollout. ``rmse[h]``
is the RMSE over all predicted steps in (0, h] (so "10 s" is the trajectory RMSE over the whole
10 s), pooled over states and per named state. One-step RMSE: each true state of the u-random
trajectories mapped one step ahead.

A protocol may name a separatrix, ``{"state": s, "bound": b}`` (the pendulum's: |θ| = π, over the
top). Trajectories whose truth ever has |x_s| > b are then reported apart from the bounded ones,
``separatrix_misses`` counts the bounded starts a model sends past it (per mode and input), and
``rest`` is the RMSE over the whole trajectory of the bounded starts the model keeps bounded (the
few starts near the separatrix can dominate the long-horizon RMSE of the bounded ones).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._core import InvalidInputError
from ._types import ArrayLike, RolloutModel, System
from .koopman_model import KoopmanModel
from .simulate import simulate
from .systems import default_names, protocol


def capped(err: np.ndarray, cap: float = 1e6) -> np.ndarray:
    """Errors with NaN/inf (a diverged rollout) and anything beyond ±cap counted as ±cap."""
    return np.clip(np.nan_to_num(err, nan=cap, posinf=cap, neginf=-cap), -cap, cap)


@dataclass(frozen=True)
class RMSE:
    """An RMSE pooled over the states (`pooled`) and per named state (`states`); NaN where
    nothing was scored."""

    pooled: float
    states: dict[str, float]

    def to_dict(self) -> dict:
        """``{"pooled": …, state name: …}``, as ``results.json`` holds it."""
        return {"pooled": self.pooled, **self.states}


@dataclass(frozen=True)
class RolloutScore:
    """One rollout mode's errors on one input's trajectories: by horizon label (``"2s"``) on the
    bounded trajectories, those over the top and all; with a separatrix, the bounded starts the
    rollout sends past it and the whole-trajectory RMSE of the rest."""

    bounded: dict[str, RMSE]
    over_the_top: dict[str, RMSE]
    all: dict[str, RMSE]
    separatrix_misses: int | None = None
    rest: RMSE | None = None

    def to_dict(self) -> dict:
        """The nested form of ``results.json``."""
        out: dict = {subset: {h: e.to_dict() for h, e in getattr(self, subset).items()} for subset in SUBSETS}
        if self.rest is not None:
            out.update(separatrix_misses=self.separatrix_misses, rest=self.rest.to_dict())
        return out


@dataclass(frozen=True)
class InputScore:
    """The scores on one input's trajectories: how many stay bounded (or go over the top), and
    each scored rollout mode's (None where not scored)."""

    n_bounded: int
    n_over_the_top: int
    corrected: RolloutScore | None = None
    lifted: RolloutScore | None = None

    def mode(self, name: str) -> RolloutScore:
        """The scores of rollout mode `name` ("corrected" or "lifted").

        Raises
        ------
        KeyError
            Where that mode was not scored.
        """
        score = getattr(self, name) if name in MODES else None
        if score is None:
            raise KeyError(f"mode: {name!r} was not scored on this input")
        return score

    def to_dict(self) -> dict:
        """The nested form of ``results.json``."""
        out: dict = {"n_bounded": self.n_bounded, "n_over_the_top": self.n_over_the_top}
        return out | {m: s.to_dict() for m in MODES if (s := getattr(self, m)) is not None}


@dataclass(frozen=True)
class Evaluation:
    """What `evaluate` measured: the scores per input name (``"u=0"``, the random input) and the
    one-step RMSE (None where not asked for)."""

    inputs: dict[str, InputScore] = field(default_factory=dict)
    one_step: RMSE | None = None

    def rmse(self, inputs: str, mode: str = "corrected", horizon_s: float = 10.0, subset: str = "bounded") -> float:
        """The pooled RMSE of rollout `mode` on input `inputs` over (0, `horizon_s`] of the
        trajectories of `subset` ("bounded", "over_the_top" or "all").

        Raises
        ------
        KeyError
            Where that input, mode or horizon was not scored.
        """
        return getattr(self.inputs[inputs].mode(mode), subset)[f"{horizon_s:g}s"].pooled

    def to_dict(self) -> dict:
        """The nested form of ``results.json`` and of ``koopfast evaluate --out``."""
        out: dict = {"inputs": {label: score.to_dict() for label, score in self.inputs.items()}}
        if self.one_step is not None:
            out["one_step"] = self.one_step.to_dict()
        return out


def _rmse(err: np.ndarray, names: list[str]) -> RMSE:
    pooled = float(np.sqrt(np.mean(err**2))) if err.size else float("nan")
    return RMSE(pooled, {name: float(np.sqrt(np.mean(err[..., s] ** 2))) if err.size else float("nan")
                         for s, name in enumerate(names)})  # fmt: skip


def fresh_trajectories(
    system: System,
    n_starts: int = 100,
    n_steps=1000,
    dt: float = 0.01,
    seed=2024,
    x0_low: ArrayLike | None = None,
    x0_high: ArrayLike | None = None,
) -> dict:
    """Fresh starts and noise-free truths: {"x0", "u": {name: u}, "truth": {name: x}}. Starts are
    uniform in the system's protocol box (unless given), inputs zero and uniform in its input range."""
    rng = np.random.default_rng(seed)
    box = protocol(system)
    lo, hi = box["x0_low"] if x0_low is None else x0_low, box["x0_high"] if x0_high is None else x0_high
    x0 = rng.uniform(np.asarray(lo, float), np.asarray(hi, float), (n_starts, system.n_states))
    u_lo, u_hi = box["u_low"], box["u_high"]
    inputs = {
        "u=0": np.zeros((n_starts, n_steps, system.n_inputs)),
        f"u~U({u_lo:g},{u_hi:g})": rng.uniform(u_lo, u_hi, (n_starts, n_steps, system.n_inputs)),
    }
    return {"x0": x0, "u": inputs, "truth": {k: simulate(system, x0, u, dt) for k, u in inputs.items()}}


def _outside(x: np.ndarray, separatrix: dict | None) -> np.ndarray:
    """Per trajectory of x (batch, steps, n): whether it ever leaves the separatrix's bound (or is
    non-finite there); all False without a separatrix."""
    if separatrix is None:
        return np.zeros(len(x), bool)
    return np.any(~(np.abs(x[..., int(separatrix["state"])]) <= float(separatrix["bound"])), axis=1)


MODES = {"corrected": True, "lifted": False}
SUBSETS = ("bounded", "over_the_top", "all")


def evaluate(
    model: RolloutModel,
    system: System,
    trajectories: dict | None = None,
    horizons_s=(1.0, 2.0, 5.0, 10.0),
    rollouts=None,
    one_step: bool = True,
    predictions: dict | None = None,
) -> Evaluation:
    """Accuracy of `model` on `trajectories` (default: `fresh_trajectories(system)` at the model's dt).

    Parameters
    ----------
    model : KoopmanModel or any model with ``rollout`` and ``dt``
        The model scored.
    system : System
        The plant the truths come from (a `KoopmanModel` must record it as its plant).
    trajectories : dict, optional
        `fresh_trajectories`' starts and truths.
    horizons_s : sequence of float
        The horizons h scored: the RMSE over the steps in (0, h].
    rollouts : list of (str, str), optional
        The (input name, mode) pairs to score, mode "corrected" or "lifted" (default: every input in
        both modes).
    one_step : bool
        Also the one-step RMSE on the random-input trajectories.
    predictions : dict, optional
        ``{(input name, mode): states}`` of this model, scored instead of rolled out again.

    Returns
    -------
    Evaluation
        The scores; ``Evaluation.to_dict()`` is the nested form the result files hold.

    Raises
    ------
    InvalidInputError
        An unknown input or mode in `rollouts`, or a `KoopmanModel` trained on another plant.
    """
    if isinstance(model, KoopmanModel):  # it records its plant; a numpy EDMDc model does not
        model.check_plant(system)
    separatrix = protocol(system).get("separatrix")
    tr = trajectories or fresh_trajectories(system, dt=model.dt)
    pairs = [(label, mode) for label in tr["u"] for mode in MODES] if rollouts is None else list(map(tuple, rollouts))
    bad = [pair for pair in pairs if len(pair) != 2 or pair[0] not in tr["u"] or pair[1] not in MODES]
    if bad:
        raise InvalidInputError(
            f"rollouts: expected (input, mode) pairs with an input among {list(tr['u'])} and a mode among "
            f"{list(MODES)}, got {bad}"
        )
    predictions = {} if predictions is None else predictions
    # The names the model records with its system, else the system's own.
    names = (
        model.state_names
        if isinstance(model, KoopmanModel) and model.system is not None
        else default_names(system, system.n_states, system.n_inputs)[0]
    )
    scores: dict[str, dict[str, RolloutScore]] = {}
    for label, mode in pairs:
        truth = tr["truth"][label]
        over = _outside(truth, separatrix)
        pred = predictions.get((label, mode))
        if pred is None:
            pred = model.rollout(tr["x0"], tr["u"][label], correct=MODES[mode], on_diverge="ignore")
        err = capped(pred - truth)
        by_subset = {
            subset: {f"{h:g}s": _rmse(err[mask, 1 : int(round(h / model.dt)) + 1], names) for h in horizons_s}
            for subset, mask in zip(SUBSETS, (~over, over, np.ones_like(over)))
        }
        misses, rest = None, None
        if separatrix is not None:
            missed = ~over & _outside(pred, separatrix)
            misses, rest = int(missed.sum()), _rmse(err[~over & ~missed, 1:], names)
        scores.setdefault(label, {})[mode] = RolloutScore(**by_subset, separatrix_misses=misses, rest=rest)
    inputs = {}
    for label, modes in scores.items():
        over = _outside(tr["truth"][label], separatrix)
        inputs[label] = InputScore(int((~over).sum()), int(over.sum()), **modes)
    one_step_rmse = None
    if one_step:
        random_u = next(k for k in tr["u"] if k != "u=0")
        truth, u = tr["truth"][random_u], tr["u"][random_u]
        bounded = ~_outside(truth, separatrix)
        xk = truth[bounded, :-1].reshape(-1, system.n_states)
        uk = u[bounded].reshape(-1, 1, system.n_inputs)
        one = model.rollout(xk, uk, correct=True, on_diverge="ignore")[:, 1] - truth[bounded, 1:].reshape(
            -1, system.n_states
        )
        one_step_rmse = _rmse(capped(one), names)
    return Evaluation(inputs, one_step_rmse)
