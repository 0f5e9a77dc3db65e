"""The stages of the reproduction (`reproduce.run` calls them in order) and their helpers. Each
stage takes the configuration and what earlier stages made, and returns its part of the results
(plain values, as written to ``results.json``) and, where figures need them, arrays."""

from __future__ import annotations

import platform
import time
import warnings
from pathlib import Path

import numpy as np

from .. import __version__
from ..baselines import fit_dmdc, fit_edmdc, pendulum_dictionary
from ..control import design_lqr
from ..errors import ControlDesignError
from ..generate import generate_dataset
from ..loops import closed_loop
from .evaluate import capped, evaluate, fresh_trajectories
from .settings import LQR_DESIGNS, LQR_STARTS, ReproduceConfig


def versions() -> dict:
    import importlib.metadata as md

    out = {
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

    cfg = TrainConfig(time_budget_s=budget_s, threads=threads, seed=seed, **overrides)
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


def pointwise_rmse(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> np.ndarray:

    with np.errstate(invalid="ignore", over="ignore"):
        err = capped(pred - truth)[mask]
    return np.sqrt(np.mean(err**2, axis=(0, 2)))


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
) -> dict:
    """LQR on `model` (Q on the state), run on the true plant (and on the model) from `starts`."""
    n_steps = int(round(seconds / model.dt))
    try:
        ctrl = design_lqr(model, Q=Q, x_ref=x_ref, u_max=u_max, design=design, design_radius=design_radius)
    except ControlDesignError as exc:
        return {"error": str(exc)}
    x0 = np.asarray(starts, dtype=float)
    plant = closed_loop(model, ctrl, x0, n_steps, system=system, on_diverge="ignore")
    ref = np.zeros(model.n_states) if x_ref is None else np.asarray(x_ref, float)
    out = {
        "settling_time_s": [None if not np.isfinite(t) else float(t) for t in plant.settling_time],
        "final_abs_error": [float(v) for v in np.nanmax(np.abs(plant.states[:, -1] - ref), axis=1)],
        "max_abs_u": [float(v) for v in np.nanmax(np.abs(plant.inputs), axis=(1, 2))],
        "diverged": [bool(d >= 0) for d in plant.diverged],
        "cost": [float(c) for c in plant.cost],
        "closed_loop_max_abs_eig": float(np.abs(ctrl.closed_loop_eigenvalues).max()),
        "_plant": plant,
    }
    if on_model:
        out["_model"] = closed_loop(model, ctrl, x0, n_steps, x_ref=x_ref, u_max=u_max, on_diverge="ignore")
        out["on_model_settling_time_s"] = [
            None if not np.isfinite(t) else float(t) for t in out["_model"].settling_time
        ]
    return out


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


def accuracy_summary(ev: dict) -> dict:
    """The headline numbers of `evaluate` (bounded trajectories, pooled RMSE)."""
    get = lambda inp, mode, h: ev["inputs"][inp][mode]["bounded"][h]["pooled"]  # noqa: E731
    return {
        "corrected_10s_u0": get("u=0", "corrected", "10s"),
        "corrected_10s_urand": get("u~U(-1,1)", "corrected", "10s"),
        "lifted_10s_u0": get("u=0", "lifted", "10s"),
        "lifted_10s_urand": get("u~U(-1,1)", "lifted", "10s"),
        "corrected_2s_u0": get("u=0", "corrected", "2s"),
        "one_step_theta": ev["one_step"]["theta"],
        "one_step_theta_dot": ev["one_step"]["theta_dot"],
    }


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


def _file_name(name: str) -> str:
    return "model_" + name.lower().replace(" ", "_").replace("(", "").replace(")", "") + ".npz"


def training_stage(cfg: ReproduceConfig, split, out: Path):
    """Every contender trained (or fitted) on the training split, each network file saved; returns
    the per-model training summary and the models."""
    from ..learn import ModelConfig

    contenders = {
        "RLDK": (ModelConfig(), cfg.members),
        "RLDK (one network)": (ModelConfig(), 1),
        "RLDK (paper size)": (ModelConfig.paper(), 1),
        "autoencoder": (ModelConfig(kind="autoencoder"), 1),
    }
    if cfg.members == 1:
        del contenders["RLDK (one network)"]
    models, training = {}, {}
    for name, (mcfg, members) in contenders.items():
        log(f"training {name} for {limit(cfg.budget_s, cfg.train)}" + (f" ({members} networks)" if members > 1 else ""))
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
    least_squares = {
        "DMDc": lambda: fit_dmdc(split.train),
        f"EDMDc (degree {cfg.edmd_degree})": lambda: fit_edmdc(split.train, degree=cfg.edmd_degree),
        # The noise floor of this dataset: least squares on the pendulum's exact model structure.
        "exact dictionary (noise floor)": lambda: fit_edmdc(split.train, dictionary=pendulum_dictionary),
    }
    for name, fit in least_squares.items():
        t0 = time.perf_counter()
        models[name] = fit()
        training[name] = {"wall_time_s": time.perf_counter() - t0, "epochs": 0, "stop_reason": "least squares"}
    return training, models


def accuracy_stage(cfg: ReproduceConfig, system, models: dict, dt: float):
    """Every model on fresh noise-free test starts; returns the accuracy table, the error against
    horizon, and the test set and u = 0 predictions (for the figures)."""
    log(f"evaluating on {cfg.test_starts} fresh test starts (10 s, noise-free truth)")
    test = fresh_trajectories(system, n_starts=cfg.test_starts, n_steps=1000, seed=2024, dt=dt)
    bounded = ~np.any(np.abs(test["truth"]["u=0"][..., 0]) > np.pi, axis=1)
    accuracy, curves, predictions = {}, {}, {}
    for name, model in models.items():
        ev = evaluate(model, system, test)
        accuracy[name] = {
            "summary": accuracy_summary(ev),
            "full": ev,
            "max_abs_eig_K": float(np.abs(np.linalg.eigvals(model.K)).max()),
        }
        curves[name] = {}
        for mode, correct in (("corrected", True), ("lifted", False)):
            with np.errstate(all="ignore"):
                pred = model.rollout(test["x0"], test["u"]["u=0"], correct=correct, on_diverge="ignore")
            predictions[(name, mode)] = pred
            curves[name][mode] = pointwise_rmse(pred, test["truth"]["u=0"], bounded).tolist()
    horizon = {"t_s": (np.arange(1001) * dt).tolist(), "rmse": curves}
    return accuracy, horizon, {"test": test, "bounded": bounded, "predictions": predictions}


def lqr_stage(cfg: ReproduceConfig, system, models: dict):
    """Every design of `LQR_DESIGNS` on RLDK, the paper-size RLDK and DMDc from the six starts;
    returns the table and the tuned design's closed loops (for the figures)."""
    log("LQR on the true pendulum from the six starts")
    lqr = {
        design: {
            name: lqr_study(models[name], system, cfg.lqr_seconds, **spec)
            for name in ("RLDK", "RLDK (paper size)", "DMDc")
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
                "models": {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")} for k, v in lqr[d].items()},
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
                model, Q=spec["Q"], u_max=spec["u_max"], design=spec["design"], design_radius=spec["design_radius"]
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


def noise_sweep_stage(cfg: ReproduceConfig, system) -> dict:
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
        fitted = {
            name: train_network(
                mcfg, split.train, split.validation, cfg.sweep_budget_s, cfg.threads, cfg.seed, cfg.sweep_train
            )[0]
            for name, mcfg in (("RLDK", ModelConfig()), ("autoencoder", ModelConfig(kind="autoencoder")))
        } | {
            "EDMDc": fit_edmdc(split.train, degree=cfg.edmd_degree),
            "DMDc": fit_dmdc(split.train),
            "exact dictionary": fit_edmdc(split.train, dictionary=pendulum_dictionary),
        }
        rows[f"{var:g}"] = {
            name: accuracy_summary(evaluate(m, system, test))["corrected_10s_u0"] for name, m in fitted.items()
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


def upright_stage(cfg: ReproduceConfig, system):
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
    summary = {k: v for k, v in study.items() if not k.startswith("_")}
    summary.update(
        offsets_rad=offsets,
        u_max=cfg.upright_u_max,
        training_wall_time_s=res.wall_time_s,
        held=[t is not None for t in study.get("settling_time_s", [None] * len(offsets))],
    )
    return summary, study
