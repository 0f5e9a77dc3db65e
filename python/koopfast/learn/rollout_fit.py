"""The final fit of an RLDK's state rows of [K B] on multi-step corrected rollouts
(`TrainConfig.rollout_fit_iterations`).

The per-batch and final least squares fit [K B] on one-step pairs. A corrected rollout reads only
K's and B's state rows (it re-lifts the rest away), so those rows can instead be fitted on what the
model is scored on: the error of corrected rollouts over the training horizon, with the lifting
held fixed. It is kept only where it lowers the validation score, and (`refit`) where it does not
push ρ(K) further past the spectral-radius bound than the least-squares rows. On noise-free data (a
simulator: MuJoCo's InvertedPendulum-v5) it nearly halves the 0.48 s error of one-step least
squares; on the noisy pendulum it barely moves the loss and is not kept (docs/training.md, "A
rollout fit of the state rows").

``rollout_fit_iterations="auto"`` (the default) decides by a probe half-way through training: a
short fit (`PROBE_ITERATIONS` on `PROBE_WINDOWS` windows of at most `PROBE_STEPS` steps) of the
model's least-squares rows. Only where it lowers the validation score by `PROBE_GAIN` or more does
the fit run, with `AUTO_ITERATIONS` and at most `budget.ROLLOUT_FIT_SHARE` of the time budget. On the noisy
pendulum the probe moved the score by +0.4 % (`benches/bench_rollout_fit.py`), on
InvertedPendulum-v5 by −11 % to −13 % (`benches/bench_gym_levers.py`, the gym example).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ..data import Dataset
from ..validation import window_rmse
from . import clock
from .budget import Budget
from .networks import KoopmanNet, to_koopman_model
from .windows import WindowSampler, masked_mean

# L-BFGS iterations per call of its `step`; the time limit is checked before each call.
_CHUNK = 5
# rollout_fit_iterations="auto": the probe, the gain that turns the fit on, and the fit it turns on.
PROBE_WINDOWS, PROBE_STEPS, PROBE_ITERATIONS, PROBE_GAIN = 500, 10, 5, 0.02
AUTO_ITERATIONS = 30


@dataclass
class Probe:
    """What `refit.probe_rollout_fit` needs: short training windows (x, u, valid) and the trajectories
    (with the ridge) on which the model's least-squares rows are fitted for it."""

    windows: tuple
    refit_sample: Dataset
    ridge: float


@dataclass
class RolloutFit:
    """What the rollout fit is asked to do, and (`outcome`) what it did.

    `windows`: training windows (x, u, valid) as `WindowSampler.sample` returns them; `validation`:
    the validation windows (x, u) of `window_rmse`, which decide whether the fit is kept;
    `time_limit_s`: an L-BFGS call starts only where it is expected to end within that many seconds;
    `probe`: "auto", whose probe has yet to decide whether the fit runs (`refit.probe_rollout_fit`);
    `max_seconds`: a bound on `time_limit_s` (`limit`), "auto"'s share of a time budget."""

    windows: tuple
    validation: tuple[np.ndarray, np.ndarray]
    iterations: int
    dt: float
    time_limit_s: float | None = None
    outcome: dict = field(default_factory=dict)
    probe: Probe | None = None
    max_seconds: float | None = None

    def limit(self, seconds: float) -> None:
        """Sets the time limit to `seconds` (at least 0), within `max_seconds`."""
        self.time_limit_s = max(min(seconds, math.inf if self.max_seconds is None else self.max_seconds), 0.0)

    @classmethod
    def sample(
        cls, sampler: WindowSampler, count: int, rng: np.random.Generator, validation, iterations: int, dt: float
    ) -> RolloutFit:
        """A fit on `count` windows drawn from `sampler` (float64) by `rng`."""
        return cls(sampler.sample(count, rng), validation, iterations, dt)

    @classmethod
    def for_training(cls, cfg, kind: str, train_set: Dataset, horizon: int, validation) -> RolloutFit | None:
        """The fit `cfg` (a `TrainConfig`) asks for after training a model of `kind` on `train_set`
        with `horizon`, None if none ("auto": none where the fit does not apply, a model other than an
        RLDK with a least-squares refit).
        Its windows are float64 and have their own draws (seeded by ``cfg.seed``), so the training
        batches are the same with or without it."""
        auto = cfg.rollout_fit_iterations == "auto"
        if auto and (kind != "rldk" or cfg.operator != "lstsq"):
            return None
        if not cfg.rollout_fit_iterations:
            return None
        device, rng = torch.device(cfg.device), np.random.default_rng(cfg.seed)
        sampler = WindowSampler(train_set, horizon, device, torch.float64)
        iterations = AUTO_ITERATIONS if auto else cfg.rollout_fit_iterations
        fit = cls.sample(sampler, cfg.rollout_fit_windows, rng, validation, iterations, train_set.dt)
        if auto:
            short = WindowSampler(train_set, min(PROBE_STEPS, horizon), device, torch.float64)
            refit_sample = train_set.subset(np.arange(min(cfg.refit_trajectories, len(train_set))))
            fit.probe = Probe(short.sample(PROBE_WINDOWS, rng), refit_sample, cfg.ridge)
        return fit

    @property
    def declined(self) -> bool:
        """Whether the "auto" probe turned the fit down."""
        return self.outcome.get("ran") is False

    def decline(self, probe_outcome: dict) -> None:
        """Records that the probe turned the fit down."""
        self.probe = None
        self.outcome = {"probe": probe_outcome, "ran": False, "kept": False, "iterations": 0}


