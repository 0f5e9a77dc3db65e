"""What a training run is asked to do (`TrainConfig`) and what it did (`TrainResult`)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from ..validation import VALIDATION_STEPS

DEFAULT_HORIZON = 60


@dataclass
class TrainConfig:
    """Hyper-parameters of `train` (defaults: the RLDK setting used for the pendulum reproduction;
    each field's comment below says more, docs/training.md when to change it).

    Parameters
    ----------
    horizon : int, optional
        Steps of the multi-step loss (None: 60, or the median trajectory's length if shorter).
    batch_size, batches_per_epoch : int
        Windows per batch and batches per epoch.
    max_epochs : int
        The epoch budget.
    time_budget_s : float, optional
        The time budget of the whole run, its final refit included (None: epochs only).
    lr, lr_final_fraction, weight_decay : float
        Adam's rate, the cosine schedule's end as a fraction of it, and weight decay.
    ridge : float
        The least squares' ridge.
    lstsq_windows : int, optional
        Fit each batch's [K B] on its first that many windows only.
    horizon_decay, linearity_weight, lifted_weight, reconstruction_weight, stability_weight : float
        The loss's step weighting and its optional terms.
    spectral_radius : float, "auto" or None
        The refit's bound on ρ(K).
    rollout_fit_iterations : int or "auto"
        The rollout fit of the state rows (0: none).
    rollout_fit_windows : int
        Its training windows.
    validation_trajectories, validation_horizon : int
        The validation score's trajectories and window length.
    refit_trajectories : int
        The per-epoch refit's sample.
    patience : int
        Epochs without a better validation score before stopping.
    seed : int
        Weights and sampling.
    device : str
        ``"cpu"`` or ``"cuda"``.
    threads : int, optional
        Torch threads (None: chosen from the machine's load every epoch).
    progress : bool
        A progress bar.
    checkpoint : str, optional
        Keep the best model here and the run's state beside it.
    keep : {"last", "best"}
        The final weights.
    dtype : {"float32", "float64"}
        The network's arithmetic.
    objective, operator, prediction_weight, infinity_weight, corrected_weight, warmup_epochs, horizon_start
        The autoencoder's objective (`TrainConfig.autoencoder`).
    """

    # Why these defaults, on the noisy pendulum: the multi-step loss is floored by process noise, so
    # big batches and an annealed rate matter most (docs/studies/training.md compares horizons and batch
    # sizes); validation RMSE over noisy trajectories is nearly flat and picks early epochs, so the
    # final annealed weights are kept (keep="last"), not the validation-best.

    # Steps of the multi-step loss. None: DEFAULT_HORIZON, or the median trajectory length where
    # that is shorter (`TrainResult.horizon` says which). Trajectories shorter than the horizon are
    # windows of their own length.
    horizon: int | None = None
    batch_size: int = 2048
    batches_per_epoch: int = 3
    max_epochs: int = 400
    time_budget_s: float | None = 60.0
    lr: float = 3e-3
    lr_final_fraction: float = 0.01
    weight_decay: float = 0.0
    ridge: float = 1e-9
    # Windows of each batch whose one-step pairs fit [K B] (the first drawn; None: all of them). The
    # loss still rolls out every window. Fewer make a step cheaper and less accurate (docs/studies/training.md).
    lstsq_windows: int | None = None
    horizon_decay: float = 1.0
    linearity_weight: float = 0.0
    lifted_weight: float = 0.0
    reconstruction_weight: float = 1.0
    stability_weight: float = 1.0
    # A bound on ρ(K) for the final refit, None for plain least squares; "auto": 0.999, or the growth of
    # the linear fit's real mode where that is above 1 (an unstable equilibrium; see `stable_radius`).
    spectral_radius: float | str | None = "auto"
    # L-BFGS iterations of a final fit of the state rows of [K B] (all a corrected rollout reads) on
    # the corrected rollouts of `rollout_fit_windows` training windows of the training horizon, after
    # the least-squares refit; kept only where it lowers the validation score (RLDK; 0: off).
    # "auto": 30 where a short probe half-way through training lowers the validation score by 2 %
    # (noise-free simulator data: InvertedPendulum-v5), none where it does not (the noisy pendulum),
    # with at most 40 % of the time budget (docs/training.md, "A rollout fit of the state rows").
    rollout_fit_iterations: int | str = "auto"
    rollout_fit_windows: int = 8000
    validation_trajectories: int = 400
    # The validation score (early stopping, keep="best", sweeps): the RMSE of corrected rollouts of
    # this many steps from every 5th state of the validation trajectories; None: whole trajectories
    # from their first states. Short windows rank models by their 2 s test error where whole noisy
    # trajectories cannot (docs/training.md, "The validation score").
    validation_horizon: int | None = VALIDATION_STEPS
    refit_trajectories: int = 800
    patience: int = 60
    seed: int = 0
    device: str = "cpu"
    threads: int | None = None
    progress: bool = True
    checkpoint: str | None = None
    keep: str = "last"
    # The network's precision in training; the least squares, the final refit and the model are float64.
    dtype: str = "float32"
    # The loss: "corrected" (RLDK's recursive multi-step loss with re-lifting) or "lusch" (the
    # deep-Koopman terms of Lusch et al. 2018: reconstruction, multi-step prediction and latent
    # linearity of the pure lifted rollout, an L∞ term; see `koopfast.learn.objectives`).
    objective: str = "corrected"
    # [K B]: "lstsq", fitted per batch by differentiable least squares, or "trained", parameters
    # optimised with the network (initialised by least squares on the first batch, no final refit).
    operator: str = "lstsq"
    prediction_weight: float = 1.0
    infinity_weight: float = 0.0
    # objective "lusch": the weight of the corrected (re-lifted) H-step state error added to its terms.
    corrected_weight: float = 0.0
    # Epochs at the start that train the reconstruction alone (objective "lusch").
    warmup_epochs: int = 0
    # A growing horizon: from horizon_start steps to `horizon` over the first half of training
    # (by the batch count, or the clock when the time budget binds); None: `horizon` throughout.
    horizon_start: int | None = None

    @classmethod
    def autoencoder(cls, **overrides) -> TrainConfig:
        """The autoencoder's own defaults, chosen on validation data of the noisy pendulum
        (docs/studies/training.md has the study)."""
        return cls(**{**AUTOENCODER_DEFAULTS, **overrides})

    @classmethod
    def for_kind(cls, kind: str, **overrides) -> TrainConfig:
        """The defaults of a model kind ("rldk": `TrainConfig()`, "autoencoder": `autoencoder()`)."""
        return cls.autoencoder(**overrides) if kind == "autoencoder" else cls(**overrides)

    def to_dict(self) -> dict:
        return asdict(self)


# Chosen by 60 s runs on the noisy pendulum, scored by the 2 s corrected error on 300 noise-free
# validation starts (not the reproduction's test starts); docs/studies/training.md has the table. Small
# batches and many of them per validation matter most: with RLDK's shape (3 batches of 2048 windows
# per epoch) the autoencoder makes too few steps in its budget.
AUTOENCODER_DEFAULTS: dict = {
    "objective": "lusch",
    "operator": "lstsq",
    "horizon": 30,
    "horizon_start": 5,
    "warmup_epochs": 5,
    "batch_size": 256,
    "batches_per_epoch": 50,
    "validation_trajectories": 100,
    "lr": 3e-3,
    "dtype": "float32",
    "reconstruction_weight": 1.0,
    "prediction_weight": 1.0,
    "linearity_weight": 1.0,
    "infinity_weight": 1e-3,
    "stability_weight": 0.0,
    "spectral_radius": None,
    "patience": 400,
}


@dataclass
class TrainResult:
    """What `train` did: per-epoch history, the best validation RMSE and why it stopped.

    Parameters
    ----------
    history : list of dict
        Per epoch: loss, validation RMSE, seconds.
    best_epoch, best_validation_rmse
        The best epoch by the validation score, and its score.
    stop_reason : str
        Why training stopped.
    wall_time_s, refit_s : float
        The run's and its final refit's seconds.
    condition_number, spectral_radius : float
        Of the final refit's Gram matrix and K.
    horizon : int
        The training horizon used.
    rollout_fit : dict
        The rollout fit's (and its probe's) record.
    architectures, architecture
        `train_architectures`' candidates and the one kept.
    candidates, kept
        `train_default`'s candidates and the one kept.
    candidate_models : dict
        `train_default`'s candidates' models by name, each that was made (the kept one is the model
        it returns): to compare them on data of your own or to use another.
    """

    history: list[dict] = field(default_factory=list)
    best_epoch: int = -1
    best_validation_rmse: float = math.inf
    stop_reason: str = ""
    wall_time_s: float = 0.0
    condition_number: float = math.nan
    spectral_radius: float = math.nan
    refit_s: float = math.nan
    horizon: int = 0  # the training horizon used (see `TrainConfig.horizon`)
    # `TrainConfig.rollout_fit_iterations`: whether the fit was kept, the validation scores before and
    # after, the iterations run, its windows and steps, and its seconds (empty where none ran).
    rollout_fit: dict = field(default_factory=dict)
    # `train_architectures`: every candidate tried (name, overrides, score, epochs, seconds) and the one kept.
    architectures: list[dict] = field(default_factory=list)
    architecture: str = ""
    # `train_default`: every model compared (name, kind, validation score, control checks, seconds,
    # settings) and the name of the one kept.
    candidates: list[dict] = field(default_factory=list)
    kept: str = ""
    candidate_models: dict = field(default_factory=dict, repr=False)
    # Recoveries from a non-finite loss or gradient (`trainer.RECOVERIES`): epoch, batch, what went
    # non-finite, and the ridge and learning-rate factor trained with after it.
    recoveries: list[dict] = field(default_factory=list)
