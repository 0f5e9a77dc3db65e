"""What the MPC benches share: training the contenders on one dataset, and scoring a tracking run.

The contenders of every task: RLDK (koopfast's default network unless `--architecture` names
another of `koopfast.learn.ARCHITECTURES`, or `default` for the model `train_default` keeps; one
per training seed), DMDc, and
EDMDc on random Fourier features tuned on noise-free validation starts as the reproduction tunes
them (its grid, whole-trajectory rollouts), each fitted on the same training split.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import koopfast
from koopfast.baselines import fit_dmdc, tune_edmdc_features
from koopfast.learn import ARCHITECTURES, Architecture, ModelConfig, TrainConfig, train_default
from koopfast.study.settings import ReproduceConfig
from koopfast.study.stages import train_network, validation_starts


def arguments(doc: str, quick_help: str) -> argparse.ArgumentParser:
    """The options every MPC task bench takes (it may add its own)."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--budget", type=float, default=60.0, help="training seconds per RLDK")
    ap.add_argument("--threads", type=int, default=None, help="training threads")
    ap.add_argument("--quick", action="store_true", help=quick_help)
    ap.add_argument("--json", default=None, help="write the numbers here")
    ap.add_argument(
        "--cache", default=None,
        help="a folder to keep the trained RLDK models in (and reuse); its files are named by architecture and "
        "seed only, so use one folder per data and training setting",
    )  # fmt: skip
    ap.add_argument("--lifted-weight", type=float, default=None, help="TrainConfig.lifted_weight of the RLDK models")
    ap.add_argument("--horizon", type=int, default=None, help="TrainConfig.horizon of the RLDK models")
    ap.add_argument(
        "--architecture", default="ensemble", choices=sorted(ARCHITECTURES) + ["default"],
        help="the RLDK network (a candidate of koopfast.learn.ARCHITECTURES; default: koopfast's default ensemble), "
        "or 'default': the model train_default keeps (RLDK on a tuned dictionary, or a baseline it beat)",
    )  # fmt: skip
    return ap


def quick_training() -> dict:
    """Training overrides for a smoke run: a few small epochs, no time budget."""
    return {"batch_size": 256, "batches_per_epoch": 5, "max_epochs": 3}


def trained_rldk(split, args: argparse.Namespace, train: dict | None = None) -> list:
    """One RLDK per seed of `args` (the options of `arguments`) trained on `split`: the network,
    member count and training overrides of the architecture `args` names, then `train`'s and
    `args`' overrides of `TrainConfig`; with `args.cache` each is saved there and loaded instead of
    trained when its file exists."""
    n, m = split.train.n_states, split.train.n_inputs
    # The default's overrides are `train` and `args`' alone (it sets its own network's).
    arch = ARCHITECTURES.get(args.architecture, Architecture("default"))
    given = {"lifted_weight": args.lifted_weight, "horizon": args.horizon}
    given = {name: value for name, value in given.items() if value is not None}
    overrides = {**arch.train, **(train or {}), **given, **(quick_training() if args.quick else {})}
    models = []
    for seed in args.seeds:
        path = None if args.cache is None else Path(args.cache) / f"rldk_{args.architecture}_seed{seed}.npz"
        if path is not None and path.exists():
            models.append(koopfast.load(path))
            continue
        t0 = time.perf_counter()
        budget = None if args.quick else args.budget
        if args.architecture == "default":
            tcfg = TrainConfig(time_budget_s=budget, threads=args.threads, seed=seed, progress=False, **overrides)
            model, result = train_default(split.train, split.validation, tcfg)
            print(f"default seed {seed}: kept {result.kept} in {time.perf_counter() - t0:.0f} s", flush=True)
        else:
            model, _ = train_network(
                ModelConfig(n_states=n, n_inputs=m, **arch.model), split.train, split.validation,
                budget, args.threads, seed, overrides, members=arch.members,
            )  # fmt: skip
            print(f"RLDK seed {seed}: trained in {time.perf_counter() - t0:.0f} s", flush=True)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            model.save(path)
        models.append(model)
    return models


def contenders(system, data, args: argparse.Namespace, train: dict | None = None) -> dict:
    """{"DMDc": model, "RFF": model, "RLDK": [model per seed]} fitted on `data`'s training split
    (the RLDK models by `trained_rldk`)."""
    split = data.split(seed=0)
    cfg = ReproduceConfig.quick_run() if args.quick else ReproduceConfig()
    validation = validation_starts(system, cfg.dictionary_validation_starts, data.dt)
    rff, _ = tune_edmdc_features(
        split.train, validation, "fourier", cfg.dictionary_features, cfg.dictionary_length_scales,
        cfg.dictionary_ridges, seed=0, threads=args.threads, steps=None,
    )  # fmt: skip
    rldk = trained_rldk(split, args, train)
    return {"DMDc": fit_dmdc(split.train), "RFF": rff, "RLDK": rldk}


def run_loop(model, controller, x0, n_steps, plant, threads: int = 1) -> tuple[object, float]:
    """The closed loop on `plant` and its wall time per trajectory step (µs; controller and plant
    together, one thread unless told)."""
    t0 = time.perf_counter()
    run = koopfast.closed_loop(
        model, controller, x0, n_steps, system=plant, check_system=False, threads=threads, on_diverge="ignore"
    )
    return run, (time.perf_counter() - t0) / (len(x0) * n_steps) * 1e6


def table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def spread(values) -> str:
    """Median [min, max] of a list."""
    v = np.asarray(values, dtype=float)
    if len(v) == 1:
        return f"{v[0]:.4g}"
    return f"{np.median(v):.4g} [{v.min():.4g}, {v.max():.4g}]"
