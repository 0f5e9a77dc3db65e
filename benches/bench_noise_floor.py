"""The noise floor of the paper's dataset: how well least squares on the pendulum's *exact* model
structure (`pendulum_dictionary`: no approximation error) predicts 10 s ahead when fitted on noisy
data, over several noise realisations of the dataset. No learned model, fitted by least squares on
such data, can expect to beat this by much: with Gaussian process noise and exact states, least
squares is the maximum-likelihood fit of that structure. Prints a markdown table.

Run:  .venv/bin/python benches/bench_noise_floor.py [--seeds 0 1 … 9] [--trajectories 8000 32000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import koopfast
from koopfast.baselines import fit_dmdc, fit_edmdc, pendulum_dictionary
from koopfast.evaluate import evaluate, fresh_trajectories

FITS = {
    "exact dictionary": lambda train: fit_edmdc(train, dictionary=pendulum_dictionary),
    "DMDc": fit_dmdc,
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)), help="dataset seeds (koopfast's default dataset is seed 0)")
    parser.add_argument("--trajectories", type=int, nargs="+", default=[8000, 32000], help="dataset sizes (the paper's: 8000)")
    parser.add_argument("--noise", type=float, default=1e-3, help="process-noise variance (the paper's: 1e-3)")
    args = parser.parse_args()
    system = koopfast.Pendulum()
    test = fresh_trajectories(system, n_starts=100, n_steps=1000, seed=2024)
    print(f"10 s corrected-rollout RMSE on the training bench's 100 fresh starts (noise-free truth, bounded starts), "
          f"least squares on the train split (80 %) of each dataset; process-noise variance {args.noise:g}\n")
    print("| trajectories | fit | " + " | ".join(f"seed {s}" for s in args.seeds) + " | median u = 0 | median u random |")
    print("|---|---|" + "---|" * len(args.seeds) + "---|---|")
    t0 = time.perf_counter()
    for n in args.trajectories:
        rows = {name: [] for name in FITS}
        for seed in args.seeds:
            train = koopfast.generate_dataset(system, n_trajectories=n, process_noise_var=args.noise, seed=seed).split(seed=0).train
            for name, fit in FITS.items():
                inputs = evaluate(fit(train), system, test)["inputs"]
                rows[name].append([inputs[k]["corrected"]["bounded"]["10s"]["pooled"] for k in ("u=0", "u~U(-1,1)")])
        for name, values in rows.items():
            values = np.array(values)
            cells = " | ".join(f"{a:.3f} / {b:.3f}" for a, b in values)
            median = np.median(values, axis=0)
            print(f"| {n} | {name} | {cells} | {median[0]:.3f} | {median[1]:.3f} |", flush=True)
    print(f"\ncells: u = 0 / u random; {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
