"""Training throughput against torch's thread setting, on a quiet machine and with one core busy.

Each measurement is a fresh process (OpenMP reads its wait policy when torch loads) that trains
`--epochs` epochs of a model on generated pendulum data and reports seconds per epoch, excluding
start-up. Settings run round-robin, `--repeats` times, and the table shows medians. "busy" runs
each measurement beside one CPU-bound process (`--load python`: a Python busy loop, what
`../shared/tools/under-load` starts; `--load numpy`: a single-threaded numpy matrix loop).

Settings: torch threads 1 and 2, each with OpenMP's default wait policy (idle threads spin before
sleeping) and with ``OMP_WAIT_POLICY=PASSIVE``; "koopfast default" is whatever `TrainConfig()`
chooses when nothing is set.

    .venv/bin/python benches/bench_training_threads.py --repeats 3
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

CHILD = r"""
import json, sys, time
settings = json.loads(sys.argv[1])
import koopfast
from koopfast.learn import ModelConfig, build_model
from koopfast.learn import TrainConfig, train
ds = koopfast.generate_dataset(n_trajectories=settings["n_trajectories"], seed=0)
split = ds.split()
config = ModelConfig.paper() if settings["model"] == "paper" else ModelConfig()
cfg = TrainConfig(max_epochs=settings["epochs"] + 1, time_budget_s=None, threads=settings["threads"], progress=False,
                  spectral_radius=None, validation_trajectories=100, refit_trajectories=200)
times = []
result = train(build_model(config), split.train, split.validation, cfg, on_epoch=lambda m, r: times.append(time.perf_counter()),
               final_refit=False)
print(json.dumps({"s_per_epoch": (times[-1] - times[0]) / (len(times) - 1), "threads": [h["threads"] for h in result.history[1:]]}))
"""

BUSY = {
    "python": [sys.executable, "-c", "while True: pass"],
    "numpy": [sys.executable, "-c", "import numpy as np\na = np.random.rand(300, 300)\nwhile True: a @ a"],
}

SETTINGS = {
    "1 thread": {"threads": 1, "env": {}},
    "1 thread, passive": {"threads": 1, "env": {"OMP_WAIT_POLICY": "PASSIVE"}},
    "2 threads": {"threads": 2, "env": {}},
    "2 threads, passive": {"threads": 2, "env": {"OMP_WAIT_POLICY": "PASSIVE"}},
    "koopfast default": {"threads": None, "env": {}},
}


def measure(model: str, setting: dict, busy: str | None, epochs: int, n_trajectories: int) -> float:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS")}
    env.update(setting["env"])
    env["OPENBLAS_NUM_THREADS"] = "1"
    load = subprocess.Popen(BUSY[busy], env={**env, "OMP_NUM_THREADS": "1"}) if busy else None
    try:
        if load:
            time.sleep(0.5)
        args = json.dumps(
            {"model": model, "threads": setting["threads"], "epochs": epochs, "n_trajectories": n_trajectories}
        )
        out = subprocess.run(
            [sys.executable, "-c", CHILD, args], env=env, check=True, capture_output=True, text=True
        ).stdout
        result = json.loads(out.strip().splitlines()[-1])
        return result["s_per_epoch"], result["threads"]
    finally:
        if load:
            load.kill()
            load.wait()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--n-trajectories", type=int, default=2000)
    parser.add_argument("--load", choices=sorted(BUSY), default="python")
    parser.add_argument("--models", nargs="+", choices=["default", "paper"], default=["default", "paper"])
    parser.add_argument("--settings", nargs="+", choices=sorted(SETTINGS), default=list(SETTINGS))
    args = parser.parse_args()
    cases = [(model, name, busy) for model in args.models for busy in (None, args.load) for name in args.settings]
    times: dict = {case: [] for case in cases}
    chosen: dict = {case: [] for case in cases}
    for r in range(args.repeats):
        for case in cases:
            model, name, busy = case
            seconds, threads = measure(model, SETTINGS[name], busy, args.epochs, args.n_trajectories)
            times[case].append(seconds)
            chosen[case] += threads
            print(
                f"repeat {r}: {model}, {name}, {'busy' if busy else 'quiet'}: {seconds:.2f} s/epoch, threads {threads}",
                file=sys.stderr,
                flush=True,
            )
    print(
        f"\nseconds per epoch, medians of {args.repeats} ({args.n_trajectories} trajectories, {args.epochs} epochs a run, load: {args.load})\n"
    )
    print("| model | setting | quiet | one core busy | busy vs best busy | threads used (quiet / busy) |")
    print("|---|---|---|---|---|---|")
    for model in args.models:
        med = {
            (name, busy): statistics.median(times[(model, name, busy)])
            for name in args.settings
            for busy in (None, args.load)
        }
        best_busy = min(med[(name, args.load)] for name in args.settings)
        for name in args.settings:
            q, b = med[(name, None)], med[(name, args.load)]
            used = " / ".join(
                ",".join(str(t) for t in sorted(set(chosen[(model, name, busy)]))) for busy in (None, args.load)
            )
            print(f"| {model} | {name} | {q:.2f} | {b:.2f} | {best_busy / b:.2f}x | {used} |")


if __name__ == "__main__":
    main()
