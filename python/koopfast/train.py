"""Training loop for RLDK and the autoencoder baseline.

Each batch: sample `batch_size` windows (x_k … x_{k+H}, u_k … u_{k+H−1}) from the training
trajectories; lift every state; fit [K B] on the window's one-step pairs by differentiable least
squares (`fit_koopman`); roll the model out H steps from x_k with per-step correction using the true
input at every step; the loss is the weighted mean squared state error against x_{k+1..k+H}
(normalised per state), plus optional terms:

- ``linearity_weight``: one-step lifted error ||K Φ(x_k) + B u_k − Φ(x_{k+1})||²;
- ``reconstruction_weight`` (autoencoder): ||dec(enc(x)) − x||²;
- ``lifted_weight``: the same H-step state error for the pure lifted rollout (no re-lifting), which
  makes the lifted dynamics themselves consistent;
- ``stability_weight``: Σ relu(|λ_i(K)| − 1)², keeping pure lifted rollouts bounded.

Validation after every epoch: K, B refitted (no gradient) on a fixed sample of training pairs, then
the corrected rollout over whole validation trajectories; its RMSE drives early stopping and the
best model (a copy) is kept; with ``keep="last"`` the final weights are kept instead (unless
training was interrupted). After training, K and B are refitted once on all training pairs in
float64; with ``spectral_radius`` (default "auto", 0.999, see `stable_radius`) that refit keeps ρ(K)
within it by moving only the
rows corrected rollouts do not read (`fit_stable_rows`), so pure lifted rollouts stay bounded while
corrected ones are unchanged. Ctrl-C stops cleanly and keeps the best model; a non-finite loss stops with
`TrainingDivergedError` after restoring the best model.

``dtype="float32"`` runs the network (lifting, rollouts, gradients) in float32, about 1.7× faster
per step on CPU; the least-squares fits, the final refit and the returned model stay float64.

With ``checkpoint=PATH`` the best model so far is kept at PATH (a model file) and the full training
state after every epoch at PATH + ".state" (weights, best weights, Adam and schedule state, the
batch sampler's random state, history); ``train(..., resume=PATH + ".state")`` continues from it
and, with the same seed and an epoch budget, ends with the same weights as an uninterrupted run.
"""

from __future__ import annotations

import copy
import math
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ._core import DivergenceError
from ._defaults import DEFAULT_MEMBERS
from ._core import InvalidInputError
from .data import Dataset, FileFormatError
from .lstsq import fit_koopman, fit_stable_rows
from .models import RLDK, KoopmanNet, ModelConfig, build_model, stack_members, to_koopman_model


class TrainingDivergedError(DivergenceError):
    """The training loss became non-finite; the model holds the best weights seen before."""


class CheckpointError(FileFormatError):
    """A training-state file is missing, corrupt, or does not match this model and configuration."""


STATE_FORMAT, STATE_VERSION = "koopfast.train_state", 1
# The clock that time budgets read (one name, so tests can run training on a simulated clock).
_clock = time.perf_counter
# Settings that must match for a resumed run to continue the same optimisation.
_RESUME_KEYS = ("horizon", "batch_size", "batches_per_epoch", "max_epochs", "lr", "lr_final_fraction", "weight_decay", "ridge",
                "horizon_decay", "linearity_weight", "lifted_weight", "reconstruction_weight", "stability_weight",
                "validation_trajectories", "refit_trajectories", "seed", "dtype")


@dataclass
class TrainConfig:
    """Hyper-parameters of `train` (defaults: the RLDK setting used for the pendulum reproduction)."""

    # Why these defaults, on the noisy pendulum: the multi-step loss is floored by process noise, so
    # big batches and an annealed rate matter most; over five seeds H = 60 with 2048 windows beat
    # H = 30 with 4096 (same cost per batch) and H = 100 with 1536 at 10 s; validation RMSE over noisy
    # trajectories is nearly flat (~0.284–0.286) and picks early epochs, so the final annealed
    # weights are kept (keep="last"), not the validation-best.

    horizon: int = 60
    batch_size: int = 2048
    batches_per_epoch: int = 3
    max_epochs: int = 400
    time_budget_s: float | None = 60.0
    lr: float = 3e-3
    lr_final_fraction: float = 0.01
    weight_decay: float = 0.0
    ridge: float = 1e-9
    horizon_decay: float = 1.0
    linearity_weight: float = 0.0
    lifted_weight: float = 0.0
    reconstruction_weight: float = 1.0
    stability_weight: float = 1.0
    # A bound on ρ(K) for the final refit, None for plain least squares; "auto": 0.999 (see `stable_radius`).
    spectral_radius: float | str | None = "auto"
    validation_trajectories: int = 400
    refit_trajectories: int = 800
    patience: int = 60
    seed: int = 0
    device: str = "cpu"
    threads: int | None = None
    progress: bool = True
    checkpoint: str | None = None
    keep: str = "last"
    dtype: str = "float64"

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class TrainResult:
    """What `train` did: per-epoch history, the best validation RMSE and why it stopped."""

    history: list[dict] = field(default_factory=list)
    best_epoch: int = -1
    best_validation_rmse: float = math.inf
    stop_reason: str = ""
    wall_time_s: float = 0.0
    condition_number: float = math.nan
    spectral_radius: float = math.nan
    refit_s: float = math.nan


