"""Time rollouts with per-step correction and LQR closed loops on the true pendulum: koopfast's Rust
engine against a torch loop and a numpy loop, side by side in one run (round-robin, medians).

Models have the shapes of the paper's network (2→6, eight SELU layers of width 6, 2 observables;
Φ ∈ R⁴) and of a larger one (2→64→64→30, tanh; Φ ∈ R³²), with fixed random weights: speed does not
depend on what the weights learned. Run:

    .venv/bin/python benches/bench_rollout.py [--repeats 5] [--big-batch 10000]
"""

from __future__ import annotations

import os

# Idle BLAS/OpenMP threads of numpy and torch spin for a while after each call and would steal the
# two cores from whichever implementation runs next; make them sleep instead.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

import koopfast  # noqa: E402
from koopfast.koopman_model import KoopmanModel  # noqa: E402
from koopfast.learn import from_koopman_model  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import reference  # noqa: E402  (the plain numpy implementations the tests compare against)

DT, STEPS = 0.01, 1000


def random_model(hidden, n_observables, activation, seed=0) -> KoopmanModel:
    rng = np.random.default_rng(seed)
    sizes = [2, *hidden, n_observables]
    layers = [(rng.normal(size=(b, a)) / np.sqrt(a), 0.1 * rng.normal(size=b)) for a, b in zip(sizes[:-1], sizes[1:])]
    p = 2 + n_observables
    K = 0.95 * np.eye(p) + 0.01 * rng.normal(size=(p, p))
    K[:2, :2] = [[1.0, DT], [-9.81 / 5 * DT, 1.0]]
    B = np.zeros((p, 1))
    B[1, 0] = DT
    return KoopmanModel("rldk", 2, 1, DT, K, B, np.zeros(2), np.zeros(2), np.ones(2), activation, layers, [])


def torch_rollout(net, x0, u):
    with torch.no_grad():
        return net.rollout(torch.from_numpy(x0), torch.from_numpy(u), correct=True).numpy()


def torch_closed_loop(net, gain, x0, n_steps):
    g_over_l = 9.81 / 5.0
    f = lambda x, u: torch.stack([x[:, 1], -g_over_l * torch.sin(x[:, 0]) + u[:, 0]], dim=1)  # noqa: E731
    G = torch.from_numpy(gain)
    with torch.no_grad():
        x = torch.from_numpy(x0)
        xs = [x]
        for _ in range(n_steps):
            u = -(net.lift(x) @ G.T)
            k1 = f(x, u)
            k2 = f(x + DT / 2 * k1, u)
            k3 = f(x + DT / 2 * k2, u)
            k4 = f(x + DT * k3, u)
            x = x + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            xs.append(x)
        return torch.stack(xs, 1).numpy()


def timed(fn, repeats):
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return ts


def round_robin(impls: dict, repeats: int) -> dict:
    times = {name: [] for name in impls}
    for fn in impls.values():
        fn()
    for _ in range(repeats):
        for name, fn in impls.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(ts) for name, ts in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--big-batch", type=int, default=10000)
    parser.add_argument("--models", default="paper,wide", help="comma-separated: paper, wide")
    args = parser.parse_args()
    threads = os.cpu_count() or 1
    rng = np.random.default_rng(1)
    system = koopfast.Pendulum()
    available = {
        "paper": ("paper-size (Φ ∈ R⁴, SELU)", lambda: random_model([6] * 8, 2, "selu")),
        "wide": ("64-wide (Φ ∈ R³², tanh)", lambda: random_model([64, 64], 30, "tanh")),
    }
    models = {available[k][0]: available[k][1]() for k in args.models.split(",")}
    print(
        f"Rollouts and closed loops, {STEPS} steps, float64; "
        f"{platform.processor() or platform.machine()}, {threads} cores"
    )
    print(
        f"numpy {np.__version__}, torch {torch.__version__}, koopfast "
        f"{koopfast.__version__}; medians of {args.repeats} round-robin repeats"
    )
    print()
    print("| model | task | batch | koopfast | torch loop | numpy loop | vs torch | vs numpy |")
    print("|---|---|---|---|---|---|---|---|")
    latency = {}
    for label, model in models.items():
        net = from_koopman_model(model)
        ctrl = koopfast.design_lqr(model)
        gain = ctrl.gain
        for batch in (1, args.big_batch):
            torch.set_num_threads(1 if batch == 1 else threads)
            x0 = rng.uniform(-1, 1, (batch, 2))
            u = rng.uniform(-1, 1, (batch, STEPS, 1))
            kf_threads = 1 if batch == 1 else None
            # Same numbers first: the three implementations agree.
            check = slice(0, min(batch, 64))
            ours = model.rollout(x0[check], u[check], threads=kf_threads)
            assert np.allclose(ours, torch_rollout(net, x0[check], u[check]), atol=1e-9)
            assert np.allclose(ours, reference.koopman_rollout(model, x0[check], u[check])[0], atol=1e-9)
            loop = koopfast.closed_loop(model, ctrl, x0[check], STEPS, system=system, threads=kf_threads).states
            assert np.allclose(loop, torch_closed_loop(net, gain, x0[check], STEPS), atol=1e-8)
            tasks = {
                "rollout, corrected": {
                    "koopfast": lambda: model.rollout(x0, u, threads=kf_threads),
                    "torch": lambda: torch_rollout(net, x0, u),
                    "numpy": lambda: reference.koopman_rollout(model, x0, u),
                },
                "LQR closed loop, true plant": {
                    "koopfast": lambda: koopfast.closed_loop(model, ctrl, x0, STEPS, system=system, threads=kf_threads),
                    "torch": lambda: torch_closed_loop(net, gain, x0, STEPS),
                    "numpy": lambda: reference.closed_loop(model, gain, x0, STEPS, f=reference.pendulum_f, dt=DT),
                },
            }
            for task, impls in tasks.items():
                med = round_robin(impls, args.repeats)
                fmt = lambda s: f"{s * 1e3:.1f} ms" if s < 10 else f"{s:.2f} s"  # noqa: E731
                print(
                    f"| {label} | {task} | {batch} | {fmt(med['koopfast'])} "
                    f"| {fmt(med['torch'])} | {fmt(med['numpy'])} "
                    f"| {med['torch'] / med['koopfast']:.1f}x | {med['numpy'] / med['koopfast']:.1f}x |"
                )
                if batch == 1:
                    latency[(label, task)] = med["koopfast"] / STEPS
    print()
    print(
        "Per-step latency of one trajectory (koopfast, 1 thread, including the call overhead spread over 1000 steps):"
    )
    print()
    print("| model | task | µs per step |")
    print("|---|---|---|")
    for (label, task), s in latency.items():
        print(f"| {label} | {task} | {s * 1e6:.2f} |")


if __name__ == "__main__":
    main()
