"""Does the architecture search pick well? `train_architectures` against the fixed default, on the
paper's protocol.

For each dataset seed (8000 noisy pendulum trajectories, the train split), `train_architectures`
with the "auto" candidates (`koopfast.learn.ARCHITECTURES`) shares ``--budget`` seconds between
them and keeps the one with the best validation score; the default model (`koopfast train`'s:
the two-network ensemble) is trained alone on the same budget. Every trained model is scored on
the reproduction's held-out test (1000 noise-free starts, seed 2024, bounded starts, corrected
rollouts): 2 s and 10 s RMSE with u = 0. The table shows, per seed, each candidate's validation
score, epochs and test errors, which one the search kept, and the default's.

The budgets are wall-clock seconds, as a user's are, so the epochs depend on the machine: run it
on an otherwise idle one. Rows are appended to ``--out`` as JSON lines; a rerun skips the seeds
already there.

Run:  .venv/bin/python benches/bench_architectures.py [--seeds 0 1 2] [--budget 60]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def run(seed: int, budget: float) -> dict:
    from koopfast import Pendulum, generate_dataset
    from koopfast.evaluate import evaluate, fresh_trajectories
    from koopfast.learn import (
        DEFAULT_MEMBERS,
        ModelConfig,
        TrainConfig,
        to_koopman_model,
        train_architectures,
        train_model,
    )
    from koopfast.study.stages import accuracy_summary

    system = Pendulum()
    split = generate_dataset(system, n_trajectories=8000, seed=seed).split(seed=seed)
    test = fresh_trajectories(system, n_starts=1000, dt=split.train.dt, seed=2024)
    cfg = TrainConfig(time_budget_s=budget, progress=False)

    def test_errors(net) -> dict:
        summary = accuracy_summary(evaluate(to_koopman_model(net, split.train.dt), system, test))
        return {"test_2s": summary["corrected_2s_u0"], "test_10s": summary["corrected_10s_u0"]}

    candidates: dict[str, dict] = {}
    _, result = train_architectures(
        ModelConfig(),
        split.train,
        split.validation,
        cfg,
        on_candidate=lambda name, net, _: candidates.update({name: test_errors(net)}),
    )
    for row in result.architectures:
        candidates[row["name"]].update(validation_score=row["validation_score"], epochs=row["epochs"])
    default, default_result = train_model(ModelConfig(), split.train, split.validation, cfg, members=DEFAULT_MEMBERS)
    return {
        "seed": seed,
        "budget_s": budget,
        "chosen": result.architecture,
        "search_s": result.wall_time_s,
        "candidates": candidates,
        "default": {**test_errors(default), "epochs": len(default_result.history)},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--budget", type=float, default=60.0, help="seconds for the search and for the default")
    parser.add_argument("--out", type=Path, default=Path("runs/bench_architectures.jsonl"))
    args = parser.parse_args()
    done = {}
    if args.out.exists():
        done = {(r["seed"], r["budget_s"]): r for r in map(json.loads, args.out.read_text().splitlines())}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for seed in args.seeds:
        if (seed, args.budget) not in done:
            row = run(seed, args.budget)
            with args.out.open("a") as f:
                f.write(json.dumps(row) + "\n")
            done[(seed, args.budget)] = row
            print(f"seed {seed} done: kept {row['chosen']}", flush=True)
    rows = [done[(s, args.budget)] for s in args.seeds]
    print(f"\n{args.budget:g} s per search and for the default; test: 1000 starts, corrected RMSE, u = 0")
    print("| seed | model | validation score | epochs | test 2 s | test 10 s |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        for name, c in r["candidates"].items():
            mark = " (kept)" if name == r["chosen"] else ""
            print(
                f"| {r['seed']} | {name}{mark} | {c['validation_score']:.4g} | {c['epochs']} | "
                f"{c['test_2s']:.4f} | {c['test_10s']:.3f} |"
            )
        d = r["default"]
        print(
            f"| {r['seed']} | default alone, whole budget | | {d['epochs']} | {d['test_2s']:.4f} | {d['test_10s']:.3f} |"
        )
    for key in ("test_2s", "test_10s"):
        kept = np.median([r["candidates"][r["chosen"]][key] for r in rows])
        default = np.median([r["default"][key] for r in rows])
        best = np.median([min(c[key] for c in r["candidates"].values()) for r in rows])
        print(f"median {key}: kept {kept:.4g}, default {default:.4g}, best candidate {best:.4g}")


if __name__ == "__main__":
    main()