def _pairs(model: KoopmanNet, x: torch.Tensor, u: torch.Tensor):
    """Lifted one-step pairs of windows x (b, T+1, n), u (b, T, m)."""
    n, m = x.shape[-1], u.shape[-1]
    z = model.lift(x.reshape(-1, n)).reshape(x.shape[0], x.shape[1], -1)
    return z[:, :-1].reshape(-1, z.shape[-1]), u.reshape(-1, m), z[:, 1:].reshape(-1, z.shape[-1]), z


def refit(model: KoopmanNet, dataset: Dataset, ridge: float = 1e-9, chunk: int = 1000, radius: float | None = None,
          time_limit_s: float | None = None) -> float:
    """Refit model.K, model.B on every one-step pair of `dataset` in float64; returns cond(G).

    Works on accumulated normal equations, chunk by chunk, so memory stays bounded. With `radius`,
    ρ(K) ≤ radius is enforced by `fit_stable_rows`, moving only the rows a corrected rollout does
    not read (RLDK: the observable rows; the autoencoder decodes all of z, so all its rows move).
    An RLDK of several members (`train_ensemble`) gets as state rows the average of the members'
    own least-squares fits, each on its block of observables, and each member's observable rows
    fitted on that member's block alone (zero elsewhere), as it would fit them alone.
    `time_limit_s` bounds the whole refit's stable-rows solve (see `fit_stable_rows`).
    """
    t_start = _clock()
    device = model.K.device
    p, m = model.n_lifted, dataset.n_inputs
    gram = torch.zeros(p + m, p + m, dtype=torch.float64, device=device)
    rhs = torch.zeros(p + m, p, dtype=torch.float64, device=device)
    count = 0
    # The lifting of every state runs in the Rust engine (a zero-step rollout returns Φ(x₀)), members
    # one after another: it is most of the refit's time, and several times faster there than in torch.
    native = to_koopman_model(model, dataset.dt).native()
    with torch.no_grad():
        for i in range(0, len(dataset), chunk):
            part = dataset.subset(np.arange(i, min(i + chunk, len(dataset))))
            z = native.rollout(part.x_flat, np.zeros((len(part.x_flat), 0, m)), True, True, None)[1][:, 0]
            z = torch.from_numpy(z).to(device)
            s_idx, k_idx = (torch.from_numpy(v).to(device) for v in part.pair_indices())
            w = torch.cat([z[s_idx], torch.as_tensor(part.u_flat, device=device)[k_idx]], dim=1)
            gram += w.T @ w
            rhs += w.T @ z[s_idx + 1]
            count += w.shape[0]
        gram = gram / count + ridge * torch.eye(p + m, dtype=torch.float64, device=device)
        n_fixed, rhs = model.n_read_by_correction, rhs / count
        blocks = _member_blocks(model, gram.shape[0])
        limit = None if time_limit_s is None else time_limit_s - (_clock() - t_start)
        if blocks is None and radius is None:
            theta = torch.linalg.solve(gram, rhs)
        elif blocks is None:
            theta = fit_stable_rows(gram, rhs, n_fixed=n_fixed, radius=radius, time_limit_s=limit)
        else:
            # Each member's rows as it would fit them alone; the state rows averaged over members.
            blocks = [b.to(device) for b in blocks]
            full = torch.zeros(gram.shape[0], n_fixed, dtype=torch.float64, device=device)
            for b in blocks:
                full[b] += torch.linalg.solve(gram[b][:, b], rhs[b, :n_fixed]) / len(blocks)
            k = model.config.n_observables
            groups = [(n_fixed + i * k + torch.arange(k, device=device), b) for i, b in enumerate(blocks)]
            theta = fit_stable_rows(gram, rhs, n_fixed=n_fixed, radius=math.inf if radius is None else radius, fixed=full, groups=groups,
                                    time_limit_s=limit)
        eig = torch.linalg.eigvalsh(gram)
        model.K.copy_(theta.T[:, :p])
        model.B.copy_(theta.T[:, p:])
    return float(eig[-1] / eig[0])


