"""`koopfast reproduce pendulum`: the paper's experiment end to end, plus what the paper left out.

Stages (each timed, written into ``results.json``):

1. the paper's dataset (8000 noisy pendulum trajectories; `--quick`: fewer);
2. RLDK (two networks trained in turn and merged), RLDK as one network, the paper-size RLDK and
   the deep-Koopman autoencoder, each trained for the same wall-clock budget; DMDc, EDMDc
   (polynomial dictionary), EDMDc on random Fourier features and on Gaussian RBFs (hyper-parameters
   chosen on noise-free validation starts) and EDMDc on the pendulum's exact model structure
   (`pendulum_dictionary`: the noise floor of the data) fitted by least squares; and the model a
   user gets by default (`train_default`, the same budget for its tuning, fits and networks);
3. accuracy on fresh noise-free test starts: corrected and pure lifted rollouts, u = 0 and random
   u, one-step error, RMSE against horizon;
4. LQR on the true pendulum from the six starts (RLDK, the paper-size RLDK, `train_default`'s
   model, the tuned dictionaries and DMDc): the paper's lifted design (Q = diag(I, 0), R = 1,
   continuous time) and koopfast's default, the linearised design, tuned for |u| <= 5;
5. the tuned designs over training seeds of the main RLDK;
6. RLDK and `train_default` against the tuned dictionaries over dataset seeds (equal data, the
   same test starts);
7. training efficiency on the clock: test error against wall-clock time and epochs for RLDK and
   the autoencoder at their own defaults, over training seeds, with time per epoch and peak memory;
8. a process-noise sweep, and upright stabilisation (a model trained around θ = π, LQR with
   saturation on the true plant);
9. MPC tracking θ_ref = 1.2 sin 0.5t under |u| <= 2.5 from the six starts: MPC on the exact RK4
   model, on DMDc, on the tuned Fourier features and on RLDK with each predictor, and the LQR.

Each stage is one function of `koopfast.study.stages`; `run` returns a `Reproduction`.

Outputs in the folder: ``results.json``, ``report.md``, the model files, the dataset and PNG figures.
Every file is written atomically.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from .._io import atomic_write, jsonable
from ..systems import make_system
from . import stages
from .report import render_report
from .settings import LQR_DESIGNS, LQR_STARTS, ReproduceConfig

__all__ = ["LQR_DESIGNS", "LQR_STARTS", "ReproduceConfig", "Reproduction", "run"]


@dataclass
class Reproduction:
    """What `run` measured, stage by stage (the sections of ``results.json``); stages not run are None."""

    config: dict
    versions: dict
    command: str
    timings_s: dict = field(default_factory=dict)
    dataset: dict | None = None
    training: dict | None = None
    training_speed: dict | None = None
    accuracy: dict | None = None
    error_vs_horizon_u0: dict | None = None
    lqr: dict | None = None
    control_seeds: dict | None = None
    dataset_seeds: dict | None = None
    efficiency: dict | None = None
    noise_sweep: dict | None = None
    upright: dict | None = None
    mpc_tracking: dict | None = None
    figures: list = field(default_factory=list)

    def to_dict(self) -> dict:
        """The sections that were run, as ``results.json`` holds them."""
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}


def run(out_dir, config: ReproduceConfig | None = None) -> Reproduction:
    """Run the reproduction into `out_dir` (``results.json``, ``report.md``, models, dataset, figures)."""
    from .figures import write_figures

    cfg = config or ReproduceConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    system = make_system("pendulum", {})
    t_all = clock = time.perf_counter()
    command = "koopfast reproduce pendulum" + (" --quick" if cfg.quick else "")
    res = Reproduction(config=asdict(cfg), versions=stages.versions(), command=command)

    def timed(stage: str) -> None:
        nonlocal clock
        res.timings_s[stage] = time.perf_counter() - clock
        clock = time.perf_counter()

    res.dataset, split = stages.dataset_stage(cfg, system, out)
    timed("dataset")
    res.training, models, tracked = stages.training_stage(cfg, system, split, out)
    res.training_speed = stages.training_speed(res.training)
    timed("training")
    res.accuracy, res.error_vs_horizon_u0, rollouts = stages.accuracy_stage(cfg, system, models, split.train.dt)
    timed("evaluation")
    res.lqr, tuned_loops = stages.lqr_stage(cfg, system, models)
    timed("lqr")
    drawn = stages.FigureData(rollouts, split.train, models, tuned_loops)
    if "control_seeds" in cfg.stages:
        res.control_seeds = stages.control_seeds_stage(cfg, system, split, models)
        timed("control_seeds")
    if "dataset_seeds" in cfg.stages:
        res.dataset_seeds = stages.dataset_seeds_stage(cfg, system, models, rollouts.test)
        timed("dataset_seeds")
    if "efficiency" in cfg.stages:
        res.efficiency = stages.efficiency_stage(cfg, system, split, models, rollouts, tracked)
        timed("efficiency")
    if "sweep" in cfg.stages:
        res.noise_sweep = stages.noise_sweep_stage(cfg, system, models)
        timed("noise_sweep")
    if "upright" in cfg.stages:
        res.upright, drawn.upright = stages.upright_stage(cfg, system)
        timed("upright")
    if "mpc_tracking" in cfg.stages:
        res.mpc_tracking, drawn.tracking = stages.mpc_tracking_stage(cfg, system, models)
        timed("mpc_tracking")

    stages.log("figures and report")
    res.figures = write_figures(out, res.to_dict(), drawn)
    res.timings_s["total"] = time.perf_counter() - t_all
    payload = json.dumps(jsonable(res.to_dict()), indent=1, allow_nan=False)
    atomic_write(out / "results.json", lambda f: f.write(payload.encode()))
    report = render_report(res.to_dict())
    atomic_write(out / "report.md", lambda f: f.write(report.encode()))
    stages.log(f"done in {res.timings_s['total']:.0f} s; wrote {out / 'report.md'}")
    return res
