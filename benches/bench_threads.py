"""Does the Rust core release the GIL? Two Python threads each run a rollout (and a simulation)
with the core limited to one thread; if the GIL is released they overlap and finish in about half
the serial time on two cores. Round-robin medians. Run:

    .venv/bin/python benches/bench_threads.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np

import koopfast

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from reference import random_model  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    model = random_model("rldk", "tanh", hidden=(64, 64), n_observables=30)
    rng = np.random.default_rng(0)
    x0, u = rng.uniform(-2, 2, (256, 2)), rng.uniform(-1, 1, (256, 1000, 1))
    tasks = {
        "rollout (256 x 1000, 64-wide)": lambda: model.rollout(x0, u, threads=1),
        "simulate (256 x 1000, pendulum, noise)": lambda: koopfast.simulate(
            koopfast.Pendulum(), x0, u, 0.01, process_noise_var=1e-3, threads=1
        ),
    }
    print("| task | 2 calls in series | 2 calls from 2 Python threads | speed-up |")
    print("|---|---|---|---|")
    for name, fn in tasks.items():
        serial, parallel = [], []
        fn()
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fn()
            fn()
            serial.append(time.perf_counter() - t0)
            threads = [threading.Thread(target=fn) for _ in range(2)]
            t0 = time.perf_counter()
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            parallel.append(time.perf_counter() - t0)
        s, p = statistics.median(serial), statistics.median(parallel)
        print(f"| {name} | {s * 1e3:.1f} ms | {p * 1e3:.1f} ms | {s / p:.2f}x |")


if __name__ == "__main__":
    main()
