"""`koopfast reproduce pendulum`: the paper's experiment end to end, plus what the paper left out.

Stages (each timed, written into ``results.json``):

1. the paper's dataset (8000 noisy pendulum trajectories; `--quick`: fewer);
2. RLDK (two networks trained in turn and merged), RLDK as one network, the paper-size RLDK and
   the deep-Koopman autoencoder, each trained for the same wall-clock budget; DMDc, EDMDc
   (polynomial dictionary) and EDMDc on the pendulum's exact model structure (`pendulum_dictionary`:
   the noise floor of the data) fitted by least squares;
3. accuracy on fresh noise-free test starts: corrected and pure lifted rollouts, u = 0 and random
   u, one-step error, RMSE against horizon;
4. LQR (the paper's Q = diag(I, 0), R = 1, continuous time) on the true pendulum from the six starts;
5. a process-noise sweep, and upright stabilisation (a model trained around θ = π, LQR with
   saturation on the true plant).

Outputs in the folder: ``results.json``, ``report.md``, the model files, the dataset and PNG figures.
Every file is written atomically.
"""

from __future__ import annotations

import json
import platform
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from .._defaults import DEFAULT_MEMBERS
from .._io import atomic_write
from ..baselines import fit_dmdc, fit_edmdc, pendulum_dictionary
from ..control import closed_loop, design_lqr
from ..data import generate_dataset
from ..errors import ControlDesignError
from ..systems import make_system
from .evaluate import evaluate, fresh_trajectories

LQR_STARTS = [[1.4021, -1.013], [1.0, 0.0], [-1.5, 1.0], [0.5, 1.5], [2.0, 2.0], [-2.0, -0.5]]
# The paper's design (lifted, Q = diag(I, 0)), and the design koopfast uses by default, tuned for
# settling within 4 s under |u| <= 5 (linearised); the tuned lifted design for comparison.
LQR_DESIGNS = {
    "paper": {"Q": [1.0, 1.0], "u_max": None, "design": "lifted", "design_radius": None},
    "tuned": {"Q": [40.0, 4.0], "u_max": 5.0, "design": "linearised", "design_radius": None},
    "tuned, lifted": {"Q": [40.0, 4.0], "u_max": 5.0, "design": "lifted", "design_radius": 0.995},
}


@dataclass
class ReproduceConfig:
    """Sizes and budgets of the reproduction (defaults: the full run; `quick()` for a smoke run)."""

    n_trajectories: int = 8000
    # Training seconds per network; None trains to the epoch caps in `train` / `sweep_train` alone.
    budget_s: float | None = 60.0
    test_starts: int = 100
    edmd_degree: int = 5
    lqr_seconds: float = 20.0
    sweep_noise: tuple = (0.0, 1e-4, 1e-3, 1e-2)
    sweep_trajectories: int = 2000
    sweep_budget_s: float | None = 15.0
    # TrainConfig overrides for the paper and upright stages (none: the defaults, made for 60 s budgets).
    train: dict = field(default_factory=dict)
    # 15 s is too short for the default 2048-window batches (a dozen steps): smaller batches, more steps.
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
    stages: list = field(default_factory=lambda: ["paper", "control_seeds", "sweep", "upright"])

    @classmethod
    def quick_run(cls, **overrides) -> ReproduceConfig:
        # Epoch caps and no time budgets, so a quick run trains the same on any machine, loaded or not.
        base = dict(
            n_trajectories=1000,
            budget_s=None,
            test_starts=30,
            edmd_degree=3,
            lqr_seconds=10.0,
            sweep_trajectories=300,
            sweep_budget_s=None,
            upright_trajectories=600,
            upright_budget_s=None,
            quick=True,
            control_seeds=(1,),
            control_random_starts=50,
            train={"batch_size": 512, "batches_per_epoch": 10, "max_epochs": 3},
            sweep_train={"batch_size": 256, "batches_per_epoch": 5, "max_epochs": 2},
        )
        return cls(**{**base, **overrides})


def _versions() -> dict:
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


def _log(message: str) -> None:
    print(f"[koopfast reproduce] {message}", flush=True)


