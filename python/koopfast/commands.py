"""What each `koopfast` subcommand does (`koopfast.cli` parses the arguments)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from ._core import InvalidInputError
from ._defaults import DEFAULT_MEMBERS
from ._io import atomic_write
from .generate import generate_dataset
from .koopman_model import KoopmanModel

# `koopfast train` flags -> TrainConfig fields.
_TRAIN_FLAGS = {
    "time_budget_s": "budget",
    "max_epochs": "max_epochs",
    "horizon": "horizon",
    "batch_size": "batch_size",
    "lr": "lr",
    "keep": "keep",
    "dtype": "dtype",
}


def _params(items: list[str] | None) -> dict:
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        try:
            out[key] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise InvalidInputError(f"--param: expected NAME=NUMBER, got {item!r}")
    return out


def generate(args: argparse.Namespace) -> int:
    from .systems import make_system

    system = make_system(args.system, _params(args.param))
    t0 = time.perf_counter()
    ds = generate_dataset(
        system,
        n_trajectories=args.n_trajectories,
        n_steps=args.n_steps,
        dt=args.dt,
        x0_low=args.x0_low,
        x0_high=args.x0_high,
        u_low=args.u_low,
        u_high=args.u_high,
        input_kind=args.input_kind,
        process_noise_var=args.process_noise_var,
        measurement_noise_var=args.measurement_noise_var,
        seed=args.seed,
    )
    elapsed = time.perf_counter() - t0
    path = ds.save(args.out)
    split = ds.split(seed=args.seed)
    print(ds.summary())
    print(f"  split train/validation/test: {len(split.train)}/{len(split.validation)}/{len(split.test)} trajectories")
    print(f"generated in {elapsed:.3f} s; wrote {path}")
    return 0


def _plant_of(model, args: argparse.Namespace):
    """The built-in system to run a model on: `--system` (with `--param`), which must match the one
    the file records, else the recorded one. The CLI simulates no custom system."""
    from .systems import make_system

    record = model.system
    if record is not None and record.get("custom"):
        raise InvalidInputError(
            f"model: trained on the custom system {record['name']!r}; evaluate it from Python with its PythonSystem"
        )
    if args.system is not None:
        system = make_system(args.system, _params(args.param))
        model.check_plant(system)
        return system
    if record is None:
        raise InvalidInputError("model: the file records no system; name it with --system (e.g. --system pendulum)")
    return make_system(record)


def _write_json(path: Path, payload: dict) -> None:
    from ._io import jsonable

    text = json.dumps(jsonable(payload), indent=1, allow_nan=False)
    atomic_write(path, lambda f: f.write(text.encode()))


def train(args: argparse.Namespace) -> int:
    from .data import load_dataset

    if args.members is not None and args.members < 1:
        raise InvalidInputError(f"--members: expected >= 1, got {args.members}")
    data = load_dataset(args.data)
    split = data.split(seed=args.seed)
    if args.kind in ("dmdc", "fourier", "rbf"):
        from .baselines import fit_baseline

        t0 = time.perf_counter()
        features = {"n_features": args.n_features, "length_scale": args.length_scale, "seed": args.seed}
        model = fit_baseline(args.kind, split.train, **({} if args.kind == "dmdc" else features))
        assert isinstance(model, KoopmanModel)  # these kinds run in the Rust engine
        path = model.save(args.out)
        print(f"fitted {args.kind} by least squares in {time.perf_counter() - t0:.2f} s; wrote {path}")
        return 0
    from .learn import ModelConfig, TrainConfig, to_koopman_model, train_default, train_model

    network_given = args.preset == "paper" or any(
        v is not None for v in (args.hidden, args.activation, args.n_observables, args.members)
    )
    kind = "rldk" if args.kind == "default" else args.kind
    network = dict(
        n_states=data.n_states,
        n_inputs=data.n_inputs,
        hidden=args.hidden,
        activation=args.activation or "tanh",
        n_observables=16 if args.n_observables is None else args.n_observables,
    )
    mcfg = ModelConfig.paper(**{k: network[k] for k in ("n_states", "n_inputs")}) if args.preset == "paper" else None
    mcfg = mcfg or ModelConfig(kind=kind, **network)
    mcfg.kind = kind
    out = Path(args.out)
    given = {key: getattr(args, name) for key, name in _TRAIN_FLAGS.items() if getattr(args, name) is not None}
    cfg = TrainConfig.for_kind(
        kind,
        **given,
        seed=args.seed,
        device=args.device,
        threads=args.threads,
        checkpoint=str(out.with_suffix(".checkpoint.npz")),
    )
    members = args.members if args.members is not None else (DEFAULT_MEMBERS if kind == "rldk" else 1)
    architectures = None
    if args.architectures:
        if args.members is not None or args.kind not in ("default", "rldk"):
            raise InvalidInputError("--architectures: chooses among RLDK candidates; leave out --members and --kind")
        architectures = "auto" if args.architectures == ["auto"] else args.architectures
    info = {"dataset": str(args.data)}
    if args.kind == "default" and not architectures:
        model, result = train_default(
            split.train,
            split.validation,
            cfg,
            model_config=mcfg if network_given else None,
            members=members if network_given else 1,
        )
        model.info.update(info)
        path = model.save(out)
        summary = {"candidates": result.candidates, "kept": result.kept}
    else:
        net, result = train_model(
            mcfg, split.train, split.validation, cfg, members=members, architectures=architectures
        )
        summary = {"architectures": result.architectures, "architecture": result.architecture} if architectures else {}
        path = to_koopman_model(net, data.dt, {"train_config": cfg.to_dict(), **info, **summary}, data=data).save(out)
        merged = net.config.members  # fewer than asked when the budget ran out first
    _write_json(
        out.with_suffix(".history.json"),
        {
            "history": result.history,
            "stop_reason": result.stop_reason,
            "wall_time_s": result.wall_time_s,
            "best_epoch": result.best_epoch,
            **summary,
        },
    )
    for row in result.architectures:
        print(
            f"  {row['name']}: validation score {row['validation_score']:.4g} "
            f"({row['epochs']} epochs, {row['wall_time_s']:.1f} s)"
        )
    for row in result.candidates:
        checks = row["checks"]
        print(
            f"  {row['name']}: validation score {row['validation_score']:.4g} ({row['seconds']:.1f} s; control checks "
            + ("passed" if checks["passed"] else f"failed: {checks['reason']}")
            + ")"
        )
    if result.candidates:
        print(f"kept {result.kept} of the default's candidates in {result.wall_time_s:.1f} s; wrote {path}")
        return 0
    asked = f" ({merged} of {members} networks merged)" if members > 1 and not architectures else ""
    chosen = f" '{result.architecture}', chosen by the validation score," if architectures else ""
    print(
        f"trained {kind}{chosen}{asked} for {result.wall_time_s:.1f} s ({len(result.history)} epochs, "
        f"{result.stop_reason}); best validation RMSE {result.best_validation_rmse:.4g}; wrote {path}"
    )
    return 0


def evaluate(args: argparse.Namespace) -> int:
    from .evaluate import evaluate, fresh_trajectories
    from .koopman_model import load

    rows = {}
    for path in args.models:
        model = load(path)
        system = _plant_of(model, args)
        test = fresh_trajectories(
            system, n_starts=args.n_starts, n_steps=int(round(args.seconds / model.dt)), dt=model.dt, seed=args.seed
        )
        horizons = tuple(h for h in (1.0, 2.0, 5.0, 10.0) if h <= args.seconds) or (args.seconds,)
        ev = evaluate(model, system, test, horizons_s=horizons)
        rows[path] = ev.to_dict()
        print(f"{path} ({system.name}, {args.n_starts} fresh starts, corrected rollout RMSE):")
        for label, entry in ev.inputs.items():
            cells = []
            for h, err in entry.mode("corrected").all.items():
                per_state = ", ".join(f"{name} {err.states[name]:.4g}" for name in model.state_names)
                cells.append(f"{h} {err.pooled:.4g} ({per_state})")
            print(f"  {label}: " + "; ".join(cells))
        assert ev.one_step is not None  # asked for by default
        print("  one step: " + ", ".join(f"{k} {v:.3g}" for k, v in ev.one_step.to_dict().items()))
    if args.out:
        _write_json(Path(args.out), rows)
        print(f"wrote {args.out}")
    return 0


def control(args: argparse.Namespace) -> int:
    import numpy as np

    from .control import design_lqr
    from .errors import ControlDesignError
    from .feedback import Controller
    from .koopman_model import load
    from .loops import closed_loop
    from .mpc import design_mpc
    from .systems import protocol

    model = load(args.model)
    system = _plant_of(model, args)
    n = model.n_states
    defaults = protocol(system).get("control", {})
    if args.start:
        starts = np.array(args.start, dtype=float)
    elif "starts" in defaults:
        starts = np.array(defaults["starts"])
    else:  # six starts in the inner half of the system's start box
        box = protocol(system)
        starts = 0.5 * np.random.default_rng(0).uniform(box["x0_low"], box["x0_high"], (6, n))
    if starts.ndim != 2 or starts.shape[1] != n:
        raise InvalidInputError(f"--start: expected {n} numbers per start")
    q = args.q if args.q is not None else defaults.get("Q", [1.0] * n)
    u_max = args.u_max if args.u_max is not None else defaults.get("u_max")
    if len(q) != n:
        raise InvalidInputError(f"--q: expected {n} state weights, got {len(q)}")
    try:
        ctrl: Controller
        if args.controller == "mpc":
            on_plant = {"plant": system} if args.predictor in ("exact", "local") else {}
            ctrl = design_mpc(model, Q=q, u_max=u_max, horizon=args.horizon, predictor=args.predictor, **on_plant)
            design, title = args.predictor, f"MPC (horizon {args.horizon}, {args.predictor} predictor"
        else:
            lqr = design_lqr(
                model, Q=q, u_max=u_max, design_radius=args.design_radius, method=args.method, design=args.design
            )
            ctrl, design = lqr, lqr.info["design"]
            title = f"LQR ({lqr.method}, {design} design"
    except ControlDesignError as exc:
        raise InvalidInputError(str(exc)) from None
    n_steps = int(round(args.seconds / model.dt))
    runs = {
        "model": closed_loop(model, ctrl, starts, n_steps, on_diverge="ignore"),
        system.name: closed_loop(model, ctrl, starts, n_steps, system=system, on_diverge="ignore"),
    }
    settle = lambda t: f"{t:.2f} s" if np.isfinite(t) else "not settled"  # noqa: E731
    print(
        f"{title}, Q = {q} on the state, |u| <= "
        f"{u_max if u_max is not None else 'inf'}) on the model and on the true {system.name}:"
    )
    print(f"| start | settled on the model | settled on the {system.name} | max |u| on the {system.name} |")
    print("|---|---|---|---|")
    plant = runs[system.name]
    for i, x0 in enumerate(starts.tolist()):
        print(
            f"| {x0} | {settle(runs['model'].settling_time[i])} | "
            f"{settle(plant.settling_time[i])} | {np.nanmax(np.abs(plant.inputs[i])):.3g} |"
        )
    counts = {k: int(np.isfinite(r.settling_time).sum()) for k, r in runs.items()}
    print(
        f"settled: {counts['model']}/{len(starts)} on the model, "
        f"{counts[system.name]}/{len(starts)} on the {system.name}"
    )
    if args.save:
        print(f"wrote {model.save(args.save, controller=ctrl)} (the model and this controller)")
    if args.out:
        _write_json(
            Path(args.out),
            {
                "starts": starts,
                "Q": q,
                "u_max": u_max,
                "design_radius": args.design_radius,
                "controller": args.controller,
                "method": getattr(ctrl, "method", None),
                "design": design,
                **{
                    on: {
                        "settling_time_s": r.settling_time,
                        "cost": r.cost,
                        "max_abs_u": np.nanmax(np.abs(r.inputs), axis=(1, 2)),
                    }
                    for on, r in runs.items()
                },
            },
        )
        print(f"wrote {args.out}")
    return 0


def export(args: argparse.Namespace) -> int:
    from .c_export import export_c
    from .koopman_model import load_controller

    controller = load_controller(args.model)
    if controller is None:
        raise InvalidInputError(
            f"{args.model}: holds no controller; save one with `koopfast control {args.model} --save FILE` "
            "or `model.save(path, controller=...)`"
        )
    out = export_c(controller, args.to, name=args.name, precision=args.precision)
    print(f"wrote {out.header} and {out.source} ({out.precision}; model SHA-256 {out.model_sha256[:16]}…)")
    return 0


def reproduce(args: argparse.Namespace) -> int:
    from .study.reproduce import ReproduceConfig, run

    if args.system != "pendulum":
        raise InvalidInputError(f"system: only 'pendulum' has a reproduction, got {args.system!r}")
    overrides = {
        k: v
        for k, v in {
            "budget_s": args.budget,
            "threads": args.threads,
            "seed": args.seed,
            "members": args.members,
        }.items()
        if v is not None
    }
    if args.skip:
        overrides["stages"] = [s for s in ReproduceConfig().stages if s not in args.skip]
    cfg = ReproduceConfig.quick_run(**overrides) if args.quick else ReproduceConfig(**overrides)
    run(args.out, cfg)
    return 0


def sweep(args: argparse.Namespace) -> int:
    from .sweep import EXAMPLE_SPEC
    from .sweep import sweep as run_sweep

    if args.write_example:
        atomic_write(args.write_example, lambda f: f.write(EXAMPLE_SPEC.encode()))
        print(f"wrote {args.write_example}")
        return 0
    if args.spec is None or args.out is None:
        raise InvalidInputError("sweep: give a SPEC and --out (or --write-example PATH)")
    rows = run_sweep(args.spec, args.out, address=args.address, resume=args.resume, asha=args.asha)
    counts = {status: sum(r["status"] == status for r in rows) for status in dict.fromkeys(r["status"] for r in rows)}
    print(f"{len(rows)} trials ({', '.join(f'{n} {s}' for s, n in counts.items())}); results in {args.out}")
    if counts.get("unfinished"):
        print(
            f"unfinished trials: after an interrupt, `koopfast sweep {args.spec} --out {args.out} --resume` runs them"
        )
    return 0
