"""Do time budgets hold? `koopfast train --budget B` on the paper's dataset (8000 noisy pendulum
trajectories, the default two-member RLDK), on a quiet machine and beside one CPU-bound process
(a Python busy loop, as `../shared/tools/under-load` starts). Reports the training time the
command prints (training, merge and final refit) and the whole command's wall time (Python start-up
and loading the dataset included), each against the budget.

    .venv/bin/python benches/bench_budget.py [--budgets 20 60] [--repeats 1]
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import koopfast


def run(data: Path, out: Path, budget: float, busy: bool) -> tuple[float, float, str]:
    load = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
    try:
        t = time.perf_counter()
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "koopfast",
                "train",
                "--data",
                str(data),
                "--out",
                str(out),
                "--budget",
                str(budget),
            ],
            capture_output=True,
            text=True,
            check=True,
        )
        wall = time.perf_counter() - t
    finally:
        if load:
            load.kill()
            load.wait()
    line = proc.stdout.strip().splitlines()[-1]
    trained = float(re.search(r"for ([0-9.]+) s", line).group(1))
    return trained, wall, line


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--budgets", type=float, nargs="+", default=[20.0, 60.0])
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = koopfast.generate_dataset().save(Path(tmp) / "pendulum.npz")
        rows = []
        for _ in range(args.repeats):
            for budget in args.budgets:
                for busy in (False, True):
                    trained, wall, line = run(data, Path(tmp) / "model.npz", budget, busy)
                    print(line, file=sys.stderr, flush=True)
                    rows.append((budget, busy, trained, wall))
    print("\n| budget | machine | training (printed) | vs budget | whole command | vs budget |")
    print("|---|---|---|---|---|---|")
    for budget, busy, trained, wall in rows:
        print(
            f"| {budget:g} s | {'one core busy' if busy else 'quiet'} | "
            f"{trained:.1f} s | {100 * (trained / budget - 1):+.1f} % | "
            f"{wall:.1f} s | {100 * (wall / budget - 1):+.1f} % |"
        )


if __name__ == "__main__":
    main()
