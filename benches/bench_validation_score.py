"""Which score from a user's own data ranks trained models the way the held-out test does?

Models of different sizes, epoch counts and seeds (`MODELS`) are trained on one dataset of the
paper's protocol (8000 noisy pendulum trajectories, dataset seed 0, the train split; one torch
thread each, epochs rather than seconds, so a row does not depend on the machine's load) and kept
in runs/bench_validation_score/ (a rerun trains only the missing ones). Each is then scored twice:

- the held-out test of the reproduction: 1000 fresh noise-free starts (seed 2024), the corrected
  rollout's RMSE over 2 s and over 10 s, u = 0 and random u, bounded starts
  (`koopfast.evaluate`);
- candidate scores computed from the validation split alone (800 noisy trajectories of 2 s, what
  a user has), the corrected rollout of the trained model, states scaled by their σ (`SCORES`):
  - "whole trajectories": from each trajectory's first state to its end (the trainer's score
    before `TrainConfig.validation_horizon`, there on 400 trajectories);
  - "h steps from every k-th state": rollouts of h steps started at every k-th state of every
    trajectory, the mean squared error over the h steps, or at the h-th step alone; among them
    the trainer's default (10 steps from every 5th state of the first 400 trajectories).

Process noise adds the same error to every model's score, so only a score's ranking matters: the
table gives the Spearman rank correlation of each score with each test metric over all models.

``--dictionaries`` instead tunes the random Fourier features of EDMDc over the reproduction's grid
(50/100/200 features, length scales 0.5/1/2, ridges 1e-8/1e-5) on the same train split, choosing
by each of three validation sets and scores: the noisy validation split with the whole-trajectory
score, the same split with the short-window score (`baselines.validation_error`'s default), and
the reproduction's 300 noise-free 10 s validation starts (whole trajectories). It prints each
pick and its test errors.

Run:  .venv/bin/python benches/bench_validation_score.py [--jobs 2] [--dictionaries]
"""

from __future__ import annotations

import argparse
import multiprocessing
from pathlib import Path

import numpy as np

OUT = Path("runs/bench_validation_score")
# name: (ModelConfig settings, TrainConfig settings)
MODELS: dict[str, tuple[dict, dict]] = {
    "default, 44 epochs, seed 0": ({}, {"max_epochs": 44, "seed": 0}),
    "default, 44 epochs, seed 1": ({}, {"max_epochs": 44, "seed": 1}),
    "default, 44 epochs, seed 2": ({}, {"max_epochs": 44, "seed": 2}),
    "default, 3 epochs": ({}, {"max_epochs": 3}),
    "default, 12 epochs": ({}, {"max_epochs": 12}),
    "default, 120 epochs": ({}, {"max_epochs": 120}),
    "paper size, 90 epochs": ({"hidden": [6] * 8, "activation": "selu", "n_observables": 2}, {"max_epochs": 90}),
    "paper size, 10 epochs": ({"hidden": [6] * 8, "activation": "selu", "n_observables": 2}, {"max_epochs": 10}),
    "4 observables, 44 epochs": ({"n_observables": 4}, {"max_epochs": 44}),
    "32-32 tanh, 44 epochs": ({"hidden": [32, 32]}, {"max_epochs": 44}),
    "horizon 10, 44 epochs": ({}, {"max_epochs": 44, "horizon": 10}),
    "horizon 20, 20 epochs": ({}, {"max_epochs": 20, "horizon": 20}),
}
# name: (steps, every k-th start (None: whole trajectories), trajectories, the last step alone)
SCORES: dict[str, tuple[int | None, int, int, bool]] = {
    "whole trajectories": (None, 1, 800, False),
    **{f"{h} steps from every 10th state": (h, 10, 800, False) for h in (10, 25, 50, 100)},
    **{f"{h} steps from every state": (h, 1, 800, False) for h in (10, 25, 50)},
    **{f"step {h} alone, from every state": (h, 1, 800, True) for h in (10, 25, 50)},
    "10 steps from every 5th state of 400 (the trainer's)": (10, 5, 400, False),
}
TESTS = ("2s_u0", "10s_u0", "10s_urand")


def _data():
    from koopfast import Pendulum, generate_dataset

    return generate_dataset(Pendulum(), n_trajectories=8000, seed=0, threads=1).split(seed=0)


def _file(name: str) -> Path:
    return OUT / (name.replace(" ", "_").replace(",", "") + ".npz")


def train_one(name: str) -> str:
    import torch

    from koopfast.learn import ModelConfig, TrainConfig, build_model, to_koopman_model, train

    torch.set_num_threads(1)
    split = _data()
    model_settings, train_settings = MODELS[name]
    net = build_model(ModelConfig(**model_settings), seed=train_settings.get("seed", 0))
    cfg = TrainConfig(time_budget_s=None, threads=1, progress=False, **train_settings)
    train(net, split.train, split.validation, cfg)
    OUT.mkdir(parents=True, exist_ok=True)
    to_koopman_model(net, split.train.dt, data=split.train).save(_file(name))
    return name