def _member_blocks(model: KoopmanNet, size: int) -> list[torch.Tensor] | None:
    """Per member of a several-member RLDK, the indices of [x; ψ_i; u] in [z; u] (length `size`);
    None for a single network."""
    members = model.config.members
    if model.config.kind != "rldk" or members == 1:
        return None
    n, k, p = model.config.n_states, model.config.n_observables, model.n_lifted
    return [torch.cat([torch.arange(n), n + i * k + torch.arange(k), torch.arange(p, size)]) for i in range(members)]


def _write_checkpoint(model: KoopmanNet, fit, dt: float, cfg: TrainConfig, result: TrainResult) -> None:
    """The best model so far (float64, with K, B of the validation refit) as a model file, written atomically."""
    snapshot = copy.deepcopy(model).to(torch.float64)
    with torch.no_grad():
        snapshot.K.copy_(fit.K)
        snapshot.B.copy_(fit.B)
    info = {"train_config": cfg.to_dict(), "checkpoint": {"epoch": result.best_epoch, "validation_rmse": result.best_validation_rmse}}
    to_koopman_model(snapshot, dt, info).save(cfg.checkpoint)


def _save_state(path: str, model, best_state, optimiser, schedule, rng, epoch: int, result: TrainResult, cfg: TrainConfig) -> None:
    """Everything needed to continue after `epoch`, written atomically (torch format, tensors and
    plain values only, so it loads with ``weights_only=True``)."""
    import io
    import json

    from ._io import atomic_write

    state = {
        "format": STATE_FORMAT, "format_version": STATE_VERSION, "epoch": epoch, "model": model.state_dict(), "best": best_state,
        "optimiser": optimiser.state_dict(), "schedule": schedule.state_dict(), "rng": json.dumps(rng.bit_generator.state),
        "result": json.dumps({k: v for k, v in asdict(result).items()}), "config": json.dumps(cfg.to_dict()),
        "model_config": json.dumps(model.config.to_dict()),
    }
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write(path, lambda f: f.write(buf.getvalue()))


