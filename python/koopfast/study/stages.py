"""The stages of the reproduction (`reproduce.run` calls them in order) and their helpers. Each
stage takes the configuration and what earlier stages made, and returns its part of the results
(plain values, as written to ``results.json``) and, where later stages or the figures need them,
the runs themselves as typed records (`TestRollouts`, `LQRStudy`, `TrackingRuns`)."""

from __future__ import annotations

import copy
import platform
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._core import __version__
from ..baselines import fit_baseline, pendulum_dictionary, tune_edmdc_features
from ..control import design_lqr
from ..data import Dataset
from ..errors import ControlDesignError
from ..evaluate import Evaluation, capped, evaluate, fresh_trajectories
from ..generate import generate_dataset
from ..loops import ClosedLoopResult, closed_loop
from ..mpc import design_mpc
from .memory import PeakMemory
from .settings import LQR_DESIGNS, LQR_STARTS, MPC_CONTENDERS, MPC_TRACKING, ReproduceConfig


def versions() -> dict:
    import importlib.metadata as md

    out: dict[str, str | None] = {
        "koopfast": __version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor(),
    }
    for pkg in ("numpy", "scipy", "control", "torch", "matplotlib"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def log(message: str) -> None:
    print(f"[koopfast reproduce] {message}", flush=True)


def limit(budget_s: float | None, overrides: dict) -> str:
    """How long a network trains, in words."""
    return f"{budget_s:g} s" if budget_s is not None else f"{overrides.get('max_epochs', 'max_epochs')} epochs"


def train_network(
    kind_config, train_set, val_set, budget_s: float | None, threads, seed: int, overrides: dict, members: int = 1
):
    from ..learn import TrainConfig, to_koopman_model, train_model

    cfg = TrainConfig.for_kind(kind_config.kind, time_budget_s=budget_s, threads=threads, seed=seed, **overrides)
    # Warnings (a missed spectral-radius bound, a shrunk ensemble) are logged and kept in the results.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        net, result = train_model(kind_config, train_set, val_set, cfg, members=members)
    for w in caught:
        log(f"warning: {w.message}")
    info = {
        "train_config": cfg.to_dict(),
        "members": members,
        "wall_time_s": result.wall_time_s,
        "warnings": [str(w.message) for w in caught],
    }
    return to_koopman_model(net, train_set.dt, info, data=train_set), result


# The model a user gets by default (`train_default`), in the accuracy, LQR and dataset-seed tables.
DEFAULT = "train_default"


def train_default_model(train_set, val_set, budget_s: float | None, threads, seed: int, overrides: dict):
    """`train_default` under the networks' budget (the whole default's: its tuning, fits and networks),
    warnings logged and kept as `train_network`'s; returns the model and its `TrainResult`."""
    from ..learn import TrainConfig, train_default

    cfg = TrainConfig(time_budget_s=budget_s, threads=threads, seed=seed, **overrides)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model, result = train_default(train_set, val_set, cfg)
    for w in caught:
        log(f"warning: {w.message}")
    log(f"{DEFAULT} kept {result.kept}")
    model.info = {**model.info, "warnings": [str(w.message) for w in caught]}
    return model, result


# The networks of the efficiency stage, each trained alone at its kind's defaults.
EFFICIENCY_CONTENDERS: dict[str, dict[str, Any]] = {"RLDK (one network)": {}, "autoencoder": {"kind": "autoencoder"}}


def train_tracked(name: str, train_set, val_set, cfg: ReproduceConfig, seed: int):
    """`train_network` of the efficiency contender `name` (one network), with every epoch's weights
    kept and the peak memory growth measured, for the efficiency stage: the training stage's run of
    it (seed `cfg.seed`) is also that stage's, so it trains once. Returns the model and the record."""
    from ..learn import ModelConfig, TrainConfig, build_model, to_koopman_model, train

    mcfg = ModelConfig(**EFFICIENCY_CONTENDERS[name])
    tcfg = TrainConfig.for_kind(mcfg.kind, time_budget_s=cfg.budget_s, threads=cfg.threads, seed=seed, **cfg.train)
    net = build_model(mcfg, seed=seed)
    kept: list = []

    def keep(model, result) -> None:
        kept.append((result.history[-1], copy.deepcopy(model.state_dict())))

    with warnings.catch_warnings(record=True) as caught, PeakMemory() as memory:
        warnings.simplefilter("always")
        result = train(net, train_set, val_set, tcfg, on_epoch=keep)
    for w in caught:
        log(f"warning: {w.message}")
    info = {
        "train_config": tcfg.to_dict(),
        "members": 1,
        "wall_time_s": result.wall_time_s,
        "warnings": [str(w.message) for w in caught],
    }
    model = to_koopman_model(net, train_set.dt, info, data=train_set)
    return model, {"result": result, "kept": kept, "memory_mib": memory.growth_mib, "config": tcfg, "model": mcfg}


def pointwise_rmse(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> np.ndarray:

    with np.errstate(invalid="ignore", over="ignore"):
        err = capped(pred - truth)[mask]
    return np.sqrt(np.mean(err**2, axis=(0, 2)))


@dataclass
class TestRollouts:
    """The evaluation's fresh test trajectories (`fresh_trajectories`' dict), which of their u = 0
    truths stay below the separatrix, and each model's u = 0 rollouts by (model name, mode)."""

    test: dict
    bounded: np.ndarray
    predictions: dict[tuple[str, str], np.ndarray]


@dataclass
class LQRStudy:
    """One `lqr_study`: its numbers as ``results.json`` holds them (``{"error": …}`` where the
    design failed), and the closed loops on the true plant and on the model itself (None where not
    run)."""

    summary: dict
    plant: ClosedLoopResult | None = None
    on_model: ClosedLoopResult | None = None


@dataclass
class TrackingRuns:
    """The MPC tracking stage's closed loops by contender, and the reference they tracked."""

    runs: dict[str, ClosedLoopResult]
    reference: np.ndarray


@dataclass
class FigureData:
    """What the figures draw beside ``results.json``: the stages' runs (None: stage not run)."""

    rollouts: TestRollouts
    train_set: Dataset
    models: dict
    lqr: dict[str, LQRStudy]  # the tuned design's, by model name
    upright: LQRStudy | None = None
    tracking: TrackingRuns | None = None


def lqr_study(
    model,
    system,
    seconds: float,
    Q=None,
    x_ref=None,
    u_max=None,
    design=None,
    design_radius=None,
    starts=LQR_STARTS,
    on_model=True,
) -> LQRStudy:
    """LQR on `model` (Q on the state), run on the true plant (and on the model) from `starts`."""
    n_steps = int(round(seconds / model.dt))
    try:
        # The paper's continuous design throughout, so a design that fails it is reported as failed.
        ctrl = design_lqr(
            model, Q=Q, x_ref=x_ref, u_max=u_max, design=design, design_radius=design_radius, method="continuous"
        )
    except ControlDesignError as exc:
        return LQRStudy({"error": str(exc)})
    x0 = np.asarray(starts, dtype=float)
    plant = closed_loop(model, ctrl, x0, n_steps, system=system, on_diverge="ignore")
    ref = np.zeros(model.n_states) if x_ref is None else np.asarray(x_ref, float)
    out: dict[str, Any] = {
        "settling_time_s": [None if not np.isfinite(t) else float(t) for t in plant.settling_time],
        "final_abs_error": [float(v) for v in np.nanmax(np.abs(plant.states[:, -1] - ref), axis=1)],
        "max_abs_u": [float(v) for v in np.nanmax(np.abs(plant.inputs), axis=(1, 2))],
        "diverged": [bool(d >= 0) for d in plant.diverged],
        "cost": [float(c) for c in plant.cost],
        "closed_loop_max_abs_eig": float(np.abs(ctrl.closed_loop_eigenvalues).max()),
    }
    if not on_model:
        return LQRStudy(out, plant)
    on_the_model = closed_loop(model, ctrl, x0, n_steps, x_ref=x_ref, u_max=u_max, on_diverge="ignore")
    out["on_model_settling_time_s"] = [None if not np.isfinite(t) else float(t) for t in on_the_model.settling_time]
    return LQRStudy(out, plant, on_the_model)


def training_speed(training: dict) -> dict:
    """Per network: wall time to its own best validation error, and to the autoencoder's best (the
    bar both must clear), from the per-epoch histories. Validation errors are comparable: both are the
    corrected-rollout RMSE over whole validation trajectories, normalised per state."""
    bar = training["autoencoder"]["best_validation_rmse"]
    out = {"autoencoder_best_validation_rmse": bar, "models": {}}
    for name, tr in training.items():
        hist = tr.get("history")
        if not hist:
            continue
        best_t = next(h["time_s"] for h in hist if h["validation_rmse"] <= tr["best_validation_rmse"])
        reach = next((h["time_s"] for h in hist if h["validation_rmse"] <= bar), None)
        out["models"][name] = {
            "time_to_own_best_s": best_t,
            "time_to_autoencoder_best_s": reach,
            "best_validation_rmse": tr["best_validation_rmse"],
        }
    return out


RANDOM_U = "u~U(-1,1)"  # the name of the pendulum's random-input test trajectories
# The headline numbers: name -> (input, mode, horizon in s) of a bounded pooled RMSE.
SUMMARY_RMSE = {
    "corrected_10s_u0": ("u=0", "corrected", 10.0),
    "corrected_10s_urand": (RANDOM_U, "corrected", 10.0),
    "lifted_10s_u0": ("u=0", "lifted", 10.0),
    "lifted_10s_urand": (RANDOM_U, "lifted", 10.0),
    "corrected_2s_u0": ("u=0", "corrected", 2.0),
}


def accuracy_summary(ev: Evaluation) -> dict:
    """The headline numbers of `evaluate` (bounded trajectories, pooled RMSE), those of the
    rollouts it scored."""
    out: dict[str, float | int | None] = {}
    for key, (inp, mode, h) in SUMMARY_RMSE.items():
        try:
            out[key] = ev.rmse(inp, mode, h)
        except KeyError:  # not scored
            continue
    if ev.one_step is not None:
        out.update(one_step_theta=ev.one_step.states["theta"], one_step_theta_dot=ev.one_step.states["theta_dot"])
    corrected = ev.inputs["u=0"].corrected if "u=0" in ev.inputs else None
    if corrected is not None and corrected.rest is not None:
        # Bounded test starts the corrected rollout sends over the top (u = 0), and the 10 s RMSE of the rest.
        out["separatrix_misses_u0"] = corrected.separatrix_misses
        out["corrected_10s_u0_rest"] = corrected.rest.pooled
    return out


def dataset_stage(cfg: ReproduceConfig, system, out: Path):
    """The paper's dataset, saved; returns its summary and the train/validation/test split."""
    log(f"dataset: {cfg.n_trajectories} trajectories x 200 steps, process-noise variance 1e-3")
    data = generate_dataset(system, n_trajectories=cfg.n_trajectories, seed=cfg.seed, threads=cfg.threads)
    data.save(out / "dataset.npz")
    split = data.split(seed=cfg.seed)
    summary = {
        "n_trajectories": data.n_trajectories,
        "n_steps": data.n_steps,
        "dt": data.dt,
        "split": [len(split.train), len(split.validation), len(split.test)],
        "config": data.config,
    }
    return summary, split


# The fixed dictionaries users pick instead of a learned lifting, each tuned on validation starts.
DICTIONARIES = {"EDMDc (Fourier features)": "fourier", "EDMDc (RBF)": "rbf"}


def validation_starts(system, n_starts: int, dt: float, seed: int = 2023) -> Dataset:
    """Noise-free 10 s trajectories from fresh starts under random inputs (the protocol's box and
    input range, like the test starts but drawn from another seed): what the dictionaries'
    hyper-parameters are chosen on, by their whole 10 s rollouts. On the noisy validation split
    whole trajectories cannot choose them (every configuration scores 0.285–0.288 there, the process
    noise's share); its short windows can (docs/models.md)."""
    tr = fresh_trajectories(system, n_starts=n_starts, n_steps=1000, dt=dt, seed=seed)
    label = next(k for k in tr["u"] if k != "u=0")
    return Dataset(tr["truth"][label], tr["u"][label], dt, system)


def tuned_dictionaries(cfg: ReproduceConfig, system, train_set) -> tuple[dict, dict]:
    """Each of `DICTIONARIES` tuned on `validation_starts` over the `ReproduceConfig` grid; returns
    the models and, per dictionary, the grid's validation scores."""
    validation = validation_starts(system, cfg.dictionary_validation_starts, train_set.dt)
    models, grids = {}, {}
    for name, features in DICTIONARIES.items():
        log(f"tuning {name} on {len(validation)} validation starts")
        models[name], grids[name] = tune_edmdc_features(
            train_set, validation, features, cfg.dictionary_features, cfg.dictionary_length_scales,
            cfg.dictionary_ridges, seed=cfg.seed, threads=cfg.threads, steps=None,
        )  # fmt: skip
    return models, grids


def refit_dictionary(model, train_set, seed: int):
    """A dictionary with `model`'s tuned hyper-parameters fitted on `train_set`."""
    info = model.info
    return fit_baseline(
        info["features"],
        train_set,
        n_features=info["n_features"],
        length_scale=info["length_scale"],
        ridge=info["ridge"],
        seed=seed,
    )


def _file_name(name: str) -> str:
    return "model_" + name.lower().replace(" ", "_").replace("(", "").replace(")", "") + ".npz"


def training_stage(cfg: ReproduceConfig, system, split, out: Path):
    """Every contender trained (or fitted) on the training split, each network file saved; returns
    the per-model training summary, the models, and the efficiency stage's records of the runs it
    shares (`train_tracked`)."""
    from ..learn import ModelConfig

    contenders = {
        "RLDK": (ModelConfig(), cfg.members),
        "RLDK (one network)": (ModelConfig(), 1),
        "RLDK (paper size)": (ModelConfig.paper(), 1),
        "autoencoder": (ModelConfig(kind="autoencoder"), 1),
    }
    if cfg.members == 1:
        del contenders["RLDK (one network)"]
    models, training, tracked = {}, {}, {}
    for name, (mcfg, members) in contenders.items():
        log(f"training {name} for {limit(cfg.budget_s, cfg.train)}" + (f" ({members} networks)" if members > 1 else ""))
        if name in EFFICIENCY_CONTENDERS and "efficiency" in cfg.stages and cfg.seed in cfg.efficiency_seeds:
            model, tracked[name] = train_tracked(name, split.train, split.validation, cfg, cfg.seed)
            res = tracked[name]["result"]
        else:
            model, res = train_network(
                mcfg, split.train, split.validation, cfg.budget_s, cfg.threads, cfg.seed, cfg.train, members
            )
        models[name] = model
        training[name] = {
            "wall_time_s": res.wall_time_s,
            "epochs": sum(h["loss"] is not None for h in res.history),
            "stop_reason": res.stop_reason,
            "best_epoch": res.best_epoch,
            "best_validation_rmse": res.best_validation_rmse,
            "condition_number": res.condition_number,
            "history": res.history,
            "warnings": model.info["warnings"],
        }
        model.save(out / _file_name(name))
    log(f"training {DEFAULT} for {limit(cfg.budget_s, cfg.train)} (its tuning, fits and networks)")
    models[DEFAULT], res = train_default_model(
        split.train, split.validation, cfg.budget_s, cfg.threads, cfg.seed, cfg.train
    )
    training[DEFAULT] = {
        "wall_time_s": res.wall_time_s,
        "epochs": sum(h["loss"] is not None for h in res.history) if models[DEFAULT].kind == "rldk" else 0,
        "stop_reason": f"kept {res.kept}",
        "kept": res.kept,
        "candidates": res.candidates,
        "warnings": models[DEFAULT].info["warnings"],
    }
    models[DEFAULT].save(out / _file_name(DEFAULT))
    least_squares = {
        "DMDc": lambda: fit_baseline("dmdc", split.train),
        f"EDMDc (degree {cfg.edmd_degree})": lambda: fit_baseline("edmdc", split.train, degree=cfg.edmd_degree),
        # The noise floor of this dataset: least squares on the pendulum's exact model structure.
        "exact dictionary (noise floor)": lambda: fit_baseline("edmdc", split.train, dictionary=pendulum_dictionary),
    }
    for name, fit in least_squares.items():
        t0 = time.perf_counter()
        models[name] = fit()
        training[name] = {"wall_time_s": time.perf_counter() - t0, "epochs": 0, "stop_reason": "least squares"}
    t0 = time.perf_counter()
    dictionaries, grids = tuned_dictionaries(cfg, system, split.train)
    tuning_s = time.perf_counter() - t0
    for name, model in dictionaries.items():
        t0 = time.perf_counter()
        models[name] = refit_dictionary(model, split.train, cfg.seed)  # timed: one fit at the chosen size
        training[name] = {
            "wall_time_s": time.perf_counter() - t0,
            "epochs": 0,
            "stop_reason": "least squares, hyper-parameters chosen on validation starts",
            "tuning_s": tuning_s,
            "chosen": {k: model.info[k] for k in ("n_features", "length_scale", "ridge", "validation_rmse")},
            "grid": grids[name],
        }
        models[name].save(out / _file_name(name))
    return training, models, tracked


def accuracy_stage(cfg: ReproduceConfig, system, models: dict, dt: float) -> tuple[dict, dict, TestRollouts]:
    """Every model on fresh noise-free test starts; returns the accuracy table, the error against
    horizon, and the test set and u = 0 predictions (for the figures)."""
    log(f"evaluating on {cfg.test_starts} fresh test starts (10 s, noise-free truth)")
    test = fresh_trajectories(system, n_starts=cfg.test_starts, n_steps=1000, seed=2024, dt=dt)
    bounded = ~np.any(np.abs(test["truth"]["u=0"][..., 0]) > np.pi, axis=1)
    accuracy: dict = {}
    curves: dict = {}
    predictions: dict = {}
    for name, model in models.items():
        curves[name], u0 = {}, {}
        for mode, correct in (("corrected", True), ("lifted", False)):
            with np.errstate(all="ignore"):
                pred = model.rollout(test["x0"], test["u"]["u=0"], correct=correct, on_diverge="ignore")
            predictions[(name, mode)] = u0[("u=0", mode)] = pred
            curves[name][mode] = pointwise_rmse(pred, test["truth"]["u=0"], bounded).tolist()
        ev = evaluate(model, system, test, predictions=u0)
        accuracy[name] = {
            "summary": accuracy_summary(ev),
            "full": ev.to_dict(),
            "max_abs_eig_K": float(np.abs(np.linalg.eigvals(model.K)).max()),
        }
    horizon = {"t_s": (np.arange(1001) * dt).tolist(), "rmse": curves}
    return accuracy, horizon, TestRollouts(test, bounded, predictions)


def lqr_stage(cfg: ReproduceConfig, system, models: dict) -> tuple[dict, dict[str, LQRStudy]]:
    """Every design of `LQR_DESIGNS` on RLDK, the paper-size RLDK, `train_default`'s model, the tuned
    dictionaries and DMDc from the six starts; returns the table and the tuned design's closed loops
    (for the figures)."""
    log("LQR on the true pendulum from the six starts")
    lqr = {
        design: {
            name: lqr_study(models[name], system, cfg.lqr_seconds, **spec)
            for name in ("RLDK", "RLDK (paper size)", DEFAULT, *DICTIONARIES, "DMDc")
        }
        for design, spec in LQR_DESIGNS.items()
    }
    table = {
        "starts": LQR_STARTS,
        "R": 1,
        "method": "continuous",
        "seconds": cfg.lqr_seconds,
        "settle_band": 0.05,
        "designs": {
            d: {
                "spec": LQR_DESIGNS[d],
                "models": {name: study.summary for name, study in lqr[d].items()},
            }
            for d in lqr
        },
    }
    return table, lqr["tuned"]


def control_seeds_stage(cfg: ReproduceConfig, system, split, models: dict) -> dict:
    """The tuned designs on the main RLDK over training seeds (the paper stage's model and one per
    `control_seeds`), against DMDc: six starts within 4 s, and settling over random starts."""
    from ..learn import ModelConfig

    rldk = {cfg.seed: models["RLDK"]}
    for seed in cfg.control_seeds:
        log(f"control seeds: RLDK with seed {seed} for {limit(cfg.budget_s, cfg.train)}")
        rldk[seed] = train_network(
            ModelConfig(), split.train, split.validation, cfg.budget_s, cfg.threads, seed, cfg.train, cfg.members
        )[0]
    starts = np.random.default_rng(7).uniform(-2, 2, (cfg.control_random_starts, 2))
    n_steps = int(round(cfg.lqr_seconds / split.train.dt))

    def score(model, spec) -> dict:
        try:
            lqr = design_lqr(
                model,
                Q=spec["Q"],
                u_max=spec["u_max"],
                design=spec["design"],
                design_radius=spec["design_radius"],
                method="continuous",
            )
        except ControlDesignError as exc:
            return {"error": str(exc)}
        six = closed_loop(model, lqr, np.array(LQR_STARTS), n_steps, system=system, on_diverge="ignore").settling_time
        many = closed_loop(model, lqr, starts, n_steps, system=system, on_diverge="ignore").settling_time
        median = float(np.median(np.where(np.isfinite(many), many, np.inf)))  # unsettled starts count as slowest
        return {
            "six_within_4s": int(np.sum(six <= 4.0)),
            "six_settling_time_s": six.tolist(),
            "random_settled": int(np.isfinite(many).sum()),
            "random_median_settling_s": median if np.isfinite(median) else None,
        }

    designs = {}
    for name in ("tuned", "tuned, lifted"):
        spec = LQR_DESIGNS[name]
        designs[name] = {
            "spec": spec,
            "RLDK": {str(seed): score(m, spec) for seed, m in rldk.items()},
            "DMDc": score(models["DMDc"], spec),
        }
    return {
        "seeds": list(rldk),
        "random_starts": cfg.control_random_starts,
        "budget": limit(cfg.budget_s, cfg.train),
        "designs": designs,
    }


def noise_sweep_stage(cfg: ReproduceConfig, system, models: dict) -> dict:
    """Every contender retrained (the dictionaries refitted with the paper stage's hyper-parameters)
    on datasets of several process-noise levels."""
    from ..learn import ModelConfig

    test = fresh_trajectories(system, n_starts=cfg.test_starts, n_steps=1000, seed=2025)
    rows = {}
    for var in cfg.sweep_noise:
        log(
            f"noise sweep: process-noise variance {var:g} ({cfg.sweep_trajectories} "
            f"trajectories, {limit(cfg.sweep_budget_s, cfg.sweep_train)} per network)"
        )
        data = generate_dataset(
            system, n_trajectories=cfg.sweep_trajectories, process_noise_var=var, seed=cfg.seed + 1, threads=cfg.threads
        )
        split = data.split(seed=cfg.seed)
        fitted = (
            {
                name: train_network(
                    mcfg, split.train, split.validation, cfg.sweep_budget_s, cfg.threads, cfg.seed, cfg.sweep_train
                )[0]
                for name, mcfg in (("RLDK", ModelConfig()), ("autoencoder", ModelConfig(kind="autoencoder")))
            }
            | {
                "EDMDc": fit_baseline("edmdc", split.train, degree=cfg.edmd_degree),
                "DMDc": fit_baseline("dmdc", split.train),
                "exact dictionary": fit_baseline("edmdc", split.train, dictionary=pendulum_dictionary),
            }
            | {name: refit_dictionary(models[name], split.train, cfg.seed) for name in DICTIONARIES}
        )
        scored: dict[str, Any] = {"rollouts": [("u=0", "corrected")], "horizons_s": (10.0,), "one_step": False}
        rows[f"{var:g}"] = {
            name: accuracy_summary(evaluate(m, system, test, **scored))["corrected_10s_u0"]
            for name, m in fitted.items()
        }
    return {
        "variances": list(cfg.sweep_noise),
        "metric": "10 s corrected-rollout RMSE, u = 0, bounded fresh starts",
        "rmse": rows,
        "budget_s": cfg.sweep_budget_s,
        "limit": limit(cfg.sweep_budget_s, cfg.sweep_train),
        "n_trajectories": cfg.sweep_trajectories,
        "train_overrides": cfg.sweep_train,
    }


def upright_stage(cfg: ReproduceConfig, system) -> tuple[dict, LQRStudy]:
    from ..learn import ModelConfig

    log(
        f"upright: RLDK around θ = π ({cfg.upright_trajectories} trajectories, "
        f"{limit(cfg.upright_budget_s, cfg.train)}), LQR with |u| <= {cfg.upright_u_max:g}"
    )
    x_up = [np.pi, 0.0]
    data = generate_dataset(
        system,
        n_trajectories=cfg.upright_trajectories,
        n_steps=100,
        x0_low=[np.pi - 1.3, -1.5],
        x0_high=[np.pi + 1.3, 1.5],
        seed=cfg.seed + 2,
        threads=cfg.threads,
    )
    split = data.split(seed=cfg.seed)
    model, res = train_network(
        ModelConfig(x_eq=x_up), split.train, split.validation, cfg.upright_budget_s, cfg.threads, cfg.seed, cfg.train
    )
    offsets = [-1.0, -0.75, -0.5, -0.25, 0.25, 0.5, 0.75, 1.0]
    starts = [[np.pi + d, 0.0] for d in offsets]
    spec = {**LQR_DESIGNS["tuned"], "u_max": cfg.upright_u_max}
    study = lqr_study(model, system, cfg.lqr_seconds, x_ref=x_up, starts=starts, on_model=False, **spec)
    summary = {
        **study.summary,
        "offsets_rad": offsets,
        "u_max": cfg.upright_u_max,
        "training_wall_time_s": res.wall_time_s,
        "held": [t is not None for t in study.summary.get("settling_time_s", [None] * len(offsets))],
    }
    return summary, study


def _corrected_errors(model, test: dict, bounded: np.ndarray) -> dict:
    """Corrected-rollout RMSE over 2 s and 10 s (u = 0, bounded test starts, pooled over states)."""
    truth = test["truth"]["u=0"][bounded]
    pred = model.rollout(test["x0"][bounded], test["u"]["u=0"][bounded], on_diverge="ignore")
    err = capped(pred - truth)
    steps = {h: int(round(h / model.dt)) for h in (2.0, 10.0)}
    return {f"{h:g}s": float(np.sqrt(np.mean(err[:, 1 : k + 1] ** 2))) for h, k in steps.items()}


# What the dataset-seeds stage keeps of each `accuracy_summary`.
SEED_KEYS = (
    "corrected_10s_u0", "corrected_10s_urand", "lifted_10s_u0", "separatrix_misses_u0", "corrected_10s_u0_rest"
)  # fmt: skip
# The rollouts those need.
SEED_EVALUATION: dict[str, Any] = {
    "rollouts": [("u=0", "corrected"), ("u=0", "lifted"), (RANDOM_U, "corrected")],
    "horizons_s": (10.0,),
    "one_step": False,
}


def dataset_seeds_stage(cfg: ReproduceConfig, system, models: dict, test: dict) -> dict:
    """RLDK and `train_default` against the tuned dictionaries at equal data over dataset seeds: a
    fresh dataset per seed (the paper's protocol), RLDK and the default trained on it and each
    dictionary refitted on it with the hyper-parameters chosen in the paper stage, all scored on the
    paper stage's test starts."""
    from ..learn import ModelConfig

    names = ["RLDK", DEFAULT, *DICTIONARIES, "DMDc"]
    rows: dict = {name: {} for name in names}
    kept: dict = {}  # the candidate train_default kept, per seed
    for seed in (cfg.seed, *cfg.dataset_seeds):
        if seed == cfg.seed:
            fitted = {name: models[name] for name in names}
        else:
            budget = limit(cfg.budget_s, cfg.train)
            log(f"dataset seeds: dataset {seed}, RLDK and {DEFAULT} for {budget}, the dictionaries")
            data = generate_dataset(system, n_trajectories=cfg.n_trajectories, seed=seed, threads=cfg.threads)
            split = data.split(seed=seed)
            fitted = {
                "RLDK": train_network(
                    ModelConfig(),
                    split.train,
                    split.validation,
                    cfg.budget_s,
                    cfg.threads,
                    cfg.seed,
                    cfg.train,
                    cfg.members,
                )[0],  # fmt: skip
                DEFAULT: train_default_model(
                    split.train, split.validation, cfg.budget_s, cfg.threads, cfg.seed, cfg.train
                )[0],  # fmt: skip
                **{name: refit_dictionary(models[name], split.train, cfg.seed) for name in DICTIONARIES},
                "DMDc": fit_baseline("dmdc", split.train),
            }
        kept[str(seed)] = fitted[DEFAULT].info["default"]["kept"]
        for name, model in fitted.items():
            summary = accuracy_summary(evaluate(model, system, test, **SEED_EVALUATION))
            rows[name][str(seed)] = {key: summary[key] for key in SEED_KEYS}
    spread = {
        name: {
            key: {
                "median": float(np.median([r[key] for r in per_seed.values()])),
                "min": float(np.min([r[key] for r in per_seed.values()])),
                "max": float(np.max([r[key] for r in per_seed.values()])),
            }
            for key in SEED_KEYS
        }
        for name, per_seed in rows.items()
    }
    return {
        "seeds": [cfg.seed, *cfg.dataset_seeds],
        "test_starts": int(len(test["x0"])),
        "budget": limit(cfg.budget_s, cfg.train),
        "per_seed": rows,
        "spread": spread,
        "default_kept": kept,
    }


def efficiency_stage(cfg: ReproduceConfig, system, split, models: dict, rollouts: TestRollouts, tracked: dict) -> dict:
    """Training efficiency on the clock: RLDK (one network) and the autoencoder at their own
    defaults, for `efficiency_seeds` (`train_tracked`; the training stage's runs, in `tracked`, are
    seed `cfg.seed`'s). Every epoch's weights are kept; afterwards up to 12 of them
    (log-spaced in epochs) are fitted (K, B by least squares on the trainer's 800-trajectory
    refit sample; the autoencoder's trained K, B as they are) and scored by `_corrected_errors`, so
    scoring costs the runs no training time. Reports error against wall-clock time and epochs, the
    time to reach 2 s RMSE levels, seconds per epoch and the peak memory growth while training, on
    the first `efficiency_test_starts` bounded test starts of `rollouts`."""
    import torch

    from ..learn import build_model, refit, to_koopman_model

    test = rollouts.test
    bounded = rollouts.bounded & (np.cumsum(rollouts.bounded) <= cfg.efficiency_test_starts)
    sample = split.train.subset(np.arange(min(800, len(split.train))))
    levels = (0.1, 0.03)
    runs: dict = {name: {} for name in EFFICIENCY_CONTENDERS}
    for name in EFFICIENCY_CONTENDERS:
        for seed in cfg.efficiency_seeds:
            if seed == cfg.seed and name in tracked:
                model, record = None, tracked[name]
            else:
                log(f"efficiency: {name}, seed {seed}, {limit(cfg.budget_s, cfg.train)}")
                model, record = train_tracked(name, split.train, split.validation, cfg, seed)
            result, kept, tcfg, mcfg = record["result"], record["kept"], record["config"], record["model"]
            chosen = sorted({int(round(i)) for i in np.geomspace(1, len(kept), 12)} - {0})
            points = []
            for i in chosen:
                entry, state = kept[i - 1]
                probe = build_model(mcfg, seed=seed)
                probe.load_state_dict(state)
                probe.to(torch.float64)
                if tcfg.operator == "lstsq":
                    refit(probe, sample, ridge=tcfg.ridge)
                errors = _corrected_errors(to_koopman_model(probe, split.train.dt), test, bounded)
                points.append({"epoch": entry["epoch"] + 1, "time_s": entry["time_s"], **errors})
            final = _corrected_errors(model or models[name], test, bounded)
            points.append({"epoch": len(kept), "time_s": result.wall_time_s, "final": True, **final})
            per_epoch = np.diff([0.0] + [h["time_s"] for h in result.history])
            runs[name][str(seed)] = {
                "points": points,
                "epochs": len(result.history),
                "seconds_per_epoch_median": float(np.median(per_epoch)),
                "batches_per_epoch": tcfg.batches_per_epoch,
                "batch_size": tcfg.batch_size,
                "peak_memory_growth_mib": record["memory_mib"],
                "time_to_2s": {
                    f"{level:g}": next((p["time_s"] for p in points if p["2s"] <= level), None) for level in levels
                },
            }
    return {"seeds": list(cfg.efficiency_seeds), "budget": limit(cfg.budget_s, cfg.train), "levels": levels,
            "test_starts": int(bounded.sum()), "runs": runs}  # fmt: skip


def tracking_reference(amplitude: float, omega: float, dt: float, n_steps: int) -> np.ndarray:
    """θ_ref = a sin(ω t) and its rate as a reference trajectory (n_steps + 1, 2)."""
    t = np.arange(n_steps + 1) * dt
    return np.stack([amplitude * np.sin(omega * t), amplitude * omega * np.cos(omega * t)], axis=1)


def mpc_track(model, system, x0, reference, n_steps: int, settle_steps: int, u_max: float, threads: int = 1, **design):
    """`design_mpc(model, reference=reference, u_max=u_max, **design)` closed on `system` from `x0`
    for `n_steps` steps on `threads` Rust threads: θ's RMSE after `settle_steps` and over the whole
    run (inf if a run diverged), the largest |u|, bound violations, diverged runs and µs per
    trajectory step (wall time × threads); and the run."""
    mpc = design_mpc(model, reference=reference, u_max=u_max, **design)
    t0 = time.perf_counter()
    run = closed_loop(model, mpc, x0, n_steps, system=system, check_system=False, threads=threads, on_diverge="ignore")
    us = (time.perf_counter() - t0) / (len(x0) * n_steps) * 1e6 * threads

    def rmse(first: int) -> float:
        err = run.states[:, first:, 0] - reference[first : n_steps + 1, 0]
        return float(np.sqrt(np.mean(err**2))) if np.all(np.isfinite(err)) else float("inf")

    return {
        "rmse": rmse(settle_steps),
        "rmse_whole": rmse(0),
        "max_abs_u": float(np.nanmax(np.abs(run.inputs))),
        "violations": int(np.sum(np.abs(run.inputs) > u_max + 1e-9)),
        "diverged": int(np.sum(run.diverged >= 0)),
        "us_per_step": us,
    }, run


def mpc_tracking_stage(cfg: ReproduceConfig, system, models: dict) -> tuple[dict, TrackingRuns]:
    """T1 of the MPC study on the reproduction's models from the six starts: θ_ref = 1.2 sin 0.5t
    under |u| <= 2.5 (`MPC_TRACKING`) for each of `MPC_CONTENDERS`; returns the table and the runs."""
    spec = MPC_TRACKING
    log(f"MPC tracking θ_ref = {spec['amplitude']} sin {spec['omega']}t, |u| <= {spec['u_max']}, six starts")
    dt = models["RLDK"].dt
    n_steps = int(round(cfg.mpc_seconds / dt))
    reference = tracking_reference(spec["amplitude"], spec["omega"], dt, n_steps + spec["horizon"])
    settle = int(round(cfg.mpc_settle_s / dt))
    weights = {"Q": spec["Q"], "R": spec["R"], "horizon": spec["horizon"]}
    rows, runs = {}, {}
    for label, name, design in MPC_CONTENDERS:
        design = {**weights, **design, **({"plant": system} if design.get("plant") else {})}
        rows[label], runs[label] = mpc_track(
            models[name], system, np.asarray(LQR_STARTS), reference, n_steps, settle, spec["u_max"], **design
        )
    table = {**spec, "seconds": cfg.mpc_seconds, "settle_s": cfg.mpc_settle_s, "starts": LQR_STARTS, "rows": rows}
    return table, TrackingRuns(runs, reference)
