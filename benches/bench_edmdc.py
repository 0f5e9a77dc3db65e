"""The polynomial EDMDc baseline (`fit_edmdc`, a numpy model) on the paper's data: its fit on the
1.28 million training pairs, a corrected rollout of 1000 test starts over 1000 steps, and the
reproduction's full `evaluate`, against the previous code kept here: each monomial as its own
`pow` over the states, the pairs' two states lifted apart in the fit, and every row of K advanced
in a corrected rollout. The two take turns, `--rounds` times; medians, and how far their
predictions differ.

Run:  .venv/bin/python benches/bench_edmdc.py [--degree 5] [--rounds 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import koopfast
from koopfast.baselines import EDMDcModel, fit_edmdc
from koopfast.evaluate import evaluate, fresh_trajectories


class Previous(EDMDcModel):
    """The lifting and rollout before the monomials shared their factors' powers."""

    def lift(self, x: np.ndarray) -> np.ndarray:
        e = x - self.x_eq
        xt = e / self.scale
        monomials = [np.prod(xt ** np.array(p), axis=-1) for p in self.powers]
        return np.concatenate([e, np.stack(monomials, axis=-1)], axis=-1)

    def rollout(self, x0, u, correct: bool = True, **_ignored) -> np.ndarray:
        x0, u = np.asarray(x0, float), np.asarray(u, float)
        xs = np.empty((len(x0), u.shape[1] + 1, self.n_states))
        xs[:, 0] = x0
        z = self.lift(x0)
        with np.errstate(over="ignore", invalid="ignore"):
            for k in range(u.shape[1]):
                z = z @ self.K.T + u[:, k] @ self.B.T
                xs[:, k + 1] = self.project(z)
                if correct:
                    z = self.lift(xs[:, k + 1])
        return xs


def fit_previous(data: koopfast.Dataset, degree: int) -> Previous:
    """`fit_edmdc` as it was: each pair's two states lifted apart."""
    scale = data.x_flat.std(axis=0)
    model = Previous(degree, np.zeros(data.n_states), np.where(scale > 0, scale, 1.0), data.dt)
    x, u, x_next = data.pairs()
    z, z_next = model.lift(x), model.lift(x_next)
    w = np.concatenate([z, u], axis=1)
    gram = w.T @ w / len(w)
    gram += 1e-8 * np.trace(gram) / len(gram) * np.eye(len(gram))
    theta = np.linalg.solve(gram, w.T @ z_next / len(w))
    p = z.shape[1]
    model.K, model.B = theta.T[:, :p].copy(), theta.T[:, p:].copy()
    return model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--degree", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    system = koopfast.Pendulum()
    train = koopfast.generate_dataset(seed=0).split(seed=0).train
    test = fresh_trajectories(system, n_starts=1000, n_steps=1000, seed=2024)
    fits = {"previous": lambda: fit_previous(train, args.degree), "now": lambda: fit_edmdc(train, degree=args.degree)}
    times: dict = {name: {"fit": [], "corrected rollout": [], "evaluate": []} for name in fits}
    predictions = {}
    for _ in range(args.rounds):
        for name, fit in fits.items():
            t = time.perf_counter()
            model = fit()
            times[name]["fit"].append(time.perf_counter() - t)
            t = time.perf_counter()
            predictions[name] = model.rollout(test["x0"], test["u"]["u=0"])
            times[name]["corrected rollout"].append(time.perf_counter() - t)
            t = time.perf_counter()
            evaluate(model, system, test)
            times[name]["evaluate"].append(time.perf_counter() - t)
    bounded = np.all(np.isfinite(predictions["previous"]), axis=(1, 2))
    gap = np.abs(predictions["now"][bounded] - predictions["previous"][bounded]).max()
    print(f"degree {args.degree}, {len(train)} training trajectories, medians of {args.rounds} rounds (s)")
    print("| part | previous | now | speed-up |")
    print("|---|---|---|---|")
    for part in times["now"]:
        before, after = (float(np.median(times[name][part])) for name in fits)
        print(f"| {part} | {before:.2f} | {after:.2f} | {before / after:.1f}× |")
    print(f"largest difference of the corrected predictions (finite ones): {gap:.1e}")


if __name__ == "__main__":
    main()
