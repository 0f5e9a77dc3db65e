"""Time the normal equations of a fixed-dictionary EDMDc fit (`koopfast.baselines.normal_equations`,
which every `fit_edmdc_features` and each configuration of `tune_edmdc_features` forms) against the
plain products over the copied-out one-step pairs (`tests/reference.py`), side by side in one run
(round-robin, medians), on the paper's pendulum data with random Fourier features. With `--tune`,
also the time of `tune_edmdc_features` over its default grid on the noisy train/validation split of
8000 trajectories (what a user tuning on their own data runs; 18 configurations, 9 normal equations).
Run:

    .venv/bin/python benches/bench_normal_equations.py [--trajectories 2000] [--features 50 200] [--repeats 3] [--tune]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

import koopfast
from koopfast.baselines import dictionary_model, normal_equations, tune_edmdc_features

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from reference import pair_normal_equations  # noqa: E402  (the plain numpy implementation)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trajectories", type=int, default=2000)
    parser.add_argument("--features", type=int, nargs="+", default=[50, 200])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--tune", action="store_true", help="also time the tuning on 8000 trajectories")
    args = parser.parse_args()
    data = koopfast.generate_dataset(n_trajectories=args.trajectories, seed=0)
    pairs = int(data.lengths.sum())
    print(f"{args.trajectories} trajectories, {pairs} pairs, Rust lift on {args.threads} threads")
    print("| features | koopfast (s) | plain pairs (s) | ratio | max |Δ| |")
    print("|---|---|---|---|---|")
    for n_features in args.features:
        model = dictionary_model(data, "fourier", n_features, 1.0, 0, None)
        times: dict[str, list[float]] = {"koopfast": [], "plain": []}
        for _ in range(args.repeats):
            start = time.perf_counter()
            ours = normal_equations(model, data, args.threads)
            times["koopfast"].append(time.perf_counter() - start)
            start = time.perf_counter()
            plain = pair_normal_equations(model, data)
            times["plain"].append(time.perf_counter() - start)
        ours_s, plain_s = (statistics.median(times[k]) for k in ("koopfast", "plain"))
        gap = max(float(np.abs(a - b).max()) for a, b in zip(ours, plain))
        print(f"| {n_features} | {ours_s:.2f} | {plain_s:.2f} | {plain_s / ours_s:.2f}× | {gap:.1e} |")
    if args.tune:
        split = koopfast.generate_dataset(n_trajectories=8000, seed=0).split(seed=0)
        start = time.perf_counter()
        model, rows = tune_edmdc_features(split.train, split.validation, threads=args.threads)
        info = model.info
        print(
            f"tune_edmdc_features, {len(rows)} configurations over {int(split.train.lengths.sum())} pairs: "
            f"{time.perf_counter() - start:.1f} s, picked ({info['n_features']}, {info['length_scale']}, {info['ridge']:g})"
        )


if __name__ == "__main__":
    main()
