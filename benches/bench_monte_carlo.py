"""Monte-Carlo closed-loop throughput: `monte_carlo` on local Ray against one process and one Rust
thread, side by side in one run.

The loop: the tuned design (linearised, Q = diag(40, 4), |u| <= 5) of a random-Fourier-feature
EDMDc (100 features) of the pendulum, on the true pendulum with process noise 1e-4, 10 s per run,
starts uniform in [-2, 2]². Both runners get the same starts and noise seeds (so the same result,
checked); throughput is trajectory-seconds per wall-clock second, per core for Ray (its CPU count).
Ray's start-up is timed apart and not counted. Prints a markdown table of the medians over
`--repeats` alternating runs.

Run:  .venv/bin/python benches/bench_monte_carlo.py [--trajectory-seconds 1e6] [--cpus 2] [--repeats 1]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import koopfast
from koopfast._ray import start_ray
from koopfast.baselines import fit_edmdc_features
from koopfast.montecarlo import monte_carlo


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trajectory-seconds", type=float, default=1e6, help="runs × 10 s per runner")
    parser.add_argument("--cpus", type=int, default=2, help="CPUs of the local Ray")
    parser.add_argument("--chunk-size", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    import ray

    system = koopfast.Pendulum()
    split = koopfast.generate_dataset(system, n_trajectories=2000, seed=0, threads=1).split(seed=0)
    model = fit_edmdc_features(split.train, "fourier", 100, 1.0, 1e-8, threads=1)
    controller = koopfast.design_lqr(model, Q=[40.0, 4.0], u_max=5.0, design="linearised")
    n_starts, n_steps = int(args.trajectory_seconds / 10.0), int(round(10.0 / model.dt))
    common = dict(n_starts=n_starts, process_noise_var=1e-4, seed=1, chunk_size=args.chunk_size)
    t = time.perf_counter()
    start_ray("bench", num_cpus=args.cpus)
    startup = time.perf_counter() - t
    rates: dict[str, list[float]] = {"one process, one Rust thread": [], f"local Ray, {args.cpus} CPUs": []}
    results = {}
    for _ in range(args.repeats):
        for name, kw in zip(rates, ({"runner": "local", "threads": 1}, {"runner": "ray"})):
            t = time.perf_counter()
            results[name] = monte_carlo(model, controller, system, n_steps, **common, **kw)
            rates[name].append(n_starts * 10.0 / (time.perf_counter() - t))
    single, on_ray = (results[name] for name in rates)
    assert np.array_equal(single.cost, on_ray.cost), "the runners disagree"
    ray.shutdown()
    one, ray_rate = (float(np.median(v)) for v in rates.values())
    print(f"{n_starts} runs of 10 s ({n_starts * 10:.3g} trajectory-seconds) per runner; Ray start-up {startup:.1f} s; "
          f"settled fraction {single.settled_fraction:.3f}\n")  # fmt: skip
    print("| runner | trajectory-seconds per second | per core | per core, ratio to one process |")
    print("|---|---|---|---|")
    print(f"| one process, one Rust thread | {one:.4g} | {one:.4g} | 1 |")
    per_core = ray_rate / args.cpus
    print(f"| local Ray, {args.cpus} CPUs | {ray_rate:.4g} | {per_core:.4g} | {per_core / one:.2f} |")


if __name__ == "__main__":
    main()