def _load_state(path: str, model, cfg: TrainConfig) -> dict:
    import json
    import pickle
    import zipfile

    try:
        state = torch.load(path, map_location=model.K.device, weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: training-state file not found") from None
    except (RuntimeError, pickle.UnpicklingError, zipfile.BadZipFile, EOFError, ValueError, OSError) as exc:
        raise CheckpointError(f"{path}: unreadable or corrupt training state ({type(exc).__name__}: {str(exc)[:200]})") from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise CheckpointError(f"{path}: not a koopfast training-state file")
    if state.get("format_version") != STATE_VERSION:
        raise CheckpointError(f"{path}: training-state version {state.get('format_version')!r}, this koopfast reads {STATE_VERSION}")
    saved_cfg, saved_model = json.loads(state["config"]), json.loads(state["model_config"])
    if saved_model != model.config.to_dict():
        raise CheckpointError(f"{path}: saved for model {saved_model}, not {model.config.to_dict()}")
    changed = [k for k in _RESUME_KEYS if saved_cfg.get(k) != getattr(cfg, k)]
    if changed:
        raise CheckpointError(f"{path}: training settings differ from the checkpoint's: {', '.join(f'{k} ({saved_cfg.get(k)!r} -> {getattr(cfg, k)!r})' for k in changed)}")
    return state


def _validation_rmse(model: KoopmanNet, x: torch.Tensor, u: torch.Tensor, K, B) -> float:
    with torch.no_grad():
        pred = model.rollout(x[:, 0], u, correct=True, K=K, B=B)
        err = ((pred - x) / model.norm_std) ** 2
        return float(torch.sqrt(err.mean()))


class ShortTrajectoryWarning(UserWarning):
    """Some training trajectories are shorter than the horizon; training windows skip them."""


def _check_data(config: ModelConfig, dataset: Dataset, what: str) -> None:
    if not isinstance(dataset, Dataset):
        raise InvalidInputError(f"{what}: expected a koopfast Dataset, got {type(dataset).__name__}")
    if len(dataset) == 0:
        raise InvalidInputError(f"{what}: has no trajectories")
    if (config.n_states, config.n_inputs) != (dataset.n_states, dataset.n_inputs):
        raise InvalidInputError(f"model_config: built for {config.n_states} states and {config.n_inputs} inputs, {what} has "
                                f"{dataset.n_states} and {dataset.n_inputs}; use ModelConfig(n_states={dataset.n_states}, n_inputs={dataset.n_inputs}, ...)")


def _validation_windows(dataset: Dataset, count: int, device, dtype):
    """The first `count` validation trajectories as (b, T+1, n) and (b, T, m) tensors, each cut to
    the shortest of them (whole trajectories when all have the same length)."""
    part = dataset.subset(np.arange(min(count, len(dataset))))
    steps = int(part.lengths.min())
    xs = np.stack([part.trajectory(i)[0][: steps + 1] for i in range(len(part))])
    us = np.stack([part.trajectory(i)[1][:steps] for i in range(len(part))])
    return torch.as_tensor(xs, device=device, dtype=dtype), torch.as_tensor(us, device=device, dtype=dtype)


class BudgetWarning(UserWarning):
    """A time budget was too small for what was asked (e.g. fewer ensemble members were trained)."""


class SpectralRadiusWarning(UserWarning):
    """The final refit did not reach its spectral-radius bound; the message says by how much."""


AUTO_RADIUS = 0.999


def stable_radius(setting: float | str | None) -> float | None:
    """The spectral-radius bound of the final refit for `setting` (`TrainConfig.spectral_radius`).

    ``"auto"`` is 0.999: a learned K scatters eigenvalues of its observables just outside the unit
    circle, pure lifted rollouts grow from them, and an LQR design spends its gain on them (on the
    planar quadrotor of `examples/own_plant.py`, plain least squares gave ρ(K) = 1.004 and gains of
    5000 that settled none of six starts; the bound, six of six). The refit moves only observable
    rows; where the kept state rows force a larger radius, `SpectralRadiusWarning` says by how much
    the bound was missed. The bound also pulls an unstable plant's growing mode inside the circle
    when the observables can cancel it (see the README), so pure lifted rollouts of such a model
    under-predict its growth; `None` keeps plain least squares.
    """
    return AUTO_RADIUS if setting == "auto" else setting


def _check_radius(result: TrainResult, setting: float | str | None) -> None:
    bound = stable_radius(setting)
    if bound is not None and result.spectral_radius > bound:
        warnings.warn(f"the refit missed its spectral-radius bound: rho(K) = {result.spectral_radius:.6g} > {bound:g} "
                      f"(by {result.spectral_radius - bound:.2g}); pure lifted rollouts may grow", SpectralRadiusWarning, stacklevel=3)


class _Threads:
    """torch's intra-op threads for one run: fixed (`threads=N`), or re-chosen after every epoch from
    the cores other processes left free (`koopfast._threads`); the caller's setting is restored."""

    def __init__(self, threads: int | None):
        from ._threads import LoadMonitor, probe_other_load, threads_for, usable_cores

        self._before = torch.get_num_threads()
        self._fixed = threads
        self._cores = usable_cores()
        self._most = min(self._before, self._cores)
        if threads is None:
            self._choose = lambda: threads_for(self._monitor.sample(), self._cores, self._most)
            torch.set_num_threads(threads_for(probe_other_load(), self._cores, self._most))
            self._monitor = LoadMonitor()
        else:
            torch.set_num_threads(threads)

    def update(self) -> None:
        if self._fixed is None:
            torch.set_num_threads(self._choose())

    def restore(self) -> None:
        torch.set_num_threads(self._before)


def train(model: KoopmanNet, train_set: Dataset, validation_set: Dataset, config: TrainConfig | None = None, on_epoch=None,
          resume: str | None = None, final_refit: bool = True) -> TrainResult:
    """Train `model` in place on `train_set`, early-stopping on `validation_set`.

    The model ends with the weights `keep` asks for — the last completed epoch's (`keep="last"`,
    also after Ctrl-C) or the best on validation (`keep="best"`) — and K, B refitted on all of
    `train_set`. With ``time_budget_s`` the run, the final refit included, ends within the budget:
    the time left is checked before every batch against the measured cost of a batch, of the
    epoch's validation and of the refit.
    `on_epoch(model, result)` is called after each epoch. `resume`: a training-state file written
    with ``checkpoint=`` (see the module docstring); `CheckpointError` if it is corrupt or was
    written for another model or other settings. ``final_refit=False`` leaves K, B as the last
    validation fit (for `train_ensemble`, which refits the merged model).
    """
    cfg = config or TrainConfig()
    if model.config.members != 1:
        raise ValueError(f"members: a model of {model.config.members} members is trained by train_ensemble, one member at a time")
    if cfg.keep not in ("best", "last"):
        raise ValueError(f"keep: expected 'best' or 'last', got {cfg.keep!r}")
    if cfg.dtype not in ("float64", "float32"):
        raise ValueError(f"dtype: expected 'float64' or 'float32', got {cfg.dtype!r}")
    _check_data(model.config, train_set, "train_set")
    _check_data(model.config, validation_set, "validation_set")
    if cfg.horizon < 1 or cfg.horizon > train_set.n_steps:
        raise ValueError(f"horizon: expected 1 <= horizon <= the longest trajectory's {train_set.n_steps} steps, got {cfg.horizon}")
    short = int(np.sum(train_set.lengths < cfg.horizon))
    if short:
        warnings.warn(f"{short} of {len(train_set)} training trajectories are shorter than the horizon of {cfg.horizon} steps: "
                      "no windows are drawn from them (their pairs still enter the final refit)", ShortTrajectoryWarning, stacklevel=2)
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("device: CUDA was asked for but is not available")
    if cfg.threads is not None and (isinstance(cfg.threads, bool) or not isinstance(cfg.threads, int) or cfg.threads < 1):
        raise ValueError(f"threads: expected None (chosen from the machine's load) or an integer >= 1, got {cfg.threads!r}")
    t_start = _clock()
    threads = _Threads(cfg.threads)
    try:
        return _train(model, train_set, validation_set, cfg, on_epoch, resume, final_refit, t_start, threads)
    finally:
        threads.restore()


def _train(model, train_set, validation_set, cfg: TrainConfig, on_epoch, resume, final_refit, t_start, threads) -> TrainResult:
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    device, dtype = torch.device(cfg.device), getattr(torch, cfg.dtype)
    model.to(device=device, dtype=dtype)
    model.set_normalisation(train_set.x_flat.mean(axis=0), train_set.x_flat.std(axis=0))

    H = cfg.horizon
    # Windows of H steps come from every trajectory that has them, all windows equally likely.
    windows = np.maximum(train_set.lengths - H + 1, 0)
    x_start, u_start = (torch.as_tensor(v, device=device) for v in train_set.window_starts(np.arange(len(train_set))))
    equal = train_set.equal_lengths
    cumulative = np.cumsum(windows)
    x_train = torch.as_tensor(train_set.x_flat, device=device, dtype=dtype)
    u_train = torch.as_tensor(train_set.u_flat, device=device, dtype=dtype)
    x_val, u_val = _validation_windows(validation_set, cfg.validation_trajectories, device, dtype)
    refit_part = train_set.subset(np.sort(rng.choice(len(train_set), min(cfg.refit_trajectories, len(train_set)), replace=False)))
    s_idx, k_idx = (torch.as_tensor(v, device=device) for v in refit_part.pair_indices())
    x_refit = torch.as_tensor(refit_part.x_flat, device=device, dtype=dtype)
    u_refit = torch.as_tensor(refit_part.u_flat, device=device, dtype=dtype)

    def validate():
        """K, B fitted on the refit sample, the validation RMSE with them, and the fit's seconds."""
        t = _clock()
        with torch.no_grad():
            z_all = model.lift(x_refit)
            fit = fit_koopman(z_all[s_idx], u_refit[k_idx], z_all[s_idx + 1], ridge=cfg.ridge)
        t_fit = _clock() - t
        return fit, _validation_rmse(model, x_val, u_val, fit.K.to(dtype), fit.B.to(dtype)), t_fit

    weights = torch.tensor([cfg.horizon_decay**h for h in range(H)], dtype=dtype, device=device)
    weights = weights / weights.sum()
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    total_batches = cfg.max_epochs * cfg.batches_per_epoch
    budget = cfg.time_budget_s
    # Measured costs that a time budget must leave room for: one batch, the end of an epoch
    # (validation), and the final refit (the validation fit's time scaled to the whole training set).
    t_batch = t_epoch_end = refit_estimate = 0.0
    if budget is not None:
        t = _clock()
        _, _, t_fit = validate()
        t_epoch_end = _clock() - t
        refit_estimate = t_fit * len(train_set) / len(refit_part) if final_refit else 0.0
    # Set once the time budget is projected to end training before max_epochs; until then the schedule
    # follows the batch count alone, so a run that the budget does not cut is independent of timing.
    time_binds = False

    def seconds_left() -> float:
        return budget - (_clock() - t_start) - t_epoch_end - refit_estimate

    def progress(i: int) -> float:
        # Whichever budget runs out first sets the schedule, so a time-limited run still anneals.
        done = i / total_batches
        if time_binds:
            done = max(done, (_clock() - t_start) / max(budget - t_epoch_end - refit_estimate, 1e-9))
        return min(done, 1.0)

    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda i: cfg.lr_final_fraction + (1 - cfg.lr_final_fraction) * 0.5 * (1 + math.cos(math.pi * progress(i)))
    )
    is_autoencoder = hasattr(model, "decoder")

    result = TrainResult()
    best_state = copy.deepcopy(model.state_dict())
    last_state = best_state
    first_epoch, elapsed_before = 0, 0.0
    if resume is not None:
        import json

        state = _load_state(resume, model, cfg)
        model.load_state_dict(state["model"])
        best_state = state["best"]
        last_state = copy.deepcopy(model.state_dict())
        optimiser.load_state_dict(state["optimiser"])
        schedule.load_state_dict(state["schedule"])
        rng.bit_generator.state = json.loads(state["rng"])
        result = TrainResult(**json.loads(state["result"]))
        first_epoch = state["epoch"] + 1
        elapsed_before = result.history[-1]["time_s"] if result.history else 0.0
        t_start -= elapsed_before
    bar = None
    if cfg.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.max_epochs, desc=f"train {type(model).__name__}", unit="epoch", leave=False)
    try:
        if bar is not None:
            bar.update(first_epoch)
        out_of_time = False
        for epoch in range(first_epoch, cfg.max_epochs):
            t_epoch = _clock()
            model.train()
            losses = []
            for b in range(cfg.batches_per_epoch):
                # A batch starts only if it, the epoch's validation and the refit fit in the budget
                # (the very first batch always runs: a model needs one step to be a model at all).
                if budget is not None and (epoch > first_epoch or b > 0) and seconds_left() < t_batch:
                    out_of_time = True
                    break
                t = _clock()
                if equal:
                    traj = rng.integers(0, len(train_set), cfg.batch_size)
                    start = rng.integers(0, train_set.n_steps - H + 1, cfg.batch_size)
                else:
                    window = rng.integers(0, cumulative[-1], cfg.batch_size)
                    traj = np.searchsorted(cumulative, window, side="right")
                    start = window - (cumulative[traj] - windows[traj])
                traj, start = torch.as_tensor(traj, device=device), torch.as_tensor(start, device=device)
                steps = start[:, None] + torch.arange(H + 1, device=device)[None, :]
                xw = x_train[x_start[traj][:, None] + steps]
                uw = u_train[u_start[traj][:, None] + steps[:, :H]]
                z, uu, z_next, z_all = _pairs(model, xw, uw)
                fit = fit_koopman(z, uu, z_next, ridge=cfg.ridge)
                K, B = fit.K.to(dtype), fit.B.to(dtype)
                pred = model.rollout(xw[:, 0], uw, correct=True, K=K, B=B)[:, 1:]
                per_step = (((pred - xw[:, 1:]) / model.norm_std) ** 2).mean(dim=(0, 2))
                loss = (weights * per_step).sum()
                if cfg.lifted_weight:
                    lifted = model.rollout(xw[:, 0], uw, correct=False, K=K, B=B)[:, 1:]
                    loss = loss + cfg.lifted_weight * (weights * (((lifted - xw[:, 1:]) / model.norm_std) ** 2).mean(dim=(0, 2))).sum()
                if cfg.linearity_weight:
                    loss = loss + cfg.linearity_weight * ((model.step(z, uu, K, B) - z_next) ** 2).mean()
                if is_autoencoder and cfg.reconstruction_weight:
                    recon = model.project(z_all.reshape(-1, z_all.shape[-1]))
                    loss = loss + cfg.reconstruction_weight * (((recon - xw.reshape(-1, xw.shape[-1])) / model.norm_std) ** 2).mean()
                if cfg.stability_weight:
                    radius = torch.linalg.eigvals(fit.K).abs()
                    loss = loss + cfg.stability_weight * (torch.relu(radius - 1.0) ** 2).sum()
                if not torch.isfinite(loss):
                    model.to(torch.float64)
                    model.load_state_dict(best_state)
                    raise TrainingDivergedError(f"training loss became non-finite at epoch {epoch}; the model holds the best weights (epoch {result.best_epoch})")
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                optimiser.step()
                schedule.step()
                losses.append(float(loss.detach()))
                t_batch = max(t_batch, _clock() - t) if b == 0 and epoch == first_epoch else 0.8 * t_batch + 0.2 * (_clock() - t)
                if budget is not None and not time_binds:
                    done = (epoch - first_epoch) * cfg.batches_per_epoch + b + 1
                    left = total_batches - first_epoch * cfg.batches_per_epoch - done
                    time_binds = left * (t_batch + t_epoch_end / cfg.batches_per_epoch) > seconds_left()
            if not losses:
                result.stop_reason = f"time budget of {budget} s reached (another batch and the refit would not fit)"
                break

            model.eval()
            t = _clock()
            fit, val, t_fit = validate()
            t_epoch_end = _clock() - t
            elapsed = _clock() - t_start
            if final_refit:
                refit_estimate = t_fit * len(train_set) / len(refit_part)
            result.history.append({"epoch": epoch, "loss": float(np.mean(losses)), "validation_rmse": val, "time_s": elapsed,
                                   "lr": optimiser.param_groups[0]["lr"], "batches": len(losses), "threads": torch.get_num_threads()})
            last_state = copy.deepcopy(model.state_dict())
            if val < result.best_validation_rmse:
                result.best_validation_rmse, result.best_epoch = val, epoch
                best_state = last_state
                if cfg.checkpoint:
                    _write_checkpoint(model, fit, train_set.dt, cfg, result)
            if bar is not None:
                if time_binds:  # the bar counts to the epoch the budget is projected to end at
                    epoch_s = (_clock() - t_epoch)
                    bar.total = min(cfg.max_epochs, epoch + 1 + max(int(seconds_left() / max(epoch_s, 1e-9)), 0))
                bar.update(1)
                bar.set_postfix(loss=f"{np.mean(losses):.3e}", val_rmse=f"{val:.3e}", best=f"{result.best_validation_rmse:.3e}")
            if cfg.checkpoint:
                _save_state(cfg.checkpoint + ".state", model, best_state, optimiser, schedule, rng, epoch, result, cfg)
            if on_epoch is not None:
                on_epoch(model, result)
            if epoch - result.best_epoch >= cfg.patience:
                result.stop_reason = f"early stop: no validation improvement for {cfg.patience} epochs"
                break
            if out_of_time or (budget is not None and seconds_left() < t_batch):
                result.stop_reason = f"time budget of {budget} s reached (another batch and the refit would not fit)"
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
    model.load_state_dict(best_state if cfg.keep == "best" else last_state)
    if final_refit:
        t_refit = _clock()
        left = None if budget is None else budget - (_clock() - t_start)
        result.condition_number = refit(model, train_set, ridge=cfg.ridge, radius=stable_radius(cfg.spectral_radius), time_limit_s=left)
        result.refit_s = _clock() - t_refit
        result.spectral_radius = float(torch.linalg.eigvals(model.K).abs().max())
        _check_radius(result, cfg.spectral_radius)
    result.wall_time_s = _clock() - t_start
    return result


