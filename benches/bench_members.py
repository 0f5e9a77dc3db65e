"""Rollout cost of a merged (several-member) RLDK in the Rust engine against one network's.

The default RLDK (two 2→64→64→16 tanh networks merged) is stored as one dense MLP whose later
layers are block-diagonal; the engine evaluates each member on its own. The same weights evaluated
as one dense network (``members=1``) show what that saves. Corrected rollouts of 10,000 × 1000
steps, round-robin medians, all on the machine's cores:

    .venv/bin/python benches/bench_members.py [--repeats 3] [--batch 10000]
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
from bench_rollout import DT, STEPS, random_model, round_robin
from scipy.linalg import block_diag


def merged(models: list) -> object:
    """One KoopmanModel whose ψ is the given single-network models' ψ side by side."""
    first, n = models[0], models[0].n_states
    layers = [(np.vstack([m.encoder[0][0] for m in models]), np.concatenate([m.encoder[0][1] for m in models]))]
    for j in range(1, len(first.encoder)):
        layers.append(
            (block_diag(*[m.encoder[j][0] for m in models]), np.concatenate([m.encoder[j][1] for m in models]))
        )
    k = sum(m.n_lifted - n for m in models)
    rng = np.random.default_rng(1)
    K = 0.95 * np.eye(n + k) + 0.01 * rng.normal(size=(n + k, n + k))
    K[:n, :n] = first.K[:n, :n]
    B = np.zeros((n + k, 1))
    B[1, 0] = DT
    return dataclasses.replace(first, K=K, B=B, encoder=layers, members=len(models))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch", type=int, default=10000)
    args = parser.parse_args()
    one = random_model([64, 64], 16, "tanh", seed=0)
    two = merged([one, random_model([64, 64], 16, "tanh", seed=1)])
    dense = dataclasses.replace(two, members=1)
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-2, 2, (args.batch, 2))
    u = rng.uniform(-1, 1, (args.batch, STEPS, 1))
    np.testing.assert_allclose(two.rollout(x0[:50], u[:50]), dense.rollout(x0[:50], u[:50]), rtol=0, atol=1e-9)
    impls = {
        "one network": lambda: one.rollout(x0, u),
        "two members, block-wise": lambda: two.rollout(x0, u),
        "two members as one dense MLP": lambda: dense.rollout(x0, u),
    }
    med = round_robin(impls, args.repeats)
    print(f"\ncorrected rollout, {args.batch} x {STEPS} steps, medians of {args.repeats}\n")
    print("| model | median | vs one network |")
    print("|---|---|---|")
    for name, t in med.items():
        print(f"| {name} | {t:.2f} s | {t / med['one network']:.2f}x |")


if __name__ == "__main__":
    main()
