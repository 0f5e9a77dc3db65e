"""What a model of koopfast's form reaches on MuJoCo's InvertedPendulum-v5, against issue 25's
0.48 s prediction target, measured rather than argued (as docs/studies/results.md's noise floor is).

A corrected rollout of any Koopman model with inputs, x̂⁺ = P (K Φ(x̂) + B u), iterates a one-step
map g(x) + B̄ u: nonlinear in the state, but with an input matrix B̄ = P B that does not depend on
it. RLDK, EDMDc and DMDc are all of this form. Here g is fitted directly by least squares on rich
polynomial dictionaries of the (normalised) state, on the example's training episodes, which are
noise-free, so nothing but the form limits the fit:
- "linear in u": x⁺ = W [p_d(x); u], the form of every koopfast model (d = 1 is DMDc with an offset);
- "bilinear in u": x⁺ = W [p_d(x); u p_(d−1)(x)], an input matrix that depends on the state;
- "polynomial in x and u": x⁺ = W p_d(x, u), any smooth one-step map.

The least squares fits one step. RLDK is trained on multi-step rollouts instead, so the
linear-in-u maps of `--rollout-degrees` are also refitted (L-BFGS from the least squares, torch
float64) on the mean squared error of 12-step rollouts from every training state that has them.

p_d is every monomial of degree ≤ d. Each row gives the 12-step (0.48 s) corrected RMSE on the
example's test episodes and on 3000 fresh random-input episodes, with its ratio to DMDc's, as
`examples/gym_inverted_pendulum.py` scores its models.

Run:  .venv/bin/python benches/bench_gym_floor.py [--degrees 1 2 3 4 5] [--ridge 1e-10]
"""

from __future__ import annotations

import argparse
import functools
import itertools
import operator
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

import gym_inverted_pendulum as example  # noqa: E402

import koopfast  # noqa: E402
import koopfast.gym  # noqa: E402
from koopfast.baselines import fit_dmdc  # noqa: E402


def monomials(v, degree: int):
    """Every monomial of the columns of v (rows, k) of degree 0 to `degree`, (rows, C(k + d, d));
    v a numpy array or a torch tensor."""
    columns = [v[:, 0] * 0 + 1]
    for d in range(1, degree + 1):
        for combo in itertools.combinations_with_replacement(range(v.shape[1]), d):
            columns.append(functools.reduce(operator.mul, (v[:, i] for i in combo)))
    return _stack(v)(columns, 1)


def _stack(v):
    return torch_module().stack if not isinstance(v, np.ndarray) else np.stack


def _cat(v):
    return torch_module().cat if not isinstance(v, np.ndarray) else np.concatenate


def torch_module():
    import torch

    return torch


FORMS = {
    "linear in u": lambda x, u, d: _cat(x)([monomials(x, d), u], 1),
    "bilinear in u": lambda x, u, d: _cat(x)([monomials(x, d), u * monomials(x, d - 1)], 1),
    "polynomial in x and u": lambda x, u, d: monomials(_cat(x)([x, u], 1), d),
}


