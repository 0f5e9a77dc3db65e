"""Does the architecture search pick well? `train_architectures` against the fixed default, on the
paper's protocol.

For each dataset seed (8000 noisy pendulum trajectories, the train split), `train_architectures`
with the "auto" candidates (`koopfast.learn.ARCHITECTURES`) shares ``--budget`` seconds between
them and keeps the one with the best validation score; the default model (`koopfast train`'s:
the two-network ensemble) is trained alone on the same budget. Every trained model is scored on
the reproduction's held-out test (1000 noise-free starts, seed 2024, bounded starts, corrected
rollouts): 2 s and 10 s RMSE with u = 0. The table shows, per seed, each candidate's validation
score, epochs and test errors, which one the search kept, and the default's.

``--candidates NAME ...`` searches over those candidates only (one name: that network alone on
the whole budget), ``--n-trajectories`` sets the dataset's size and ``--no-default`` leaves the
default out.

The budgets are wall-clock seconds, as a user's are, so the epochs depend on the machine: run it
on an otherwise idle one. Rows are appended to ``--out`` as JSON lines; a rerun skips the runs
already there (same seed and options).

Run:  .venv/bin/python benches/bench_architectures.py [--seeds 0 1 2] [--budget 60]
          [--candidates NAME ...] [--n-trajectories 8000] [--no-default]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from bench_rows import append_row, load_rows


def run(seed: int, budget: float, n_trajectories: int, candidate_names, with_default: bool) -> dict:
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
    split = generate_dataset(system, n_trajectories=n_trajectories, seed=seed).split(seed=seed)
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
        candidate_names,
        on_candidate=lambda name, net, _: candidates.update({name: test_errors(net)}),
    )
    for row in result.architectures:
        candidates[row["name"]].update(validation_score=row["validation_score"], epochs=row["epochs"])
    row = {
        "seed": seed,
        "budget_s": budget,
        "n_trajectories": n_trajectories,
        "tried": candidate_names,
        "chosen": result.architecture,
        "search_s": result.wall_time_s,
        "candidates": candidates,
    }
    if with_default:
        default, default_result = train_model(
            ModelConfig(), split.train, split.validation, cfg, members=DEFAULT_MEMBERS
        )
        row["default"] = {**test_errors(default), "epochs": len(default_result.history)}
    return row


def key(row: dict) -> tuple:
    """What a row was run with (rows from before the options read as their defaults)."""
    return (
        row["seed"], row["budget_s"], row.get("n_trajectories", 8000), json.dumps(row.get("tried", "auto")), "default" in row
    )  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--budget", type=float, default=60.0, help="seconds for the search and for the default")
    parser.add_argument(
        "--n-trajectories", type=int, default=8000, help="the dataset's trajectories (before the split)"
    )
    parser.add_argument(
        "--candidates", nargs="+", default=["auto"], help="names of koopfast.learn.ARCHITECTURES, or auto (all)"
    )
    parser.add_argument("--no-default", action="store_true", help="do not train the default alone")
    parser.add_argument("--out", type=Path, default=Path("runs/bench_architectures.jsonl"))
    args = parser.parse_args()
    tried = "auto" if args.candidates == ["auto"] else args.candidates
    done = {key(r): r for r in load_rows(args.out)}
    wanted = {s: (s, args.budget, args.n_trajectories, json.dumps(tried), not args.no_default) for s in args.seeds}
    for seed, k in wanted.items():
        if k not in done:
            row = run(seed, args.budget, args.n_trajectories, tried, not args.no_default)
            append_row(args.out, row)
            done[k] = row
            print(f"seed {seed} done: kept {row['chosen']}", flush=True)
    rows = [done[wanted[s]] for s in args.seeds]
    print(
        f"\n{args.n_trajectories} trajectories; {args.budget:g} s per search and for the default; "
        "test: 1000 starts, corrected RMSE, u = 0"
    )
    print("| seed | model | validation score | epochs | test 2 s | test 10 s |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        for name, c in r["candidates"].items():
            mark = " (kept)" if name == r["chosen"] else ""
            print(
                f"| {r['seed']} | {name}{mark} | {c['validation_score']:.4g} | {c['epochs']} | "
                f"{c['test_2s']:.4f} | {c['test_10s']:.3f} |"
            )
        if "default" in r:
            d = r["default"]
            print(
                f"| {r['seed']} | default alone, whole budget | | {d['epochs']} | {d['test_2s']:.4f} | "
                f"{d['test_10s']:.3f} |"
            )
    for metric in ("test_2s", "test_10s"):
        kept = np.median([r["candidates"][r["chosen"]][metric] for r in rows])
        best = np.median([min(c[metric] for c in r["candidates"].values()) for r in rows])
        line = f"median {metric}: kept {kept:.4g}, best candidate {best:.4g}"
        if not args.no_default:
            line += f", default {np.median([r['default'][metric] for r in rows]):.4g}"
        print(line)


if __name__ == "__main__":
    main()
