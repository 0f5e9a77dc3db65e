"""The `koopfast` command line: generate a dataset, train, evaluate, control, reproduce the paper.

Every subcommand has --help; outputs are written atomically; bad arguments or files exit with
status 2 and a one-line message.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from . import InvalidInputError, generate_dataset
from ._defaults import DEFAULT_MEMBERS
from ._io import atomic_write
from .systems import SYSTEMS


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


def _generate(args: argparse.Namespace) -> int:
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


def _train(args: argparse.Namespace) -> int:
    from .data import load_dataset

    if args.members is not None and args.members < 1:
        raise InvalidInputError(f"--members: expected >= 1, got {args.members}")
    data = load_dataset(args.data)
    split = data.split(seed=args.seed)
    if args.kind == "dmdc":
        from .baselines import fit_dmdc

        t0 = time.perf_counter()
        path = fit_dmdc(split.train).save(args.out)
        print(f"fitted dmdc by least squares in {time.perf_counter() - t0:.2f} s; wrote {path}")
        return 0
    from .learn import ModelConfig, TrainConfig, to_koopman_model, train_model

    mcfg = (
        ModelConfig.paper(n_states=data.n_states, n_inputs=data.n_inputs)
        if args.preset == "paper"
        else ModelConfig(
            n_states=data.n_states,
            n_inputs=data.n_inputs,
            kind=args.kind,
            hidden=args.hidden,
            activation=args.activation,
            n_observables=args.n_observables,
        )
    )
    if args.preset == "paper":
        mcfg.kind = args.kind
    out = Path(args.out)
    given = {key: getattr(args, name) for key, name in _TRAIN_FLAGS.items() if getattr(args, name) is not None}
    cfg = TrainConfig(
        **given,
        seed=args.seed,
        device=args.device,
        threads=args.threads,
        checkpoint=str(out.with_suffix(".checkpoint.npz")),
    )
    members = args.members if args.members is not None else (DEFAULT_MEMBERS if mcfg.kind == "rldk" else 1)
    net, result = train_model(mcfg, split.train, split.validation, cfg, members=members)
    path = to_koopman_model(net, data.dt, {"train_config": cfg.to_dict(), "dataset": str(args.data)}, data=data).save(
        out
    )
    _write_json(
        out.with_suffix(".history.json"),
        {
            "history": result.history,
            "stop_reason": result.stop_reason,
            "wall_time_s": result.wall_time_s,
            "best_epoch": result.best_epoch,
        },
    )
    merged = net.config.members  # fewer than asked when the budget ran out first
    print(
        f"trained {mcfg.kind}{f' ({merged} of {members} networks merged)' if members > 1 else ''} "
        f"for {result.wall_time_s:.1f} s ({len(result.history)} epochs, {result.stop_reason}); "
        f"best validation RMSE {result.best_validation_rmse:.4g}; wrote {path}"
    )
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from .koopman_model import load
    from .study.evaluate import evaluate, fresh_trajectories

    rows = {}
    for path in args.models:
        model = load(path)
        system = _plant_of(model, args)
        test = fresh_trajectories(
            system, n_starts=args.n_starts, n_steps=int(round(args.seconds / model.dt)), dt=model.dt, seed=args.seed
        )
        horizons = tuple(h for h in (1.0, 2.0, 5.0, 10.0) if h <= args.seconds) or (args.seconds,)
        ev = evaluate(model, system, test, horizons_s=horizons)
        rows[path] = ev
        print(f"{path} ({system.name}, {args.n_starts} fresh starts, corrected rollout RMSE):")
        for label, entry in ev["inputs"].items():
            cells = []
            for h, err in entry["corrected"]["all"].items():
                per_state = ", ".join(f"{name} {err[name]:.4g}" for name in model.state_names)
                cells.append(f"{h} {err['pooled']:.4g} ({per_state})")
            print(f"  {label}: " + "; ".join(cells))
        print("  one step: " + ", ".join(f"{k} {v:.3g}" for k, v in ev["one_step"].items()))
    if args.out:
        _write_json(Path(args.out), rows)
        print(f"wrote {args.out}")
    return 0


def _control(args: argparse.Namespace) -> int:
    import numpy as np

    from .control import closed_loop, design_lqr
    from .errors import ControlDesignError
    from .koopman_model import load
    from .study.reproduce import LQR_DESIGNS, LQR_STARTS
    from .systems import protocol

    model = load(args.model)
    system = _plant_of(model, args)
    n = model.n_states
    pendulum = system.name == "pendulum"
    if args.start:
        starts = np.array(args.start, dtype=float)
    elif pendulum:
        starts = np.array(LQR_STARTS)
    else:  # six starts in the inner half of the system's start box
        box = protocol(system)
        starts = 0.5 * np.random.default_rng(0).uniform(box["x0_low"], box["x0_high"], (6, n))
    if starts.ndim != 2 or starts.shape[1] != n:
        raise InvalidInputError(f"--start: expected {n} numbers per start")
    tuned = LQR_DESIGNS["tuned"] if pendulum else {"Q": [1.0] * n, "u_max": None}
    q = args.q if args.q is not None else tuned["Q"]
    u_max = args.u_max if args.u_max is not None else tuned["u_max"]
    if len(q) != n:
        raise InvalidInputError(f"--q: expected {n} state weights, got {len(q)}")
    try:
        ctrl = design_lqr(
            model, Q=q, u_max=u_max, design_radius=args.design_radius, method=args.method, design=args.design
        )
    except ControlDesignError as exc:
        raise InvalidInputError(str(exc)) from None
    design = ctrl.info["design"]
    n_steps = int(round(args.seconds / model.dt))
    runs = {
        "model": closed_loop(model, ctrl, starts, n_steps, on_diverge="ignore"),
        system.name: closed_loop(model, ctrl, starts, n_steps, system=system, on_diverge="ignore"),
    }
    settle = lambda t: f"{t:.2f} s" if np.isfinite(t) else "not settled"  # noqa: E731
    print(
        f"LQR ({args.method}, {design} design, Q = {q} on the state, |u| <= "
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
    if args.out:
        _write_json(
            Path(args.out),
            {
                "starts": starts,
                "Q": q,
                "u_max": u_max,
                "design_radius": args.design_radius,
                "method": args.method,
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


def _reproduce(args: argparse.Namespace) -> int:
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
        overrides["stages"] = [s for s in ("paper", "sweep", "upright") if s not in args.skip]
    cfg = ReproduceConfig.quick_run(**overrides) if args.quick else ReproduceConfig(**overrides)
    run(args.out, cfg)
    return 0


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text}")
    return value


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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="koopfast", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    gen = sub.add_parser(
        "generate",
        help="generate a dataset of a built-in system (defaults: its protocol; the pendulum's is the paper's)",
    )
    gen.add_argument("--out", required=True, help="output .npz file")
    gen.add_argument("--system", choices=sorted(SYSTEMS), default="pendulum")
    gen.add_argument(
        "--param", action="append", metavar="NAME=VALUE", help="a system parameter, e.g. --param mu=2 (repeatable)"
    )
    gen.add_argument("--n-trajectories", type=int, default=8000)
    gen.add_argument("--n-steps", type=int, default=None, help="steps per trajectory (default: the system's protocol)")
    gen.add_argument("--dt", type=float, default=None, help="step (default: the system's protocol)")
    gen.add_argument(
        "--x0-low",
        type=float,
        nargs="+",
        default=None,
        help="lower corner of the start box (one number or one per state)",
    )
    gen.add_argument("--x0-high", type=float, nargs="+", default=None, help="upper corner of the start box")
    gen.add_argument(
        "--u-low", type=float, nargs="+", default=None, help="lower input bound (one number or one per input)"
    )
    gen.add_argument("--u-high", type=float, nargs="+", default=None, help="upper input bound")
    gen.add_argument("--input-kind", choices=["uniform", "bang"], default="uniform")
    gen.add_argument("--process-noise-var", type=float, default=1e-3)
    gen.add_argument("--measurement-noise-var", type=float, default=0.0)
    gen.add_argument("--seed", type=int, default=0)
    gen.set_defaults(run=_generate)

    tr = sub.add_parser(
        "train",
        help="train RLDK (default) or the autoencoder baseline on a dataset file",
        description="Train a model. Flags left out take the defaults of koopfast.learn.TrainConfig.",
    )
    tr.add_argument("--data", required=True, help="dataset .npz from `koopfast generate`")
    tr.add_argument("--out", required=True, help="output model .npz (a .checkpoint.npz and .history.json go beside it)")
    tr.add_argument(
        "--kind",
        choices=["rldk", "autoencoder", "dmdc"],
        default="rldk",
        help="dmdc: the linear least-squares baseline (no training)",
    )
    tr.add_argument(
        "--preset", choices=["default", "paper"], default="default", help="'paper': the authors' 2->6x8 SELU network"
    )
    tr.add_argument("--hidden", type=int, nargs="+", default=[64, 64])
    tr.add_argument("--activation", choices=["tanh", "selu", "relu", "elu", "identity"], default="tanh")
    tr.add_argument("--n-observables", type=int, default=16)
    # Defaults (None) come from TrainConfig, so they are defined once.
    tr.add_argument("--budget", type=_positive_float, help="training seconds, the final refit included")
    tr.add_argument("--max-epochs", type=int, help="epoch budget")
    tr.add_argument("--horizon", type=int, help="steps of the multi-step loss")
    tr.add_argument("--batch-size", type=int, help="trajectory windows per batch")
    tr.add_argument("--lr", type=_positive_float, help="Adam learning rate")
    tr.add_argument("--keep", choices=["last", "best"], help="final weights, or the best on validation")
    tr.add_argument(
        "--dtype",
        choices=["float64", "float32"],
        help="network precision while training (default float64; the least squares are float64 either way)",
    )
    tr.add_argument(
        "--members",
        type=int,
        help="RLDK networks trained in turn on shares of the budget and merged into "
        f"one (default: {DEFAULT_MEMBERS} for RLDK, 1 for the autoencoder)",
    )
    tr.add_argument("--device", default="cpu", help="cpu or cuda")
    tr.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads (default: re-chosen every epoch from the cores other programs leave free)",
    )
    tr.add_argument("--seed", type=int, default=0)
    tr.set_defaults(run=_train)

    ev = sub.add_parser(
        "evaluate", help="prediction accuracy of model files on fresh test starts of the system each was trained on"
    )
    ev.add_argument("models", nargs="+", help="model .npz files")
    ev.add_argument("--n-starts", type=int, default=100)
    ev.add_argument("--seconds", type=_positive_float, default=10.0)
    ev.add_argument("--seed", type=int, default=2024)
    ev.add_argument(
        "--system",
        choices=sorted(SYSTEMS),
        help="the plant, for a file that records none (else it must match the file's)",
    )
    ev.add_argument("--param", action="append", metavar="NAME=VALUE", help="a parameter of --system (repeatable)")
    ev.add_argument("--out", help="write all numbers to this JSON file")
    ev.set_defaults(run=_evaluate)

    ct = sub.add_parser(
        "control", help="design LQR on a model file and run it on the model and on the true system it was trained on"
    )
    ct.add_argument("model", help="model .npz file")
    ct.add_argument(
        "--q",
        type=float,
        nargs="+",
        default=None,
        help="weights of the state block of Q, rest 0 (default: pendulum 40 4, else 1 each)",
    )
    ct.add_argument(
        "--u-max", type=_positive_float, default=None, help="input saturation (default: pendulum 5, else none)"
    )
    ct.add_argument(
        "--design-radius", type=_positive_float, default=None, help="cap on |eig K| for the design copy (default: none)"
    )
    ct.add_argument("--method", choices=["continuous", "discrete"], default="continuous")
    ct.add_argument(
        "--design",
        choices=["linearised", "lifted"],
        default=None,
        help="LQR on the learned map linearised at the reference, a state gain (default; for an autoencoder: lifted), "
        "or on the lifted model (the paper)",
    )
    ct.add_argument("--seconds", type=_positive_float, default=20.0)
    ct.add_argument(
        "--start",
        type=float,
        nargs="+",
        action="append",
        help="a start state (repeatable); default: the paper's six for the pendulum, else six in the start box",
    )
    ct.add_argument(
        "--system",
        choices=sorted(SYSTEMS),
        help="the plant, for a file that records none (else it must match the file's)",
    )
    ct.add_argument("--param", action="append", metavar="NAME=VALUE", help="a parameter of --system (repeatable)")
    ct.add_argument("--out", help="write the results to this JSON file")
    ct.set_defaults(run=_control)

    rp = sub.add_parser("reproduce", help="the paper's study end to end: models, baselines, figures, report")
    rp.add_argument("system", choices=["pendulum"], help="which study (only the pendulum)")
    rp.add_argument("--out", required=True, help="output folder")
    rp.add_argument(
        "--quick", action="store_true", help="small sizes and budgets: a smoke run of every stage in under 2 minutes"
    )
    rp.add_argument(
        "--budget",
        type=_positive_float,
        default=None,
        help="training seconds per network (default 60; --quick trains to epoch caps instead)",
    )
    rp.add_argument("--skip", nargs="+", choices=["sweep", "upright"], help="stages to leave out")
    rp.add_argument(
        "--members",
        type=int,
        default=None,
        help=f"networks merged into the main RLDK (default {DEFAULT_MEMBERS}; "
        "above 1, one network is also trained beside it)",
    )
    rp.add_argument("--threads", type=int, default=None)
    rp.add_argument("--seed", type=int, default=None)
    rp.set_defaults(run=_reproduce)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except (InvalidInputError, FileNotFoundError, ValueError) as exc:
        print(f"koopfast {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
