"""Sweep scale-out: the wall-clock time of `benches/sweeps/eight_trials.toml` (8 trials of 15 s of
training, one CPU each) on a local Ray of `--cpus` CPUs, against the ideal 8 × 15 s / cpus; Ray's
start-up is timed apart. Prints a markdown table.

Run:  .venv/bin/python benches/bench_sweep.py [--cpus 2] [--out runs/bench-sweep]
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np

from koopfast._ray import start_ray
from koopfast.sweep import load_spec, sweep

SPEC = Path(__file__).parent / "sweeps" / "eight_trials.toml"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cpus", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("runs/bench-sweep"))
    args = parser.parse_args()
    spec = load_spec(SPEC)
    shutil.rmtree(args.out, ignore_errors=True)
    t = time.perf_counter()
    start_ray("bench", num_cpus=args.cpus)
    startup = time.perf_counter() - t
    t = time.perf_counter()
    rows = sweep(spec, args.out)
    wall = time.perf_counter() - t
    budget = spec["train"]["time_budget_s"]
    ideal = len(rows) * budget / args.cpus
    training = [r["training_s"] for r in rows if r["status"] == "ok"]
    print(f"{len(rows)} trials, {sum(r['status'] == 'ok' for r in rows)} ok; training per trial: median "
          f"{np.median(training):.1f} s [{min(training):.1f}, {max(training):.1f}]\n")  # fmt: skip
    print(
        "| Ray start-up | sweep wall time | ideal (trials × budget / CPUs) | target (1.25 × ideal) | ratio to ideal |"
    )
    print("|---|---|---|---|---|")
    print(f"| {startup:.1f} s | {wall:.1f} s | {ideal:.0f} s | {1.25 * ideal:.0f} s | {wall / ideal:.2f} |")


if __name__ == "__main__":
    main()
