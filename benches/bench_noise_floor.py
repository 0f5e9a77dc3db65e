"""The noise floor of the paper's dataset: how well least squares on the pendulum's *exact* model
structure (`pendulum_dictionary`: no approximation error) predicts 10 s ahead when fitted on noisy
data, over several noise realisations of the dataset. No learned model, fitted by least squares on
such data, can expect to beat this by much: with Gaussian process noise and exact states, least
squares is the maximum-likelihood fit of that structure. The same structure padded with 12 random
features (as many coefficients per state row as RLDK's default) shows what extra coefficients cost
on the same noise. Prints a markdown table.

Run:  .venv/bin/python benches/bench_noise_floor.py [--seeds 0 1 … 9] [--trajectories 8000 32000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import koopfast
from koopfast.baselines import fit_dmdc, fit_edmdc, pendulum_dictionary
from koopfast.study.evaluate import evaluate, fresh_trajectories


def padded_dictionary(n_random: int, seed: int):
    """The exact dictionary plus `n_random` fixed random tanh features of x: observables that carry
    nothing the map needs, so all they add is coefficients fitted on the noise."""
    rng = np.random.default_rng(seed)
    weights, bias = rng.normal(0.0, 0.8, (2, n_random)), rng.normal(0.0, 0.5, n_random)
    return lambda x: np.concatenate([pendulum_dictionary(x), np.tanh(x @ weights + bias)], axis=-1)


FITS = {
    "exact dictionary": lambda train, seed: fit_edmdc(train, dictionary=pendulum_dictionary),
    # As many coefficients per state row as RLDK's default (2 states + 16 observables + 1 input).
    "exact + 12 random tanh": lambda train, seed: fit_edmdc(train, dictionary=padded_dictionary(12, seed)),
    "DMDc": lambda train, seed: fit_dmdc(train),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=list(range(10)),
        help="dataset seeds (koopfast's default dataset is seed 0)",
    )
    parser.add_argument(
        "--trajectories", type=int, nargs="+", default=[8000, 32000], help="dataset sizes (the paper's: 8000)"
    )
    parser.add_argument("--noise", type=float, default=1e-3, help="process-noise variance (the paper's: 1e-3)")
    args = parser.parse_args()
    system = koopfast.Pendulum()
    test = fresh_trajectories(system, n_starts=100, n_steps=1000, seed=2024)
    print(
        f"10 s corrected-rollout RMSE on the training bench's 100 fresh starts (noise-free truth, bounded starts), "
        f"least squares on the train split (80 %) of each dataset; process-noise variance {args.noise:g}\n"
    )
    print(
        "| trajectories | fit | " + " | ".join(f"seed {s}" for s in args.seeds) + " | median u = 0 | median u random |"
    )
    print("|---|---|" + "---|" * len(args.seeds) + "---|---|")
    t0 = time.perf_counter()
    for n in args.trajectories:
        rows = {name: [] for name in FITS}
        for seed in args.seeds:
            train = (
                koopfast.generate_dataset(system, n_trajectories=n, process_noise_var=args.noise, seed=seed)
                .split(seed=0)
                .train
            )
            for name, fit in FITS.items():
                inputs = evaluate(fit(train, seed), system, test)["inputs"]
                rows[name].append([inputs[k]["corrected"]["bounded"]["10s"]["pooled"] for k in ("u=0", "u~U(-1,1)")])
        for name, values in rows.items():
            values = np.array(values)
            cells = " | ".join(f"{a:.3f} / {b:.3f}" for a, b in values)
            median = np.median(values, axis=0)
            print(f"| {n} | {name} | {cells} | {median[0]:.3f} | {median[1]:.3f} |", flush=True)
    print(f"\ncells: u = 0 / u random; {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
