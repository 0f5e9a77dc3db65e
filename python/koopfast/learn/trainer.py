"""Training loop for RLDK and the autoencoder baseline.

Each batch: sample `batch_size` windows (x_k … x_{k+H}, u_k … u_{k+H−1}) from the training
trajectories and take one Adam step on the loss of ``TrainConfig.objective``
(`koopfast.learn.objectives`: RLDK's recursive multi-step loss with per-step correction, the
default, or the deep-Koopman objective of Lusch et al. for the autoencoder), with [K B] fitted on
the batch's one-step pairs by differentiable least squares (`fit_koopman`) or, with
``operator="trained"``, parameters optimised with the networks (Lusch's choice).
``horizon_start`` grows the horizon from that many steps to H over the first half of training.

Validation after every epoch: K, B refitted (no gradient) on a fixed sample of training pairs, then
the validation score (`koopfast.validation`: corrected rollouts of ``validation_horizon`` steps); it
drives early stopping and the best model (a copy) is kept; with ``keep="last"`` the final weights
are kept instead (unless training was interrupted). After training, K and B are refitted once on all training pairs in
float64; with ``spectral_radius`` (default "auto": 0.999, or a linear fit's growth above 1; see
`stable_radius`) that refit keeps ρ(K) within it by moving only the rows corrected rollouts do not
read (`fit_stable_rows`), so pure lifted rollouts stay bounded while corrected ones are unchanged.
Ctrl-C stops cleanly and keeps the best model; a non-finite loss or gradient stops with
`TrainingDivergedError` after restoring the best model.

The network (lifting, rollouts, gradients) runs in float32 by default (``dtype``), 2.3× faster per
step than float64 on CPU at the same accuracy per step; the least-squares fits, the validation's
fit (on states lifted in the Rust engine where the model has an engine form), the final refit and
the returned model are float64. ``lstsq_windows`` fits each batch's [K B] on fewer of its windows
(cheaper, less accurate).

A `Trainer` is one run as an object whose state is its checkpoint: ``state_dict()`` holds the
weights, the best weights, Adam and schedule state, the batch sampler's random state and the
history. With ``checkpoint=PATH`` the best model so far is kept at PATH (a model file) and the
trainer's state after every epoch at PATH + ".state"; ``train(..., resume=PATH + ".state")``
continues from it and, with the same seed and an epoch budget, ends with the same weights as an
uninterrupted run.
"""

from __future__ import annotations

import copy
import json
import math
import warnings
from collections.abc import Callable
from dataclasses import asdict

import numpy as np
import torch
from torch import nn

from ..data import Dataset
from ..errors import TrainingDivergedError, TrainingWarning
from ..koopman_model import KoopmanModel
from ..validation import validation_windows, window_rmse
from . import clock
from .budget import PROBE_AT, ROLLOUT_FIT_SHARE, Budget
from .checkpoint import read_state, write_model_file, write_state
from .config import DEFAULT_HORIZON, TrainConfig, TrainResult
from .lstsq import KoopmanFit, fit_koopman
from .networks import RLDK, DeepKoopmanAE, KoopmanNet, to_koopman_model
from .objectives import OBJECTIVES, Batch, fit_windows, lift_states, lifted_pairs
from .preflight import check_config
from .refit import probe_rollout_fit, refit
from .rollout_fit import RolloutFit, probe_seconds
from .rollout_fit import seconds as rollout_fit_seconds
from .threads import TorchThreads
from .windows import WindowSampler

# What `train` and its callers call after every epoch, as ``on_epoch(model, result)``.
OnEpoch = Callable[[KoopmanNet, TrainResult], None]


# Non-finite batches a training recovers from before it gives up (`Trainer._recover`): each goes
# back to the best weights and raises the least-squares ridge ×RECOVERY_RIDGE (to at least
# RECOVERY_MIN_RIDGE); where the weights or the lifted states themselves went non-finite (a step
# too large, not an ill-conditioned fit), it also lowers the learning rate ×RECOVERY_LR.
RECOVERIES = 3
RECOVERY_RIDGE = 100.0
RECOVERY_MIN_RIDGE = 1e-6
RECOVERY_LR = 0.1