def train_model(model_config: ModelConfig, train_set: Dataset, validation_set: Dataset, config: TrainConfig | None = None,
                members: int = 1) -> tuple[KoopmanNet, TrainResult]:
    """Build and train a model from its config: one network by `train` (weights seeded with
    ``config.seed``), or with ``members > 1`` an RLDK of that many by `train_ensemble`."""
    cfg = config or TrainConfig()
    if members > 1:
        return train_ensemble(model_config, train_set, validation_set, cfg, members=members)
    net = build_model(model_config, seed=cfg.seed)
    return net, train(net, train_set, validation_set, cfg)


def _merge_seconds(model_config: ModelConfig, train_set: Dataset, members: int) -> float:
    """Time to keep back for `train_ensemble`'s merge, measured on this machine: `refit` of
    `members` untrained members (which cost what trained ones do) on 100 trajectories, scaled to
    the whole training set, plus the stable-rows solve (its first L-BFGS run, about a second) and
    the merged model's validation rollout; with a 50 % margin."""
    sample = train_set.subset(np.arange(min(100, len(train_set))))
    probe = stack_members([build_model(model_config, seed=i) for i in range(members)])
    t = _clock()
    refit(probe, sample)
    refit_all = (_clock() - t) * len(train_set) / len(sample)
    return 1.5 * (refit_all + 1.0 + 0.15 * members)


