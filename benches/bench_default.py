"""The default model (`koopfast.learn.train_default`) against the baselines it should contain, per
plant, on the user's own data.

Contenders, each fitted on the same training split:
- "default": `train_default` with `--budget` seconds (the tuning of its dictionary included);
- "DMDc";
- "tuned dictionary": `tune_edmdc_features(train, validation)` with its defaults, over every
  training pair (what a user tuning random Fourier features would fit);
- "ensemble": the previous default, `train_model(ModelConfig(), members=2)` for `--budget` s.

Plants and scores:
- ``pendulum``: the paper's protocol, one dataset of 8000 noisy trajectories per `--seeds`, 1000
  noise-free test starts (seed 2024), corrected rollouts at u = 0: RMSE at 2 s and 10 s over the
  bounded starts, and separatrix misses;
- ``cartpole`` (T2's data, `generate_dataset(CartPole())`, 4000 trajectories), ``dcmotor``
  (`generate_dataset(DcMotor())`, 1000 trajectories of 10 s), ``quadrotor`` (examples/own_plant.py's 1000 ragged noisy
  trajectories), ``inverted-pendulum`` (examples/gym_inverted_pendulum.py's 2000 MuJoCo episodes)
  and ``gym-pendulum`` (examples/gym_pendulum.py's 2000 episodes): the held-out test split's corrected
  rollouts of `HORIZONS_S` seconds from every 5th state, RMSE scaled by the training data's σ, one
  dataset per `--plant-seeds`, and the default's paired difference from the tuned dictionary over
  the test trajectories in standard errors (z).

`--train JSON` gives the default's `TrainConfig` overrides (a lever; with `--no-baselines` the
baselines are those of the run without it). One torch thread and one BLAS thread per run.
Rows are appended to `--out` as JSON lines; a rerun skips what is there (same budget and lever).
Run:  OMP_NUM_THREADS=1 .venv/bin/python benches/bench_default.py [--plants pendulum cartpole ...]
          [--seeds 0 1 2 3 4] [--plant-seeds 0 1 2] [--budget 30] [--train '{"batch_size": 512}' --no-baselines]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
from bench_rows import append_row, load_rows

ROOT = Path(__file__).resolve().parents[1]
PLANTS = ("pendulum", "cartpole", "dcmotor", "quadrotor", "inverted-pendulum", "gym-pendulum")
# Held-out prediction horizon per plant (s): the cart-pole's trajectories are half a second long,
# the gym examples score half a second as their own examples do.
HORIZONS_S = {"cartpole": 0.5, "dcmotor": 1.0, "quadrotor": 1.0, "inverted-pendulum": 0.5, "gym-pendulum": 0.5}


def _example(name: str):
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        return __import__(name)
    finally:
        sys.path.pop(0)


def plant_data(plant: str, seed: int):
    """The dataset of `plant` (the module docstring's list)."""
    import koopfast

    if plant == "pendulum":
        return koopfast.generate_dataset(koopfast.Pendulum(), n_trajectories=8000, seed=seed)
    if plant == "cartpole":
        return koopfast.generate_dataset(koopfast.CartPole(), n_trajectories=4000, seed=seed)
    if plant == "dcmotor":
        return koopfast.generate_dataset(koopfast.DcMotor(), n_trajectories=1000, seed=seed)
    if plant == "quadrotor":
        own = _example("own_plant")
        system = koopfast.PythonSystem(own.quadrotor, 6, 2, name="planar-quadrotor", state_names=own.STATES)
        xs, us = own.measured_trajectories(system, 1000, np.random.default_rng(seed))
        return koopfast.Dataset.from_trajectories(xs, us, own.DT, state_names=own.STATES, system=system)
    if plant == "inverted-pendulum":
        gym = _example("gym_inverted_pendulum")
        return gym.collect_data(koopfast.gym.plant(gym.ENV), 1000)
    gym = _example("gym_pendulum")
    return koopfast.gym.collect(gym.ENV, 2000, max_steps=40, seed=seed, reset_options={"x_init": 0.5, "y_init": 1.0})


def contenders(split, budget: float, seed: int, train: dict, baselines: bool) -> dict:
    from koopfast.baselines import fit_dmdc, tune_edmdc_features
    from koopfast.learn import ModelConfig, TrainConfig, to_koopman_model, train_default, train_model

    out, seconds = {}, {}
    cfg = TrainConfig(time_budget_s=budget, progress=False, threads=1, seed=seed)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out["default"], result = train_default(split.train, split.validation, replace(cfg, **train))
    seconds["default"] = time.perf_counter() - t0
    kept = {"kept": result.kept, "candidates": [(r["name"], r["validation_score"]) for r in result.candidates]}
    if not baselines:
        return {"models": out, "seconds": seconds, "default": kept}
    t0 = time.perf_counter()
    out["DMDc"] = fit_dmdc(split.train)
    seconds["DMDc"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    out["tuned dictionary"], _ = tune_edmdc_features(split.train, split.validation, seed=seed, threads=1)
    seconds["tuned dictionary"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    n, m = split.train.n_states, split.train.n_inputs
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        net, _ = train_model(ModelConfig(n_states=n, n_inputs=m), split.train, split.validation, cfg, members=2)
    out["ensemble"] = to_koopman_model(net, split.train.dt, data=split.train)
    seconds["ensemble"] = time.perf_counter() - t0
    return {"models": out, "seconds": seconds, "default": kept}


def run(plant: str, seed: int, budget: float, train: dict, baselines: bool) -> dict:
    import torch

    import koopfast
    from koopfast.evaluate import evaluate, fresh_trajectories
    from koopfast.study.stages import RANDOM_U, accuracy_summary
    from koopfast.validation import validation_windows, window_rmse

    torch.set_num_threads(1)
    data = plant_data(plant, seed)
    split = data.split(seed=seed)
    fitted = contenders(split, budget, seed, train, baselines)
    scores = {}
    if plant == "pendulum":
        system = koopfast.Pendulum()
        test = fresh_trajectories(system, n_starts=1000, dt=data.dt, seed=2024)
        for name, model in fitted["models"].items():
            rollouts = [("u=0", "corrected"), (RANDOM_U, "corrected")]
            s = accuracy_summary(evaluate(model, system, test, rollouts=rollouts, one_step=False))
            scores[name] = {
                "2s": s["corrected_2s_u0"],
                "10s": s["corrected_10s_u0"],
                "10s_urand": s["corrected_10s_urand"],
                "misses": s["separatrix_misses_u0"],
            }
    else:
        steps = int(round(HORIZONS_S[plant] / data.dt))
        x, u = validation_windows(split.test, len(split.test), steps, steps)
        std = split.train.x_flat.std(axis=0)
        scale = np.where(std > 0, std, 1.0)
        # The windows run start by start over the test trajectories long enough to hold one (all of
        # them where none is): the squared error per trajectory, for a paired comparison.
        long_enough = int((split.test.lengths >= steps).sum()) or len(split.test)
        per_trajectory = {}
        for name, model in fitted["models"].items():
            scores[name] = {"held_out": window_rmse(model, x, u, 1, scale=scale)}
            pred = model.rollout(x[:, 0], u, correct=True, threads=1, on_diverge="ignore")
            err = (((pred[:, 1:] - x[:, 1:]) / scale) ** 2).mean(axis=(1, 2))
            per_trajectory[name] = err.reshape(-1, long_enough).mean(axis=0)
        if "tuned dictionary" in per_trajectory:
            # The default's mean squared error less the tuned dictionary's, in standard errors of
            # that paired difference over the test trajectories: |z| < 2 is a tie the test cannot split.
            diff = per_trajectory["default"] - per_trajectory["tuned dictionary"]
            spread = diff.std(ddof=1) / np.sqrt(len(diff))
            scores["default"]["z_vs_dictionary"] = float(diff.mean() / spread) if spread > 0 else 0.0
    return {
        "plant": plant,
        "seed": seed,
        "budget": budget,
        "train": train,
        "scores": scores,
        "seconds": fitted["seconds"],
        "default": fitted["default"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--plants", nargs="+", choices=PLANTS, default=list(PLANTS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="the pendulum's dataset seeds")
    ap.add_argument("--plant-seeds", type=int, nargs="+", default=[0], help="the other plants' dataset seeds")
    ap.add_argument("--budget", type=float, default=30.0, help="training seconds of the default and the ensemble")
    ap.add_argument(
        "--train", type=json.loads, default={}, help="TrainConfig overrides of the default, as JSON (a lever)"
    )
    ap.add_argument(
        "--no-baselines", action="store_true", help="the default alone (the baselines of a run without --train)"
    )
    ap.add_argument("--out", type=Path, default=Path("runs/bench_default.jsonl"))
    args = ap.parse_args()
    rows_of = lambda r: (r["plant"], r["seed"], r["budget"], json.dumps(r.get("train", {})))  # noqa: E731
    done = {rows_of(r): r for r in load_rows(args.out)}
    base = {(r["plant"], r["seed"], r["budget"]): r for r in done.values() if not r.get("train")}
    rows = []
    for plant in args.plants:
        for seed in args.seeds if plant == "pendulum" else args.plant_seeds:
            key = (plant, seed, args.budget, json.dumps(args.train))
            if key not in done:
                done[key] = run(plant, seed, args.budget, args.train, not args.no_baselines)
                append_row(args.out, done[key])
                print(f"{plant} seed {seed} done: kept {done[key]['default']['kept']}", flush=True)
            row = done[key]
            if args.no_baselines:  # the baselines of the run without a lever, on the same data
                row = {**row, "scores": {**base[key[:3]]["scores"], "default": row["scores"]["default"]}}
            rows.append(row)
    names = ["default", "DMDc", "tuned dictionary", "ensemble"]
    pendulum = [r for r in rows if r["plant"] == "pendulum"]
    if pendulum:
        print(f"\npendulum, {len(pendulum)} dataset seeds, {args.budget:g} s; medians (per seed: kept)")
        print("| model | 2 s | 10 s | 10 s, random u | separatrix misses |\n|---|---|---|---|---|")
        for name in names:
            med = lambda k: np.median([r["scores"][name][k] for r in pendulum])  # noqa: E731
            print(f"| {name} | {med('2s'):.4f} | {med('10s'):.3f} | {med('10s_urand'):.3f} | {med('misses'):g} |")
        print("\n| seed | " + " | ".join(f"{n} 2 s / 10 s / misses" for n in names) + " | kept |")
        print("|" + "---|" * (len(names) + 2))
        for r in pendulum:
            cells = " | ".join(
                f"{r['scores'][n]['2s']:.4f} / {r['scores'][n]['10s']:.3f} / {r['scores'][n]['misses']}" for n in names
            )
            print(f"| {r['seed']} | {cells} | {r['default']['kept']} |")
    others = [r for r in rows if r["plant"] != "pendulum"]
    if others:
        print("\n| plant | seed | horizon | " + " | ".join(names) + " | default − dictionary (z) | kept |")
        print("|" + "---|" * (len(names) + 5))
        for r in others:
            cells = " | ".join(f"{r['scores'][n]['held_out']:.4g}" for n in names)
            z = r["scores"]["default"].get("z_vs_dictionary")
            z_cell = "" if z is None else f"{z:+.2f}"
            plant = r["plant"]
            print(f"| {plant} | {r['seed']} | {HORIZONS_S[plant]:g} s | {cells} | {z_cell} | {r['default']['kept']} |")


if __name__ == "__main__":
    main()
