"""What a training run is asked to do (`TrainConfig`) and what it did (`TrainResult`)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field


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