def _loss(model: KoopmanNet, windows: tuple, K: torch.Tensor, B: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Mean squared error (states scaled by σ) of the corrected rollouts of `windows` under state rows K, B."""
    x, u, valid = windows
    xk, predicted = x[:, 0], []
    for k in range(u.shape[1]):
        xk = model.project(model.lift(xk, offset) @ K.T + u[:, k] @ B.T)
        predicted.append(xk)
    return masked_mean(((torch.stack(predicted, dim=1) - x[:, 1:]) / model.norm_std) ** 2, valid)


def seconds(model: KoopmanNet, fit: RolloutFit) -> float:
    """The time `fit_state_rows` would take, measured on this machine: one loss and gradient on the
    fit's windows, times the evaluations of its iterations (about 1.2 each, one more per L-BFGS call)."""
    model = copy.deepcopy(model).double()  # the fit runs in float64, whatever the training precision
    n = model.n_read_by_correction
    K = model.K[:n].detach().clone().requires_grad_(True)
    t = clock.now()
    _loss(model, fit.windows, K, model.B[:n], model.lift_offset().detach()).backward()
    evaluations = 1.2 * fit.iterations + fit.iterations / _CHUNK + 2
    return (clock.now() - t) * evaluations


def probe_seconds(model: KoopmanNet, fit: RolloutFit) -> float:
    """The time of the "auto" probe's L-BFGS run on `fit`'s probe windows (`seconds`); its
    least-squares fit and its two validation scores come on top."""
    assert fit.probe is not None  # only a pending probe is timed
    return seconds(model, replace(fit, windows=fit.probe.windows, iterations=PROBE_ITERATIONS, probe=None))


def fit_state_rows(model: KoopmanNet, fit: RolloutFit) -> torch.Tensor | None:
    """The state rows of [K B] (n, p + m) refitted from the model's on `fit`'s windows, or None
    where they do not lower the validation score; the network is not changed, and `fit.outcome`
    records the scores, the iterations run and the seconds."""
    budget = Budget(fit.time_limit_s)
    n = model.n_read_by_correction
    engine = to_koopman_model(model, fit.dt)
    before = window_rmse(engine, *fit.validation, torch.get_num_threads())
    trainable = [parameter.requires_grad for parameter in model.parameters()]
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    K = model.K[:n].detach().clone().requires_grad_(True)
    B = model.B[:n].detach().clone().requires_grad_(True)
    offset = model.lift_offset().detach()
    optimiser = torch.optim.LBFGS([K, B], max_iter=_CHUNK, line_search_fn="strong_wolfe")

    def closure():
        optimiser.zero_grad()
        loss = _loss(model, fit.windows, K, B, offset)
        loss.backward()
        return loss

    try:
        t = clock.now()
        start = float(closure().detach())
        # An L-BFGS call of _CHUNK iterations takes about 1.2 evaluations each, and one more to start.
        call_s = (clock.now() - t) * (1.2 * _CHUNK + 1)
        done = 0
        while done < fit.iterations and budget.holds(call_s):
            optimiser.step(closure)
            done += _CHUNK
    finally:
        for parameter, grad in zip(model.parameters(), trainable):
            parameter.requires_grad_(grad)
    rows = torch.cat([K.detach(), B.detach()], dim=1)
    K_all, B_all = engine.K.copy(), engine.B.copy()
    K_all[:n], B_all[:n] = K.detach().numpy(), B.detach().numpy()
    engine.K, engine.B = K_all, B_all
    after = window_rmse(engine, *fit.validation, torch.get_num_threads())
    kept = bool(after < before)
    fit.outcome = {
        **fit.outcome,  # the probe's, under "auto"
        "ran": True,
        "kept": kept,
        "validation_before": before,
        "validation_after": after,
        "loss_before": start,
        "loss_after": float(_loss(model, fit.windows, K.detach(), B.detach(), offset).detach()),
        "iterations": min(done, fit.iterations),
        "steps": int(fit.windows[1].shape[1]),
        "windows": int(fit.windows[0].shape[0]),
        "seconds": budget.elapsed(),
    }
    return rows if kept else None