def data_horizon(horizon: int | None, lengths: np.ndarray) -> int:
    """The training horizon on trajectories of these lengths: `horizon` if given, else
    `DEFAULT_HORIZON` or the median length where that is shorter, so most windows are whole."""
    return horizon if horizon is not None else int(max(1, min(DEFAULT_HORIZON, np.median(lengths))))


def validation_rmse(model: KoopmanNet, x: torch.Tensor, u: torch.Tensor, K, B) -> float:
    """RMSE (states scaled by σ) of the torch corrected rollouts of windows x (b, h+1, n), u (b, h, m)
    from their first states, over their h steps."""
    with torch.no_grad():
        pred = model.rollout(x[:, 0], u, correct=True, K=K, B=B)
        err = ((pred[:, 1:] - x[:, 1:]) / model.norm_std) ** 2
        return float(torch.sqrt(err.mean()))


class Trainer:
    """One training run of one network: `fit` trains `model` in place on `train_set`,
    early-stopping on `validation_set`. Its state (`state_dict`) is the checkpoint; `save` writes
    it atomically and `resume` reads it back, so a resumed run continues the same optimisation.

    Parameters
    ----------
    model : KoopmanNet
        The network, trained in place.
    train_set, validation_set : Dataset
        Training and validation trajectories.
    config : TrainConfig, optional
        Default `TrainConfig.for_kind` of the model's kind.
    final_refit : bool
        False leaves K, B as the last validation fit (for `train_ensemble`, which refits the
        merged model).
    rollout_probe : RolloutFit, optional
        A pending "auto" rollout fit whose probe this run makes for `train_ensemble` (its first
        member) without running the fit.

    Raises
    ------
    InvalidInputError
        Data or settings that do not fit the model.
    """

    def __init__(
        self,
        model: KoopmanNet,
        train_set: Dataset,
        validation_set: Dataset,
        config: TrainConfig | None = None,
        *,
        final_refit: bool = True,
        rollout_probe: RolloutFit | None = None,
    ):
        cfg = config or TrainConfig.for_kind(model.config.kind)
        self.budget = Budget(cfg.time_budget_s)
        check_config(model, cfg, train_set, validation_set)
        self.model, self.train_set, self.config, self.final_refit = model, train_set, cfg, final_refit
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.device, self.dtype = torch.device(cfg.device), getattr(torch, cfg.dtype)
        model.to(device=self.device, dtype=self.dtype)
        model.set_normalisation(train_set.x_flat.mean(axis=0), train_set.x_flat.std(axis=0))
        # Trajectories shorter than the horizon give one window each, its missing steps masked.
        self.horizon = data_horizon(cfg.horizon, train_set.lengths)
        self.result = TrainResult(horizon=self.horizon)
        # The ridge and the learning rate's factor, raised and lowered by each recovery (`_recover`).
        self.ridge, self.lr_scale = cfg.ridge, 1.0
        self._prepare_data(validation_set)
        H = self.horizon
        weights = torch.tensor([cfg.horizon_decay**h for h in range(H)], dtype=self.dtype, device=self.device)
        self.step_weights = weights / weights.sum()
        parameters = list(model.parameters())
        self.operator: tuple[nn.Parameter, nn.Parameter] | None = None
        if cfg.operator == "trained":
            start = self._refit_sample_fit()
            self.operator = (nn.Parameter(start.K.to(self.dtype)), nn.Parameter(start.B.to(self.dtype)))
            parameters += list(self.operator)
        self.optimiser = torch.optim.Adam(parameters, lr=cfg.lr, weight_decay=cfg.weight_decay)
        # A trained operator is the model's K, B: no least-squares refit replaces it.
        self.refits = final_refit and self.operator is None
        self.total_batches = cfg.max_epochs * cfg.batches_per_epoch
        # Measured costs that a time budget must leave room for: one batch, the end of an epoch
        # (validation), and the final refit (the validation fit's time scaled to the whole training set).
        self.t_batch = self.t_epoch_end = self.refit_estimate = 0.0
        self.rollout_fit = (
            RolloutFit.for_training(cfg, model.config.kind, train_set, self.horizon, self.val_windows)
            if self.refits
            else rollout_probe
        )
        self.rollout_estimate = 0.0
        # Set once the time budget is projected to end training before max_epochs; until then the
        # schedule follows the batch count alone, so a run the budget does not cut is independent of timing.
        self.time_binds = False
        self.schedule = torch.optim.lr_scheduler.LambdaLR(self.optimiser, self._lr_factor)
        self.best_state = copy.deepcopy(model.state_dict())
        self.last_state = self.best_state
        self.epoch = 0  # the next epoch to train
        self.elapsed_before = 0.0  # seconds trained before a resume

    def _prepare_data(self, validation_set: Dataset) -> None:
        cfg, data, device, dtype = self.config, self.train_set, self.device, self.dtype
        self.sampler = WindowSampler(data, self.horizon, device, dtype)
        self.val_windows = validation_windows(
            validation_set, cfg.validation_trajectories, self.horizon, cfg.validation_horizon
        )
        self.x_val, self.u_val = (torch.as_tensor(v, device=device, dtype=dtype) for v in self.val_windows)
        chosen = self.rng.choice(len(data), min(cfg.refit_trajectories, len(data)), replace=False)
        self.refit_part = data.subset(np.sort(chosen))
        self.s_idx, self.k_idx = (torch.as_tensor(v, device=device) for v in self.refit_part.pair_indices())
        self.x_refit = torch.as_tensor(self.refit_part.x_flat, device=device, dtype=dtype)
        self.u_refit = torch.as_tensor(self.refit_part.u_flat, device=device, dtype=dtype)

    # --- state ---------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything needed to continue after the last completed epoch (tensors and plain values)."""
        return {
            "epoch": self.epoch - 1,
            "model": self.model.state_dict(),
            "best": self.best_state,
            "optimiser": self.optimiser.state_dict(),
            "schedule": self.schedule.state_dict(),
            "rng": json.dumps(self.rng.bit_generator.state),
            "result": json.dumps(asdict(self.result)),
            "config": json.dumps(self.config.to_dict()),
            "model_config": json.dumps(self.model.config.to_dict()),
        }

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        if self.operator is not None:
            with torch.no_grad():
                self.operator[0].copy_(self.model.K)
                self.operator[1].copy_(self.model.B)
        self.best_state = state["best"]
        self.last_state = copy.deepcopy(self.model.state_dict())
        self.optimiser.load_state_dict(state["optimiser"])
        self.schedule.load_state_dict(state["schedule"])
        self.rng.bit_generator.state = json.loads(state["rng"])
        self.result = TrainResult(**json.loads(state["result"]))
        if self.result.recoveries:
            last = self.result.recoveries[-1]
            self.ridge, self.lr_scale = last["ridge"], last["lr_scale"]
        self.epoch = state["epoch"] + 1
        self.elapsed_before = self.result.history[-1]["time_s"] if self.result.history else 0.0

    def save(self, path: str) -> None:
        """The state, written atomically; it loads with ``weights_only=True``."""
        write_state(path, self.state_dict())

    def resume(self, path: str) -> None:
        """Continue from a state `save` wrote; `CheckpointError` if it is corrupt or was written for
        another model or other settings."""
        self.load_state_dict(read_state(path, self.model.config.to_dict(), self.config.to_dict(), self.model.K.device))

    # --- one batch, one validation -----------------------------------------------------------------
    def _engine_form(self) -> KoopmanModel | None:
        """The model as the Rust engine runs it (its weights in float64), for validation; None for a
        model the engine has no form of (a subclass with its own lifting) or one on a GPU."""
        if type(self.model) not in (RLDK, DeepKoopmanAE) or self.device.type != "cpu":
            return None
        return to_koopman_model(self.model, self.train_set.dt)

    def _refit_sample_fit(self, engine: KoopmanModel | None = None) -> KoopmanFit:
        """K, B fitted (no gradient) on the refit sample's pairs, lifted by `engine` if given."""
        part = self.refit_part
        with torch.no_grad():
            if engine is None:
                z_all, u = lift_states(self.model, self.x_refit), self.u_refit
            else:
                z_all = torch.from_numpy(engine.lift(part.x_flat, threads=torch.get_num_threads()))
                u = torch.from_numpy(part.u_flat)
            return fit_koopman(z_all[self.s_idx], u[self.k_idx], z_all[self.s_idx + 1], ridge=self.ridge)

    def _validate(self):
        """K, B (fitted on the refit sample, or the trained ones), the validation RMSE with them,
        and the seconds a fit on the refit sample took. Where the model has an engine form, the
        refit sample is lifted in the Rust engine (float64, as the final refit lifts every state, so
        its time predicts that refit's); the rollouts run in the engine too unless the network trains
        in float32, where torch's are faster (docs/studies/performance.md, "Where a training step goes")."""
        model, t = self.model, clock.now()
        engine = self._engine_form()
        fit = self._refit_sample_fit(engine)
        t_fit = clock.now() - t
        if self.operator is not None:
            fit = KoopmanFit(self.operator[0].detach().double(), self.operator[1].detach().double(), fit.condition)
        if engine is None or self.dtype == torch.float32:
            rmse = validation_rmse(model, self.x_val, self.u_val, fit.K.to(self.dtype), fit.B.to(self.dtype))
        else:
            engine.K, engine.B = fit.K.cpu().numpy(), fit.B.cpu().numpy()
            rmse = window_rmse(engine, *self.val_windows, torch.get_num_threads())
        return fit, rmse, t_fit

    def _refit_seconds(self, t_fit: float) -> float:
        """The final refit's expected time from `t_fit`, that of a fit on the refit sample: scaled
        to the whole training set, plus the rollout fit's if one is asked for."""
        return t_fit * len(self.train_set) / len(self.refit_part) + self.rollout_estimate

    def _probe_rollout_fit(self) -> None:
        """``rollout_fit_iterations="auto"``, once: half-way through a time budget, or at the end of
        training, the probe (`probe_rollout_fit`) decides whether the rollout fit runs. Where it does
        under a budget, its expected seconds, at most `ROLLOUT_FIT_SHARE` of the budget, are kept back from
        the rest of training in place of the probe's own."""
        fit = self.rollout_fit
        if fit is None or fit.probe is None:
            return
        runs, kept_back = probe_rollout_fit(self.model, fit), self.rollout_estimate
        self.result.rollout_fit = fit.outcome
        if not runs:
            # What was kept back for the probe stays kept back: a margin for the refit, whose
            # estimate leaves out its stable-rows solve.
            self.rollout_fit = None
        elif (max_seconds := self.budget.part(ROLLOUT_FIT_SHARE)) is not None:
            fit.max_seconds = max_seconds
            self.rollout_estimate = min(rollout_fit_seconds(self.model, fit), max_seconds)
            self.refit_estimate += self.rollout_estimate - kept_back

    def _horizon(self) -> int:
        """The horizon of the next batch (growing from ``horizon_start`` if set)."""
        cfg = self.config
        if cfg.horizon_start is None:
            return self.horizon
        start = min(cfg.horizon_start, self.horizon)
        grown = min(1.0, 2.0 * self._progress(self.schedule.last_epoch))
        return int(round(start + (self.horizon - start) * grown))

    def _windows(self):
        """A batch of training windows: x (b, H+1, n), u (b, H, m), and which of their H steps are
        data (b, H), None where every window is whole."""
        return self.sampler.sample(self.config.batch_size, self.rng)

    def _operator(self, z, uu, z_next) -> tuple[torch.Tensor, torch.Tensor, KoopmanFit | None]:
        """K, B for a batch: the trained parameters, or the least-squares fit on its pairs."""
        if self.operator is not None:
            return self.operator[0], self.operator[1], None
        fit = fit_koopman(z, uu, z_next, ridge=self.ridge)
        return fit.K.to(self.dtype), fit.B.to(self.dtype), fit

    def _loss(self, xw: torch.Tensor, uw: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """The loss of one batch by the config's objective (`koopfast.learn.objectives`), over the
        horizon the batch is at; `valid` (b, H) marks the steps of short windows that are data."""
        h = self._horizon()
        batch = Batch(xw[:, : h + 1], uw[:, :h], None if valid is None else valid[:, :h], self.step_weights, self.epoch)
        return OBJECTIVES[self.config.objective](self.model, self.config, batch, self._operator)

    # --- the time budget ---------------------------------------------------------------------------
    def _seconds_left(self) -> float:
        """What the budget leaves for batches: less the epoch's validation and the final refit."""
        left = self.budget.left(keep=self.t_epoch_end + self.refit_estimate)
        assert left is not None  # asked only under a time budget
        return left

    def _progress(self, i: int) -> float:
        """The share of training done after `i` batches: of the batch count, or of the time budget
        once it binds."""
        done = i / self.total_batches
        if self.time_binds:
            assert self.budget.seconds is not None  # only a budget binds
            room = self.budget.seconds - self.t_epoch_end - self.refit_estimate
            done = max(done, self.budget.elapsed() / max(room, 1e-9))
        return min(done, 1.0)

    def _lr_factor(self, i: int) -> float:
        """Cosine annealing over whichever budget runs out first, so a time-limited run still anneals."""
        done = self._progress(i)
        return self.config.lr_final_fraction + (1 - self.config.lr_final_fraction) * 0.5 * (
            1 + math.cos(math.pi * done)
        )

    def _note_batch_time(self, seconds: float, first: bool, batch: int) -> None:
        self.t_batch = max(self.t_batch, seconds) if first else 0.8 * self.t_batch + 0.2 * seconds
        if self.budget.limited and not self.time_binds:
            left = self.total_batches - self.epoch * self.config.batches_per_epoch - batch - 1
            per_batch = self.t_batch + self.t_epoch_end / self.config.batches_per_epoch
            self.time_binds = left * per_batch > self._seconds_left()

    # --- the run -------------------------------------------------------------------------------------
    def _epoch(self, first_epoch: int) -> tuple[list[float], bool]:
        """Train one epoch: its batch losses, and whether the budget cut it short."""
        cfg, model = self.config, self.model
        model.train()
        losses: list[float] = []
        for b in range(cfg.batches_per_epoch):
            # A batch starts only if it, the epoch's validation and the refit fit in the budget
            # (the very first batch always runs: a model needs one step to be a model at all).
            if self.budget.limited and (self.epoch > first_epoch or b > 0) and self._seconds_left() < self.t_batch:
                return losses, True
            t = clock.now()
            windows = self._windows()
            loss = self._loss(*windows)
            if not torch.isfinite(loss):
                what, step_too_large = self._diagnose(*windows)
                self._recover(f"the loss of batch {b} became non-finite: {what}", b, step_too_large)
                continue
            self.optimiser.zero_grad(set_to_none=True)
            loss.backward()
            # A finite loss can still have a non-finite gradient (an ill-conditioned least-squares
            # fit's backward), which would make every weight NaN at this step.
            bad = [
                name for name, p in model.named_parameters() if p.grad is not None and not bool(p.grad.isfinite().all())
            ]
            if bad:
                self._recover(f"the gradient of batch {b} became non-finite in {', '.join(bad[:3])}", b, False)
                continue
            self.optimiser.step()
            self.schedule.step()
            losses.append(float(loss.detach()))
            self._note_batch_time(clock.now() - t, b == 0 and self.epoch == first_epoch, b)
        return losses, False

    def _diagnose(self, xw: torch.Tensor, uw: torch.Tensor, valid: torch.Tensor | None) -> tuple[str, bool]:
        """Which tensor of a batch whose loss is non-finite is the first to be (the weights, the
        lifted states, the least-squares [K B], or the rollout), and whether that says the last
        step was too large (the weights or the lifted states)."""
        model = self.model
        with torch.no_grad():
            bad = [name for name, p in model.named_parameters() if not bool(p.isfinite().all())]
            if bad:
                return f"the weights {', '.join(bad[:3])} are non-finite", True
            z, uu, z_next, _ = lifted_pairs(model, *fit_windows(self.config, xw, uw, valid))
            if not bool(z.isfinite().all()):
                return "the lifted states Φ(x) are non-finite", True
            K, B, _ = self._operator(z, uu, z_next)
            if not bool(K.isfinite().all() and B.isfinite().all()):
                return f"the least-squares [K B] is non-finite (ridge {self.ridge:g})", False
            return f"the rollout of the fitted [K B] overflows (ridge {self.ridge:g})", False

    def _recover(self, what: str, batch: int, step_too_large: bool) -> None:
        """Recover from a non-finite batch `what`: back to the best weights, the optimiser's moments
        reset, the ridge ×`RECOVERY_RIDGE`, and where `step_too_large` the learning rate
        ×`RECOVERY_LR`; after `RECOVERIES` of them, give up (`TrainingDivergedError`)."""
        if len(self.result.recoveries) >= RECOVERIES:
            raise self._diverged(f"went non-finite {RECOVERIES + 1} times (last: {what})")
        self.model.load_state_dict(self.best_state)
        self.optimiser.state.clear()
        self.ridge = max(self.ridge * RECOVERY_RIDGE, RECOVERY_MIN_RIDGE)
        factor = RECOVERY_LR if step_too_large else 1.0
        self.lr_scale *= factor
        self.schedule.base_lrs = [lr * factor for lr in self.schedule.base_lrs]
        for group, lr in zip(self.optimiser.param_groups, self.schedule.base_lrs):
            group["lr"] = lr * self._lr_factor(self.schedule.last_epoch)
        self.result.recoveries.append(
            {"epoch": self.epoch, "batch": batch, "reason": what, "ridge": self.ridge, "lr_scale": self.lr_scale}
        )
        warnings.warn(
            f"training: {what} at epoch {self.epoch}; recovered from the best weights with ridge {self.ridge:g} "
            f"and the learning rate ×{self.lr_scale:g}",
            TrainingWarning,
            stacklevel=4,
        )

    def _diverged(self, what: str) -> TrainingDivergedError:
        """The error of a training run whose `what`, the best weights restored."""
        self.model.to(torch.float64)
        self.model.load_state_dict(self.best_state)
        return TrainingDivergedError(
            f"training {what} at epoch {self.epoch}; the model holds the best weights (epoch {self.result.best_epoch})"
        )

    def _end_epoch(self, losses: list[float], bar) -> None:
        """Validate, record, keep the best, checkpoint and report one finished epoch."""
        cfg, model, result = self.config, self.model, self.result
        model.eval()
        t = clock.now()
        fit, val, t_fit = self._validate()
        self.t_epoch_end = clock.now() - t
        if self.operator is not None:
            with torch.no_grad():
                model.K.copy_(self.operator[0])
                model.B.copy_(self.operator[1])
        if self.refits:
            self.refit_estimate = self._refit_seconds(t_fit)
        result.history.append(
            {
                "epoch": self.epoch,
                "loss": float(np.mean(losses)),
                "validation_rmse": val,
                "time_s": self.budget.elapsed(),
                "lr": self.optimiser.param_groups[0]["lr"],
                "batches": len(losses),
                "threads": torch.get_num_threads(),
            }
        )
        self.last_state = copy.deepcopy(model.state_dict())
        if val < result.best_validation_rmse:
            result.best_validation_rmse, result.best_epoch = val, self.epoch
            self.best_state = self.last_state
            if cfg.checkpoint:
                info = {
                    "train_config": cfg.to_dict(),
                    "checkpoint": {"epoch": result.best_epoch, "validation_rmse": result.best_validation_rmse},
                }
                write_model_file(model, fit, self.train_set.dt, cfg.checkpoint, info)
        if bar is not None:
            # Under a time budget the bar counts its seconds (a total that does not move), else epochs.
            bar.update(min(self.budget.elapsed(), bar.total) - bar.n if self.budget.limited else 1)
            bar.set_postfix(
                epoch=f"{self.epoch + 1}/{cfg.max_epochs}",
                loss=f"{np.mean(losses):.3e}",
                val_rmse=f"{val:.3e}",
                best=f"{result.best_validation_rmse:.3e}",
            )
        self.epoch += 1
        if cfg.checkpoint:
            self.save(cfg.checkpoint + ".state")

    def fit(self, on_epoch: OnEpoch | None = None) -> TrainResult:
        """Train to the end (epochs, patience, time budget or Ctrl-C) and refit; returns the result.

        The model ends with the weights `keep` asks for — the last completed epoch's
        (`keep="last"`, also after Ctrl-C) or the best on validation (`keep="best"`) — and K, B
        refitted on all of `train_set`. With ``time_budget_s`` the run, the final refit included,
        ends within the budget: the time left is checked before every batch against the measured
        cost of a batch, of the epoch's validation and of the refit. `on_epoch(model, result)` is
        called after each epoch.
        """
        threads = TorchThreads(self.config.threads)
        try:
            return self._fit(on_epoch, threads)
        finally:
            threads.restore()

    def _fit(self, on_epoch, threads: TorchThreads) -> TrainResult:
        cfg, model, result, budget = self.config, self.model, self.result, self.budget
        budget.start -= self.elapsed_before
        first_epoch = self.epoch
        if budget.limited:
            t = clock.now()
            _, _, t_fit = self._validate()
            self.t_epoch_end = clock.now() - t
            fit = self.rollout_fit
            if fit is not None and fit.probe is None:
                self.rollout_estimate = rollout_fit_seconds(model, fit)
            elif fit is not None:  # the probe: its L-BFGS run, and a least-squares fit and a score twice over
                self.rollout_estimate = probe_seconds(model, fit) + 2 * self.t_epoch_end
            self.refit_estimate = self._refit_seconds(t_fit) if self.refits else 0.0
        out_of_time = f"time budget of {budget.seconds} s reached (another batch and the refit would not fit)"
        bar = None
        if cfg.progress:
            from tqdm.auto import tqdm

            desc = f"train {type(model).__name__}"
            if budget.limited:
                bar = tqdm(
                    total=budget.seconds,
                    desc=desc,
                    unit="s",
                    leave=False,
                    bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}{postfix}]",
                )
                bar.update(min(budget.elapsed(), bar.total))
            else:
                bar = tqdm(total=cfg.max_epochs, desc=desc, unit="epoch", leave=False)
                bar.update(first_epoch)
        try:
            while self.epoch < cfg.max_epochs:
                losses, cut = self._epoch(first_epoch)
                if not losses and not cut:
                    continue  # every batch was recovered from (`_recover`, which gives up in time)
                if not losses:
                    result.stop_reason = out_of_time
                    break
                self._end_epoch(losses, bar)
                if on_epoch is not None:
                    on_epoch(model, result)
                if budget.seconds is not None and result.history[-1]["time_s"] >= PROBE_AT * (
                    budget.seconds - self.t_epoch_end
                ):
                    self._probe_rollout_fit()
                if self.epoch - 1 - result.best_epoch >= cfg.patience:
                    result.stop_reason = f"early stop: no validation improvement for {cfg.patience} epochs"
                    break
                if cut or (budget.limited and self._seconds_left() < self.t_batch):
                    result.stop_reason = out_of_time
                    break
                threads.update()
            else:
                result.stop_reason = f"max_epochs = {cfg.max_epochs} reached"
        except KeyboardInterrupt:
            result.stop_reason = f"interrupted (Ctrl-C); kept the {cfg.keep} weights"
        finally:
            if bar is not None:
                bar.close()
        model.to(torch.float64)
        model.load_state_dict(self.best_state if cfg.keep == "best" else self.last_state)
        self._probe_rollout_fit()
        if self.refits:
            t_refit = clock.now()
            left = budget.left()
            if self.rollout_fit is not None and left is not None:
                self.rollout_fit.limit(left - (self.refit_estimate - self.rollout_estimate))
            result.condition_number = refit(
                model,
                self.train_set,
                ridge=self.ridge,
                radius=cfg.spectral_radius,
                time_limit_s=left,
                rollout=self.rollout_fit,
            )
            if self.rollout_fit is not None:
                result.rollout_fit = self.rollout_fit.outcome
            result.refit_s = clock.now() - t_refit
            result.spectral_radius = float(torch.linalg.eigvals(model.K).abs().max())
        result.wall_time_s = budget.elapsed()
        return result


def train(
    model: KoopmanNet,
    train_set: Dataset,
    validation_set: Dataset,
    config: TrainConfig | None = None,
    on_epoch: OnEpoch | None = None,
    resume: str | None = None,
    final_refit: bool = True,
) -> TrainResult:
    """Train `model` in place: ``Trainer(model, train_set, validation_set, config).fit(on_epoch)``,
    continued from the state file `resume` if given (see `Trainer`).

    Parameters
    ----------
    model, train_set, validation_set, config, final_refit
        As `Trainer`'s.
    on_epoch : callable, optional
        Called as ``on_epoch(model, result)`` after every epoch.
    resume : str, optional
        A state file (``checkpoint + ".state"``) to continue from.

    Returns
    -------
    TrainResult

    Raises
    ------
    TrainingDivergedError
        A non-finite loss or gradient (the best weights restored).
    CheckpointError
        A `resume` file that is missing, corrupt or from another run.
    """
    trainer = Trainer(model, train_set, validation_set, config, final_refit=final_refit)
    if resume is not None:
        trainer.resume(resume)
    return trainer.fit(on_epoch)
