"""Time the paper's full dataset (8000 x 200 pendulum RK4 steps, process noise of variance 1e-3,
full float64 trajectories stored) with koopfast, vectorised numpy and vectorised torch, in one run.

Implementations are interleaved round-robin and medians are reported, since these machines are
shared and noisy. Run:  .venv/bin/python benches/bench_simulate.py [--repeats 15]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np
import torch

import koopfast

G_OVER_L, DT, VAR = 9.81 / 5.0, 0.01, 1e-3


def numpy_simulate(x0, u, seed, var=VAR):
    rng = np.random.default_rng(seed)
    batch, n_steps, _ = u.shape
    x = np.empty((batch, n_steps + 1, 2))
    x[:, 0] = x0
    std = np.sqrt(var)

    def f(th, om, uk):
        return om, -G_OVER_L * np.sin(th) + uk

    for k in range(n_steps):
        th, om, uk = x[:, k, 0], x[:, k, 1], u[:, k, 0]
        a1, b1 = f(th, om, uk)
        a2, b2 = f(th + DT / 2 * a1, om + DT / 2 * b1, uk)
        a3, b3 = f(th + DT / 2 * a2, om + DT / 2 * b2, uk)
        a4, b4 = f(th + DT * a3, om + DT * b3, uk)
        x[:, k + 1, 0] = th + DT / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        x[:, k + 1, 1] = om + DT / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
        x[:, k + 1] += std * rng.standard_normal((batch, 2))
    return x


def torch_simulate(x0, u, seed, var=VAR):
    gen = torch.Generator().manual_seed(seed)
    x0, u = torch.from_numpy(x0), torch.from_numpy(u)
    batch, n_steps, _ = u.shape
    x = torch.empty((batch, n_steps + 1, 2), dtype=torch.float64)
    x[:, 0] = x0
    std = var**0.5

    def f(s, uk):
        return torch.stack([s[:, 1], -G_OVER_L * torch.sin(s[:, 0]) + uk], dim=1)

    for k in range(n_steps):
        s, uk = x[:, k], u[:, k, 0]
        k1 = f(s, uk)
        k2 = f(s + DT / 2 * k1, uk)
        k3 = f(s + DT / 2 * k2, uk)
        k4 = f(s + DT * k3, uk)
        x[:, k + 1] = (
            s + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4) + std * torch.randn((batch, 2), generator=gen, dtype=torch.float64)
        )
    return x.numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--batch", type=int, default=8000)
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    x0 = rng.uniform(-2, 2, (args.batch, 2))
    u = rng.uniform(-1, 1, (args.batch, args.steps, 1))
    system = koopfast.Pendulum()
    impls = {
        f"koopfast ({os.cpu_count()} threads)": lambda s: koopfast.simulate(
            system, x0, u, DT, process_noise_var=VAR, seed=s
        ),
        "koopfast (1 thread)": lambda s: koopfast.simulate(system, x0, u, DT, process_noise_var=VAR, seed=s, threads=1),
        "numpy, vectorised": lambda s: numpy_simulate(x0, u, s),
        f"torch, vectorised ({torch.get_num_threads()} threads)": lambda s: torch_simulate(x0, u, s),
    }
    # Same physics: noise-free results agree between implementations.
    clean = koopfast.simulate(system, x0[:64], u[:64], DT)
    assert np.allclose(numpy_simulate(x0[:64], u[:64], 0, var=0.0), clean, atol=1e-12)
    assert np.allclose(torch_simulate(x0[:64], u[:64], 0, var=0.0), clean, atol=1e-12)

    times = {name: [] for name in impls}
    for fn in impls.values():  # warm-up
        fn(0)
    for r in range(args.repeats):
        for name, fn in impls.items():
            t0 = time.perf_counter()
            out = fn(r)
            times[name].append(time.perf_counter() - t0)
            assert out.shape == (args.batch, args.steps + 1, 2)

    numpy_median = statistics.median(times["numpy, vectorised"])
    print(
        f"Pendulum dataset, {args.batch} x {args.steps} RK4 steps, process noise var {VAR}, float64, "
        f"{args.repeats} round-robin repeats; {platform.processor() or platform.machine()}, {os.cpu_count()} cores"
    )
    print(f"numpy {np.__version__}, torch {torch.__version__}, koopfast {koopfast.__version__}")
    print()
    print("| implementation | median | min | speed-up vs numpy |")
    print("|---|---|---|---|")
    for name, ts in times.items():
        med = statistics.median(ts)
        print(f"| {name} | {med * 1e3:.1f} ms | {min(ts) * 1e3:.1f} ms | {numpy_median / med:.1f}x |")


if __name__ == "__main__":
    main()
