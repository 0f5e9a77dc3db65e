"""What the reproduction runs: its configuration, the paper's six LQR starts and the LQR designs."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .._defaults import DEFAULT_MEMBERS
from ..systems import PROTOCOLS

# The paper's six starts and the pendulum's control defaults (`koopfast.systems.PROTOCOLS`).
_CONTROL = PROTOCOLS["pendulum"]["control"]
LQR_STARTS = _CONTROL["starts"]
# The paper's design (lifted, Q = diag(I, 0)), and the design koopfast uses by default, tuned for
# settling within 4 s under |u| <= 5 (linearised); the tuned lifted design for comparison.
LQR_DESIGNS: dict[str, dict[str, Any]] = {
    "paper": {"Q": [1.0, 1.0], "u_max": None, "design": "lifted", "design_radius": None},
    "tuned": {"Q": _CONTROL["Q"], "u_max": _CONTROL["u_max"], "design": "linearised", "design_radius": None},
    "tuned, lifted": {"Q": _CONTROL["Q"], "u_max": _CONTROL["u_max"], "design": "lifted", "design_radius": 0.995},
}
# T1 of the MPC study (benches/bench_mpc_tracking.py): θ_ref = a sin(ω t) under |u| <= u_max, every
# controller with these weights on (θ − θ_ref, θ̇ − θ̇_ref) and u − u_ff, horizon 0.5 s.
MPC_TRACKING: dict[str, Any] = {"amplitude": 1.2, "omega": 0.5, "u_max": 2.5, "Q": [10.0, 0.1], "R": 0.1, "horizon": 50}
# The contenders of the tracking stage: (label, model, design_mpc arguments); "plant" marks the exact model.
MPC_CONTENDERS: list[tuple[str, str, dict[str, Any]]] = [
    ("MPC, exact model", "DMDc", {"predictor": "exact", "plant": True}),
    ("MPC, DMDc", "DMDc", {"predictor": "lifted"}),
    ("MPC, RFF lifted", "EDMDc (Fourier features)", {"predictor": "lifted"}),
    ("LQR (RLDK, linearised, feed-forward)", "RLDK", {"predictor": "linearised", "horizon": 1}),
    ("MPC, RLDK lifted", "RLDK", {"predictor": "lifted"}),
    ("MPC, RLDK linearised", "RLDK", {"predictor": "linearised"}),
    ("MPC, RLDK corrected", "RLDK", {"predictor": "corrected"}),
]


@dataclass
class ReproduceConfig:
    """Sizes and budgets of the reproduction (defaults: the full run; `quick()` for a smoke run)."""

    n_trajectories: int = 8000
    # Training seconds per network (the paper's own budget); None trains to the epoch caps in `train` /
    # `sweep_train` alone.
    budget_s: float | None = 30.0
    test_starts: int = 1000
    edmd_degree: int = 5
    lqr_seconds: float = 20.0
    # The MPC tracking stage: seconds on the true pendulum, and the first seconds left out of its
    # error (the catch-up at the input bound every model shares).
    mpc_seconds: float = 12.0
    mpc_settle_s: float = 3.0
    sweep_noise: tuple = (0.0, 1e-4, 1e-3, 1e-2)
    sweep_trajectories: int = 2000
    sweep_budget_s: float | None = 10.0
    # TrainConfig overrides for the paper and upright stages (none: the defaults, made for 60 s budgets).
    train: dict = field(default_factory=dict)
    # 10 s is too short for the default 2048-window batches (a few steps): smaller batches, more steps.
    sweep_train: dict = field(default_factory=lambda: {"batch_size": 512, "batches_per_epoch": 20})
    upright_trajectories: int = 4000
    upright_budget_s: float | None = 30.0
    upright_u_max: float = 3.0
    # RLDK networks merged by `train_ensemble` into the main model (the sweep and upright stages
    # train one); with more than one, "RLDK (one network)" is trained beside it on the same budget.
    members: int = DEFAULT_MEMBERS
    seed: int = 0
    threads: int | None = None
    quick: bool = False
    # Extra training seeds of the main RLDK for the control stage's seed spread (beside `seed`).
    control_seeds: tuple = (1, 2, 3, 4)
    control_random_starts: int = 200
    # The fixed dictionaries' grid, searched on this many noise-free validation starts.
    dictionary_features: tuple = (50, 100, 200)
    dictionary_length_scales: tuple = (0.5, 1.0, 2.0)
    dictionary_ridges: tuple = (1e-8, 1e-5)
    dictionary_validation_starts: int = 300
    # Dataset seeds of the accuracy comparison of RLDK and the dictionaries (beside `seed`).
    dataset_seeds: tuple = (1, 2, 3, 4)
    # Training seeds of the training-efficiency study (RLDK as one network and the autoencoder), and
    # the bounded test starts its checkpoints are scored on (the first ones; scoring all 975 cost
    # about as much as a training run).
    efficiency_seeds: tuple = (0, 1, 2)
    efficiency_test_starts: int = 300
    stages: list = field(
        default_factory=lambda: [
            "paper",
            "control_seeds",
            "dataset_seeds",
            "efficiency",
            "sweep",
            "upright",
            "mpc_tracking",
        ]  # fmt: skip
    )

    @classmethod
    def quick_run(cls, **overrides) -> ReproduceConfig:
        # Epoch caps and no time budgets, so a quick run trains the same on any machine, loaded or not.
        base = dict(
            n_trajectories=1000,
            budget_s=None,
            test_starts=30,
            edmd_degree=3,
            lqr_seconds=10.0,
            mpc_seconds=3.0,
            mpc_settle_s=1.0,
            sweep_trajectories=300,
            sweep_budget_s=None,
            upright_trajectories=600,
            upright_budget_s=None,
            quick=True,
            control_seeds=(1,),
            control_random_starts=50,
            dictionary_features=(20,),
            dictionary_length_scales=(1.0,),
            dictionary_ridges=(1e-8,),
            dictionary_validation_starts=30,
            dataset_seeds=(1,),
            efficiency_seeds=(0,),
            train={"batch_size": 512, "batches_per_epoch": 4, "max_epochs": 3},
            sweep_train={"batch_size": 256, "batches_per_epoch": 5, "max_epochs": 2},
        )
        return cls(**{**base, **overrides})