class OneStepMap:
    """x⁺ = W features(x̃, ũ) with x̃, ũ the normalised state and input, rolled out step by step."""

    def __init__(self, form: str, degree: int, train: koopfast.Dataset, u_scale, ridge: float):
        self.form, self.degree, self.u_scale = FORMS[form], degree, np.asarray(u_scale, float)
        x, u, x_next = pairs(train)
        self.mean, self.std = x.mean(axis=0), x.std(axis=0)
        f = self.features(x, u)
        scale = np.sqrt(np.mean(f**2, axis=0)) + 1e-300  # columns to unit size, for the ridge
        g = f / scale
        w = np.linalg.solve(g.T @ g / len(g) + ridge * np.eye(g.shape[1]), g.T @ x_next / len(g))
        self.weight = w / scale[:, None]

    def features(self, x, u):
        if isinstance(x, np.ndarray):
            return self.form((x - self.mean) / self.std, u / self.u_scale, self.degree)
        torch = torch_module()
        mean, std, u_scale = (torch.from_numpy(a) for a in (self.mean, self.std, self.u_scale))
        return self.form((x - mean) / std, u / u_scale, self.degree)

    def fit_on_rollouts(self, train: koopfast.Dataset, steps: int, iterations: int) -> None:
        """W refitted (from the least squares) on the mean squared error of `steps`-step rollouts
        from every state of `train` that starts that many steps, the way RLDK is trained."""
        torch = torch_module()
        windows = [
            (x[k : k + steps + 1], u[k : k + steps])
            for x, u in (train.trajectory(i) for i in range(len(train)))
            for k in range(len(u) - steps + 1)
        ]
        x = torch.from_numpy(np.stack([w[0] for w in windows]))
        u = torch.from_numpy(np.stack([w[1] for w in windows]))
        weight = torch.from_numpy(self.weight.copy()).requires_grad_(True)
        std = torch.from_numpy(self.std)
        optimiser = torch.optim.LBFGS([weight], max_iter=iterations, line_search_fn="strong_wolfe")

        def loss():
            optimiser.zero_grad()
            xk, total = x[:, 0], 0.0
            for k in range(steps):
                xk = self.features(xk, u[:, k]) @ weight
                total = total + (((xk - x[:, k + 1]) / std) ** 2).mean()
            total.backward()
            return total

        optimiser.step(loss)
        self.weight = weight.detach().numpy()

    def rollout(self, x0: np.ndarray, u: np.ndarray, correct: bool = True) -> np.ndarray:
        xs = [x0]
        for k in range(u.shape[1]):
            xs.append(self.features(xs[-1], u[:, k]) @ self.weight)
        return np.stack(xs, axis=1)


def pairs(data: koopfast.Dataset) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    s, k = data.pair_indices()
    return data.x_flat[s], data.u_flat[k], data.x_flat[s + 1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--degrees", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    parser.add_argument("--ridge", type=float, default=1e-10, help="on the unit-size columns")
    parser.add_argument(
        "--rollout-degrees", type=int, nargs="*", default=[1], help="linear-in-u maps refitted on rollouts"
    )
    parser.add_argument("--iterations", type=int, default=100, help="L-BFGS iterations of that refit")
    args = parser.parse_args()
    plant = koopfast.gym.plant(example.ENV)
    split = example.collect_data(plant, 1000).split(seed=0)
    fresh = koopfast.gym.collect(example.ENV, 3000, seed=50_000)
    steps = int(round(example.PREDICTION_S / plant.env_dt))
    score = lambda m: (example.prediction_rmse(m, split.test, steps), example.prediction_rmse(m, fresh, steps))  # noqa: E731
    dmdc = score(fit_dmdc(split.train))
    print(f"{len(pairs(split.train)[0])} training pairs; 12-step corrected RMSE, ridge {args.ridge:g}")
    print("| model | degree | terms | test episodes | / DMDc's | fresh random-input episodes | / DMDc's |")
    print("|---|---|---|---|---|---|---|")
    print(f"| DMDc | 1 | 5 | {dmdc[0]:.4f} | 1.00 | {dmdc[1]:.4f} | 1.00 |")
    row = lambda name, degree, model: print(  # noqa: E731
        f"| {name} | {degree} | {model.weight.shape[0]} | "
        + " | ".join(f"{e:.4f} | {e / d:.2f}" for e, d in zip(score(model), dmdc))
        + " |"
    )
    for form, degree in itertools.product(FORMS, args.degrees):
        row(form, degree, OneStepMap(form, degree, split.train, plant.u_max, args.ridge))
    for degree in args.rollout_degrees:
        model = OneStepMap("linear in u", degree, split.train, plant.u_max, args.ridge)
        model.fit_on_rollouts(split.train, steps, args.iterations)
        row(f"linear in u, fitted on {steps}-step rollouts", degree, model)


if __name__ == "__main__":
    main()
