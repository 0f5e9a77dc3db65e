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

import numpy as np

from ._core import InvalidInputError
from ._types import ArrayLike, RolloutModel, System
from .koopman_model import KoopmanModel
from .simulate import simulate
from .systems import default_names, protocol


def capped(err: np.ndarray, cap: float = 1e6) -> np.ndarray:
    """Errors with NaN/inf (a diverged rollout) and anything beyond ±cap counted as ±cap."""
    return np.clip(np.nan_to_num(err, nan=cap, posinf=cap, neginf=-cap), -cap, cap)


def _rmse(err: np.ndarray, names: list[str]) -> dict:
    out = {"pooled": float(np.sqrt(np.mean(err**2))) if err.size else float("nan")}
    for s, name in enumerate(names):
        out[name] = float(np.sqrt(np.mean(err[..., s] ** 2))) if err.size else float("nan")
    return out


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


def evaluate(
    model: RolloutModel,
    system: System,
    trajectories: dict | None = None,
    horizons_s=(1.0, 2.0, 5.0, 10.0),
    rollouts=None,
    one_step: bool = True,
    predictions: dict | None = None,
) -> dict:
    """Accuracy of `model` on `trajectories` (default: `fresh_trajectories(system)` at the model's dt).

    `rollouts`: the (input name, mode) pairs to score, mode "corrected" or "lifted" (default: every
    input in both modes). `one_step`: also the one-step RMSE on the random-input trajectories.
    `predictions`: {(input name, mode): states} of this model, scored instead of rolled out again."""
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
    result: dict = {"inputs": {}}
    for label, mode in pairs:
        truth = tr["truth"][label]
        over = _outside(truth, separatrix)
        entry = result["inputs"].setdefault(label, {"n_bounded": int((~over).sum()), "n_over_the_top": int(over.sum())})
        pred = predictions.get((label, mode))
        if pred is None:
            pred = model.rollout(tr["x0"], tr["u"][label], correct=MODES[mode], on_diverge="ignore")
        err = capped(pred - truth)
        entry[mode] = {}
        for subset, mask in (("bounded", ~over), ("over_the_top", over), ("all", np.ones_like(over))):
            rows = {}
            for h in horizons_s:
                k = int(round(h / model.dt))
                rows[f"{h:g}s"] = _rmse(err[mask, 1 : k + 1], names)
            entry[mode][subset] = rows
        if separatrix is not None:
            missed = ~over & _outside(pred, separatrix)
            entry[mode]["separatrix_misses"] = int(missed.sum())
            entry[mode]["rest"] = _rmse(err[~over & ~missed, 1:], names)
    if one_step:
        random_u = next(k for k in tr["u"] if k != "u=0")
        truth, u = tr["truth"][random_u], tr["u"][random_u]
        bounded = ~_outside(truth, separatrix)
        xk = truth[bounded, :-1].reshape(-1, system.n_states)
        uk = u[bounded].reshape(-1, 1, system.n_inputs)
        one = model.rollout(xk, uk, correct=True, on_diverge="ignore")[:, 1] - truth[bounded, 1:].reshape(
            -1, system.n_states
        )
        result["one_step"] = _rmse(capped(one), names)
    return result