def _limit(budget_s: float | None, overrides: dict) -> str:
    """How long a network trains, in words."""
    return f"{budget_s:g} s" if budget_s is not None else f"{overrides.get('max_epochs', 'max_epochs')} epochs"


def _train(
    kind_config, train_set, val_set, budget_s: float | None, threads, seed: int, overrides: dict, members: int = 1
):
    from ..learn import TrainConfig, to_koopman_model, train_model

    cfg = TrainConfig(time_budget_s=budget_s, threads=threads, seed=seed, **overrides)
    # Warnings (a missed spectral-radius bound, a shrunk ensemble) are logged and kept in the results.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        net, result = train_model(kind_config, train_set, val_set, cfg, members=members)
    for w in caught:
        _log(f"warning: {w.message}")
    info = {
        "train_config": cfg.to_dict(),
        "members": members,
        "wall_time_s": result.wall_time_s,
        "warnings": [str(w.message) for w in caught],
    }
    return to_koopman_model(net, train_set.dt, info, data=train_set), result


def _pointwise_rmse(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    from .evaluate import _capped

    with np.errstate(invalid="ignore", over="ignore"):
        err = _capped(pred - truth)[mask]
    return np.sqrt(np.mean(err**2, axis=(0, 2)))


def _lqr_study(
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


def _training_speed(training: dict) -> dict:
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


def _accuracy_summary(ev: dict) -> dict:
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


def run(out_dir, config: ReproduceConfig | None = None) -> dict:
    """Run the reproduction into `out_dir`; returns the results dict also written to results.json."""
    from ..learn import ModelConfig
    from .figures import write_figures

    cfg = config or ReproduceConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    system = make_system("pendulum", {})
    t_all = time.perf_counter()
    results: dict = {
        "config": asdict(cfg),
        "versions": _versions(),
        "timings_s": {},
        "command": "koopfast reproduce pendulum" + (" --quick" if cfg.quick else ""),
    }
    artefacts: dict = {}

    def timed(stage):
        results["timings_s"][stage] = time.perf_counter() - timed.t0
        timed.t0 = time.perf_counter()

    timed.t0 = time.perf_counter()
    _log(f"dataset: {cfg.n_trajectories} trajectories x 200 steps, process-noise variance 1e-3")
    data = generate_dataset(system, n_trajectories=cfg.n_trajectories, seed=cfg.seed, threads=cfg.threads)
    data.save(out / "dataset.npz")
    split = data.split(seed=cfg.seed)
    artefacts["train_set"] = split.train
    results["dataset"] = {
        "n_trajectories": data.n_trajectories,
        "n_steps": data.n_steps,
        "dt": data.dt,
        "split": [len(split.train), len(split.validation), len(split.test)],
        "config": data.config,
    }
    timed("dataset")

    models, training = {}, {}
    contenders = {
        "RLDK": (ModelConfig(), cfg.members),
        "RLDK (one network)": (ModelConfig(), 1),
        "RLDK (paper size)": (ModelConfig.paper(), 1),
        "autoencoder": (ModelConfig(kind="autoencoder"), 1),
    }
    if cfg.members == 1:
        del contenders["RLDK (one network)"]
    for name, (mcfg, members) in contenders.items():
        _log(
            f"training {name} for {_limit(cfg.budget_s, cfg.train)}" + (f" ({members} networks)" if members > 1 else "")
        )
        model, res = _train(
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
        model.save(out / f"model_{name.lower().replace(' ', '_').replace('(', '').replace(')', '')}.npz")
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
    results["training"] = training
    results["training_speed"] = _training_speed(training)
    timed("training")

    _log(f"evaluating on {cfg.test_starts} fresh test starts (10 s, noise-free truth)")
    test = fresh_trajectories(system, n_starts=cfg.test_starts, n_steps=1000, seed=2024, dt=data.dt)
    bounded = ~np.any(np.abs(test["truth"]["u=0"][..., 0]) > np.pi, axis=1)
    accuracy, curves, predictions = {}, {}, {}
    for name, model in models.items():
        ev = evaluate(model, system, test)
        accuracy[name] = {
            "summary": _accuracy_summary(ev),
            "full": ev,
            "max_abs_eig_K": float(np.abs(np.linalg.eigvals(model.K)).max()),
        }
        curves[name] = {}
        for mode, correct in (("corrected", True), ("lifted", False)):
            with np.errstate(all="ignore"):
                pred = model.rollout(test["x0"], test["u"]["u=0"], correct=correct, on_diverge="ignore")
            predictions[(name, mode)] = pred
            curves[name][mode] = _pointwise_rmse(pred, test["truth"]["u=0"], bounded).tolist()
    results["accuracy"] = accuracy
    results["error_vs_horizon_u0"] = {"t_s": (np.arange(1001) * data.dt).tolist(), "rmse": curves}
    artefacts.update(test=test, bounded=bounded, predictions=predictions, models=models)
    timed("evaluation")

    _log("LQR on the true pendulum from the six starts")
    lqr = {
        design: {
            name: _lqr_study(models[name], system, cfg.lqr_seconds, **spec)
            for name in ("RLDK", "RLDK (paper size)", "DMDc")
        }
        for design, spec in LQR_DESIGNS.items()
    }
    artefacts["lqr"] = lqr["tuned"]
    results["lqr"] = {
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
    timed("lqr")

    if "control_seeds" in cfg.stages:
        results["control_seeds"] = _control_seeds(cfg, system, split, models)
        timed("control_seeds")
    if "sweep" in cfg.stages:
        results["noise_sweep"] = _noise_sweep(cfg, system)
        timed("noise_sweep")
    if "upright" in cfg.stages:
        results["upright"], artefacts["upright"] = _upright(cfg, system)
        timed("upright")

    _log("figures and report")
    results["figures"] = write_figures(out, results, artefacts)
    results["timings_s"]["total"] = time.perf_counter() - t_all
    payload = json.dumps(_jsonable(results), indent=1, allow_nan=False)
    atomic_write(out / "results.json", lambda f: f.write(payload.encode()))
    report = render_report(results)
    atomic_write(out / "report.md", lambda f: f.write(report.encode()))
    _log(f"done in {results['timings_s']['total']:.0f} s; wrote {out / 'report.md'}")
    return results


def _control_seeds(cfg: ReproduceConfig, system, split, models: dict) -> dict:
    """The tuned designs on the main RLDK over training seeds (the paper stage's model and one per
    `control_seeds`), against DMDc: six starts within 4 s, and settling over random starts."""
    from ..learn import ModelConfig

    rldk = {cfg.seed: models["RLDK"]}
    for seed in cfg.control_seeds:
        _log(f"control seeds: RLDK with seed {seed} for {_limit(cfg.budget_s, cfg.train)}")
        rldk[seed] = _train(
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
        "budget": _limit(cfg.budget_s, cfg.train),
        "designs": designs,
    }


def _noise_sweep(cfg: ReproduceConfig, system) -> dict:
    from ..learn import ModelConfig

    test = fresh_trajectories(system, n_starts=cfg.test_starts, n_steps=1000, seed=2025)
    rows = {}
    for var in cfg.sweep_noise:
        _log(
            f"noise sweep: process-noise variance {var:g} ({cfg.sweep_trajectories} trajectories, {_limit(cfg.sweep_budget_s, cfg.sweep_train)} per network)"
        )
        data = generate_dataset(
            system, n_trajectories=cfg.sweep_trajectories, process_noise_var=var, seed=cfg.seed + 1, threads=cfg.threads
        )
        split = data.split(seed=cfg.seed)
        fitted = {
            name: _train(
                mcfg, split.train, split.validation, cfg.sweep_budget_s, cfg.threads, cfg.seed, cfg.sweep_train
            )[0]
            for name, mcfg in (("RLDK", ModelConfig()), ("autoencoder", ModelConfig(kind="autoencoder")))
        } | {
            "EDMDc": fit_edmdc(split.train, degree=cfg.edmd_degree),
            "DMDc": fit_dmdc(split.train),
            "exact dictionary": fit_edmdc(split.train, dictionary=pendulum_dictionary),
        }
        rows[f"{var:g}"] = {
            name: _accuracy_summary(evaluate(m, system, test))["corrected_10s_u0"] for name, m in fitted.items()
        }
    return {
        "variances": list(cfg.sweep_noise),
        "metric": "10 s corrected-rollout RMSE, u = 0, bounded fresh starts",
        "rmse": rows,
        "budget_s": cfg.sweep_budget_s,
        "limit": _limit(cfg.sweep_budget_s, cfg.sweep_train),
        "n_trajectories": cfg.sweep_trajectories,
        "train_overrides": cfg.sweep_train,
    }


def _upright(cfg: ReproduceConfig, system):
    from ..learn import ModelConfig

    _log(
        f"upright: RLDK around θ = π ({cfg.upright_trajectories} trajectories, {_limit(cfg.upright_budget_s, cfg.train)}), LQR with |u| <= {cfg.upright_u_max:g}"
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
    model, res = _train(
        ModelConfig(x_eq=x_up), split.train, split.validation, cfg.upright_budget_s, cfg.threads, cfg.seed, cfg.train
    )
    offsets = [-1.0, -0.75, -0.5, -0.25, 0.25, 0.5, 0.75, 1.0]
    starts = [[np.pi + d, 0.0] for d in offsets]
    spec = {**LQR_DESIGNS["tuned"], "u_max": cfg.upright_u_max}
    study = _lqr_study(model, system, cfg.lqr_seconds, x_ref=x_up, starts=starts, on_model=False, **spec)
    summary = {k: v for k, v in study.items() if not k.startswith("_")}
    summary.update(
        offsets_rad=offsets,
        u_max=cfg.upright_u_max,
        training_wall_time_s=res.wall_time_s,
        held=[t is not None for t in study.get("settling_time_s", [None] * len(offsets))],
    )
    return summary, study


def _jsonable(obj):
    """Plain JSON types; non-finite floats become null (JSON has no NaN or infinity)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    return obj


def _fmt(v, spec=".3g") -> str:
    if v is None:
        return "—"
    if isinstance(v, float) and not np.isfinite(v):
        return "diverged" if np.isinf(v) or np.isnan(v) else str(v)
    return format(v, spec)


def _design_words(spec: dict) -> str:
    return (
        f"{spec['design']}, Q = diag({spec['Q'][0]:g}, {spec['Q'][1]:g}) on the state, |u| <= {spec['u_max'] or '∞'}"
        + (f", design radius {spec['design_radius']:g}" if spec["design_radius"] else "")
    )


def render_report(results: dict) -> str:
    """The tables of ``results.json`` as Markdown."""
    lines = [
        "# koopfast reproduction of the pendulum study\n",
        f"Command: `{results['command']}`; koopfast {results['versions']['koopfast']}, "
        f"torch {results['versions']['torch']}; total {results['timings_s'].get('total', 0):.0f} s.\n",
    ]
    ds = results["dataset"]
    lines.append(
        f"Dataset: {ds['n_trajectories']} trajectories x {ds['n_steps']} steps (dt {ds['dt']}), split {ds['split']}.\n"
    )
    lines.append("## Accuracy on fresh test starts (10 s, noise-free truth, bounded trajectories)\n")
    lines.append(
        "| model | training time | epochs | 10 s corrected, u = 0 | 10 s corrected, random u | 10 s pure lifted, u = 0 | 2 s corrected, u = 0 | one-step θ̇ RMSE | max abs eig K |"
    )
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for name, acc in results["accuracy"].items():
        s, tr = acc["summary"], results["training"][name]
        lines.append(
            f"| {name} | {tr['wall_time_s']:.1f} s | {tr['epochs']} | {_fmt(s['corrected_10s_u0'])} | {_fmt(s['corrected_10s_urand'])} | "
            f"{_fmt(s['lifted_10s_u0'])} | {_fmt(s['corrected_2s_u0'])} | {_fmt(s['one_step_theta_dot'])} | {acc['max_abs_eig_K']:.4f} |"
        )
    speed = results.get("training_speed")
    if speed:
        lines.append(
            f"\n## Training speed (equal budgets; the bar is the autoencoder's best validation RMSE, {speed['autoencoder_best_validation_rmse']:.3g})\n"
        )
        lines.append("| network | best validation RMSE | time to its best | time to reach the bar |")
        lines.append("|---|---|---|---|")
        for name, row in speed["models"].items():
            reach = row["time_to_autoencoder_best_s"]
            lines.append(
                f"| {name} | {row['best_validation_rmse']:.3g} | {row['time_to_own_best_s']:.1f} s | {'%.1f s' % reach if reach is not None else 'never'} |"
            )
    lqr = results["lqr"]
    for design, block in lqr["designs"].items():
        spec = block["spec"]
        lines.append(
            f"\n## LQR on the true pendulum, {design} design ({_design_words(spec)}, R = {lqr['R']}; {lqr['method']} time, "
            f"{lqr['seconds']:g} s; settled = |θ|, |θ̇| < {lqr['settle_band']} to the end)\n"
        )
        lines.append("| model | settling time per start | worst final abs error | max abs u |")
        lines.append("|---|---|---|---|")
        for name, st in block["models"].items():
            if "error" in st:
                lines.append(f"| {name} | design refused: {st['error']} | | |")
                continue
            times = ", ".join(_fmt(t, ".2f") if t is not None else "not settled" for t in st["settling_time_s"])
            lines.append(f"| {name} | {times} | {_fmt(max(st['final_abs_error']))} | {_fmt(max(st['max_abs_u']))} |")
    if "control_seeds" in results:
        cs = results["control_seeds"]
        lines.append(
            f"\n## LQR over training seeds (RLDK seeds {', '.join(map(str, cs['seeds']))}, {cs['budget']} each; "
            f"the paper's six starts and {cs['random_starts']} random starts in [-2, 2]², true pendulum)\n"
        )
        lines.append(
            "| design | model | seeds with all six starts settled within 4 s | random-start median settling time per seed (s) |"
        )
        lines.append("|---|---|---|---|")
        for name, block in cs["designs"].items():
            for model_name, per_seed in (("RLDK", block["RLDK"]), ("DMDc", {"-": block["DMDc"]})):
                rows = [r for r in per_seed.values() if "error" not in r]
                refused = len(per_seed) - len(rows)
                medians = ", ".join(_fmt(r["random_median_settling_s"], ".2f") for r in rows) + (
                    f"; {refused} design(s) refused" if refused else ""
                )
                within = sum(r["six_within_4s"] == 6 for r in rows)
                lines.append(
                    f"| {name} ({_design_words(block['spec'])}) | {model_name} | {within} of {len(per_seed)} | {medians} |"
                )
    if "noise_sweep" in results:
        sw = results["noise_sweep"]
        names = list(next(iter(sw["rmse"].values())))
        lines.append(
            f"\n## Noise sweep ({sw['metric']}; {sw['n_trajectories']} trajectories, {sw['limit']} per network)\n"
        )
        lines.append("| process-noise variance | " + " | ".join(names) + " |")
        lines.append("|---|" + "---|" * len(names))
        for var, row in sw["rmse"].items():
            lines.append(f"| {var} | " + " | ".join(_fmt(row[n]) for n in names) + " |")
    if "upright" in results:
        up = results["upright"]
        lines.append(
            f"\n## Upright stabilisation (RLDK trained around θ = π, LQR, |u| <= {up['u_max']:g}, true plant)\n"
        )
        if "error" in up:
            lines.append(f"Design refused: {up['error']}")
        else:
            lines.append("| offset from vertical (rad) | held | settling time | max abs u |")
            lines.append("|---|---|---|---|")
            for d, held, t, umax in zip(up["offsets_rad"], up["held"], up["settling_time_s"], up["max_abs_u"]):
                lines.append(
                    f"| {d:+.2f} | {'yes' if held else 'no'} | {_fmt(t, '.2f') + ' s' if t is not None else '—'} | {_fmt(umax)} |"
                )
    lines.append("\n## Timings\n")
    lines.append("| stage | seconds |")
    lines.append("|---|---|")
    for k, v in results["timings_s"].items():
        lines.append(f"| {k} | {v:.1f} |")
    lines.append("\nFigures: " + ", ".join(f"`{f}`" for f in results.get("figures", [])))
    return "\n".join(lines) + "\n"