def window_score(model, x: np.ndarray, u: np.ndarray, h: int | None, every: int = 10, last: bool = False) -> float:
    """Mean squared σ-scaled error of corrected rollouts of h steps (None: the whole trajectory from
    its first state) from every `every`-th state of trajectories x (N, T+1, n), u (N, T, m); over
    the h steps, or with `last` at the h-th step only."""
    from koopfast.evaluate import capped

    T = u.shape[1]
    starts = [0] if h is None else range(0, T - h + 1, every)
    h = T if h is None else h
    x0 = np.concatenate([x[:, k] for k in starts])
    uu = np.concatenate([u[:, k : k + h] for k in starts])
    truth = np.concatenate([x[:, k + 1 : k + h + 1] for k in starts])
    pred = model.rollout(x0, uu, threads=2, on_diverge="ignore")[:, 1:]
    err = capped((pred - truth) / model.norm_std) ** 2
    return float(np.mean(err[:, -1] if last else err))


def score(name: str, split, test) -> dict:
    from koopfast import Pendulum
    from koopfast.evaluate import evaluate
    from koopfast.koopman_model import load

    model = load(_file(name))
    ev = evaluate(model, Pendulum(), test)
    row = {"model": name}
    for label, key in (("u=0", "u0"), ("u~U(-1,1)", "urand")):
        for h in (2.0, 10.0):
            row[f"{h:g}s_{key}"] = ev.rmse(label, horizon_s=h)
    val = split.validation
    for key, (h, every, count, last) in SCORES.items():
        row[key] = window_score(model, val.x[:count], val.u[:count], h, every, last)
    return row


def dictionaries() -> None:
    """The Fourier-feature EDMDc picked by each validation set and score, and its test errors."""
    from koopfast import Pendulum
    from koopfast.baselines import tune_edmdc_features
    from koopfast.evaluate import evaluate, fresh_trajectories
    from koopfast.study.settings import ReproduceConfig
    from koopfast.study.stages import accuracy_summary, validation_starts

    split, cfg, system = _data(), ReproduceConfig(), Pendulum()
    test = fresh_trajectories(system, n_starts=1000, dt=split.train.dt, seed=2024)
    grid = (cfg.dictionary_features, cfg.dictionary_length_scales, cfg.dictionary_ridges)
    choices = {
        "noisy validation split, whole trajectories": (split.validation, None),
        "noisy validation split, 10 steps from every 5th state": (split.validation, 10),
        "300 noise-free validation starts, whole 10 s trajectories": (validation_starts(system, 300, split.train.dt), None),
    }  # fmt: skip
    print(
        "| chosen on | pick (features, length scale, ridge) | validation scores of the grid | test 2 s, u = 0 | test 10 s, u = 0 |"
    )
    print("|---|---|---|---|---|")
    for name, (validation, steps) in choices.items():
        model, rows = tune_edmdc_features(split.train, validation, "fourier", *grid, seed=0, threads=2, steps=steps)
        summary = accuracy_summary(evaluate(model, system, test))
        scores = [r["validation_rmse"] for r in rows]
        pick = f"{model.info['n_features']}, {model.info['length_scale']:g}, {model.info['ridge']:g}"
        print(
            f"| {name} | {pick} | {min(scores):.4g} to {max(scores):.4g} | "
            f"{summary['corrected_2s_u0']:.4f} | {summary['corrected_10s_u0']:.3f} |",
            flush=True,
        )


def main() -> None:
    from scipy.stats import spearmanr

    from koopfast import Pendulum
    from koopfast.evaluate import fresh_trajectories

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--jobs", type=int, default=2, help="trainings at a time (one torch thread each)")
    parser.add_argument("--dictionaries", action="store_true", help="the EDMDc tuning on each score instead")
    args = parser.parse_args()
    if args.dictionaries:
        dictionaries()
        return
    missing = [name for name in MODELS if not _file(name).exists()]
    with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
        for done in pool.imap_unordered(train_one, missing):
            print(f"trained {done}", flush=True)
    split = _data()
    test = fresh_trajectories(Pendulum(), n_starts=1000, dt=split.train.dt, seed=2024)
    rows = [score(name, split, test) for name in MODELS]
    scores = list(SCORES)
    print("| model | " + " | ".join(TESTS) + " | " + " | ".join(scores) + " |")
    print("|---|" + "---|" * (len(TESTS) + len(scores)))
    for r in rows:
        cells = [f"{r[k]:.4g}" for k in (*TESTS, *scores)]
        print(f"| {r['model']} | " + " | ".join(cells) + " |")
    print(f"\nSpearman rank correlation over {len(rows)} models:")
    print("| score | " + " | ".join(TESTS) + " |")
    print("|---|" + "---|" * len(TESTS))
    for s in [*scores, *TESTS]:
        rhos = [spearmanr([r[s] for r in rows], [r[t] for r in rows]).statistic for t in TESTS]
        print(f"| {s} | " + " | ".join(f"{rho:.2f}" for rho in rhos) + " |")


if __name__ == "__main__":
    main()