def train_ensemble(model_config: ModelConfig, train_set: Dataset, validation_set: Dataset, config: TrainConfig | None = None,
                   members: int = DEFAULT_MEMBERS, on_epoch=None) -> tuple[RLDK, TrainResult]:
    """Train `members` RLDK networks independently and merge them into one RLDK.

    Member i is `train` with seed ``config.seed + i`` and an equal share of the time budget (less a
    reserve for the merge, measured on this machine before training); the merged model's ψ is the members' ψ side by side and its state rows
    are the average of the members' least-squares fits, so its corrected one-step map is the mean
    of theirs. Averaging cuts the part of the error that differs from run to run, which on noisy
    data is most of it (README, "Training"). `refit` then fits the observable rows on all
    observables, within ``config.spectral_radius``.

    Returns the merged model and a `TrainResult` whose history runs through the members in turn
    (entries carry ``"member"``), ending with the merged model's validation RMSE. With
    ``config.checkpoint``, member i writes its own (``name.member{i}.npz``); resuming is per member
    with `train`. Ctrl-C ends training at the current member, which keeps its best weights, and
    merges the members trained so far.
    """
    cfg = config or TrainConfig()
    if members < 1:
        raise ValueError(f"members: expected >= 1, got {members}")
    if model_config.kind != "rldk" or model_config.members != 1:
        raise ValueError("model_config: expected a single-member RLDK config (kind='rldk', members=1); members are set here")
    t_start = _clock()
    # At most half the budget is kept back, so that a short budget still trains members.
    reserve = min(_merge_seconds(model_config, train_set, members), 0.5 * cfg.time_budget_s) if cfg.time_budget_s is not None else 0.0
    nets, results = [], []
    for i in range(members):
        budget = None
        if cfg.time_budget_s is not None:
            budget = (cfg.time_budget_s - (_clock() - t_start) - reserve) / (members - i)
            if budget <= 0 and nets:
                break
            budget = max(budget, 1e-9)  # the first member trains at least one batch
        checkpoint = None
        if cfg.checkpoint:
            path = Path(cfg.checkpoint)
            checkpoint = str(path.with_name(f"{path.stem}.member{i}{path.suffix}"))
        member_cfg = replace(cfg, seed=cfg.seed + i, time_budget_s=budget, checkpoint=checkpoint)
        net = build_model(model_config, seed=cfg.seed + i)
        res = train(net, train_set, validation_set, member_cfg, on_epoch=on_epoch, final_refit=False)
        nets.append(net)
        results.append(res)
        if res.stop_reason.startswith("interrupted"):
            break

    if len(nets) < members and not (results and results[-1].stop_reason.startswith("interrupted")):
        warnings.warn(f"time budget of {cfg.time_budget_s} s trained only {len(nets)} of {members} ensemble members "
                      f"(the merge keeps {reserve:.1f} s); give a larger budget or fewer members", BudgetWarning, stacklevel=2)
    model = stack_members(nets)
    t_refit = _clock()
    # What is left of the budget, less about a second for the merged model's validation rollout.
    left = None if cfg.time_budget_s is None else cfg.time_budget_s - (_clock() - t_start) - 1.0
    condition = refit(model, train_set, ridge=cfg.ridge, radius=stable_radius(cfg.spectral_radius), time_limit_s=left)
    refit_s = _clock() - t_refit
    x_val, u_val = _validation_windows(validation_set, cfg.validation_trajectories, "cpu", torch.float64)
    val = _validation_rmse(model, x_val, u_val, model.K, model.B)

    history, offset = [], 0.0
    for i, res in enumerate(results):
        history += [{**h, "member": i, "time_s": h["time_s"] + offset} for h in res.history]
        offset += res.wall_time_s
    wall = _clock() - t_start
    history.append({"epoch": len(history), "member": "merged", "loss": None, "validation_rmse": val, "time_s": wall, "lr": None})
    reasons = "; ".join(f"member {i}: {r.stop_reason}" for i, r in enumerate(results))
    result = TrainResult(history=history, best_epoch=len(history) - 1, best_validation_rmse=val, wall_time_s=wall,
                         stop_reason=f"{len(results)} members merged ({reasons})", condition_number=condition,
                         spectral_radius=float(torch.linalg.eigvals(model.K).abs().max()), refit_s=refit_s)
    _check_radius(result, cfg.spectral_radius)
    return model, result
