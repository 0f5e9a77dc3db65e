"""The default model on examples/gym_inverted_pendulum.py's data, scored as that example scores its
network: `train_default` with `--budget` seconds per training seed, its 0.48 s corrected prediction
RMSE on the test episodes against DMDc's, and its LQR (the example's Q, R, |u| <= 3, 5 s on MuJoCo)
from 40 reset starts and 40 starts in the example's wide box; with the validation scores of the
tuned dictionary and the ensemble, and the seconds the dictionary's tuning took of the budget.
A second table scores every candidate (`TrainResult.candidate_models`) two ways against DMDc: as
the example does, the first 0.48 s of each test episode (from its reset), and over every 0.48 s
window of the test episodes (from every 5th state, as the validation score cuts its windows).

Run:  .venv/bin/python benches/bench_default_gym.py [--seeds 0 1 2] [--budget 60]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from gym_inverted_pendulum import ENV, LOOP_S, PREDICTION_S, START_BOX, Q, R, collect_data, prediction_rmse

import koopfast
import koopfast.gym
from koopfast.baselines import fit_dmdc
from koopfast.validation import validation_windows, window_rmse


def main() -> None:
    from koopfast.learn import TrainConfig, train_default

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds")
    ap.add_argument("--budget", type=float, default=60.0, help="the default's time budget (s)")
    args = ap.parse_args()
    plant = koopfast.gym.plant(ENV)
    data = collect_data(plant, 1000)
    split = data.split(seed=0)
    steps = int(round(PREDICTION_S / data.dt))
    dmdc_error = prediction_rmse(fit_dmdc(split.train), split.test, steps)
    starts = {
        "resets": koopfast.gym.reset_states(ENV, 40, seed=10_000),
        "wide box": np.random.default_rng(1).uniform(-START_BOX, START_BOX, (40, 4)),
    }
    n_steps = int(round(LOOP_S / data.dt))
    print(
        f"| seed | kept | {steps * data.dt:.2f} s error | / DMDc's | LQR settled: resets | wide box "
        "| validation scores: dictionary, ensemble | tuning (s) | wall (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    windows = validation_windows(split.test, len(split.test), steps, steps)
    dmdc_windows = window_rmse(fit_dmdc(split.train), *windows, scale=np.ones(4))
    candidates = []
    for seed in args.seeds:
        t = time.perf_counter()
        cfg = TrainConfig(progress=False, time_budget_s=args.budget, seed=seed)
        model, result = train_default(split.train, split.validation, cfg)
        wall = time.perf_counter() - t
        error = prediction_rmse(model, split.test, steps)
        lqr = koopfast.design_lqr(model, Q=Q, R=R, u_max=plant.u_max)
        settled = [
            int(np.isfinite(koopfast.closed_loop(model, lqr, x0, n_steps, system=plant, on_diverge="ignore").settling_time).sum())
            for x0 in starts.values()
        ]  # fmt: skip
        rows = {row["name"]: row for row in result.candidates}
        dictionary = rows["EDMDc (tuned Fourier features)"]
        print(
            f"| {seed} | {result.kept} | {error:.4f} | {error / dmdc_error:.3f} | {settled[0]}/40 | {settled[1]}/40 "
            f"| {dictionary['validation_score']:.4f}, {rows['RLDK ensemble']['validation_score']:.4f} "
            f"| {dictionary['seconds']:.1f} | {wall:.0f} |",
            flush=True,
        )
        for name, candidate in result.candidate_models.items():
            from_starts = prediction_rmse(candidate, split.test, steps) / dmdc_error
            every = window_rmse(candidate, *windows, scale=np.ones(4)) / dmdc_windows
            score = rows[name]["validation_score"]
            candidates.append(f"| {seed} | {name} | {score:.4g} | {from_starts:.3f} | {every:.3f} |")
    print(
        "\n| seed | candidate | validation score | / DMDc's: 0.48 s from each episode's start | every 0.48 s window |"
    )
    print("|---|---|---|---|---|")
    print("\n".join(candidates))


if __name__ == "__main__":
    main()
