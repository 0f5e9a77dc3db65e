"""The rollout fit of RLDK's state rows (`TrainConfig.rollout_fit_iterations`) on the paper's noisy
pendulum: the default ensemble trained on the reproduction's dataset (8000 trajectories, seed 0)
with the paper's 30 s budget, without the fit, with it asked for, and with the default ("auto": its
probe decides), scored on 300 fresh noise-free test starts
(seed 2024; corrected rollouts, bounded starts) at 2 s and 10 s, with u = 0 and random u. Prints
each run's rollout-fit record (validation score before and after, whether it was kept) and a
markdown table. `--noise-var 0`: the same pendulum without process noise (the noise sweep's first
point). The same fit on a simulator's data: benches/bench_gym_levers.py, "rollout fit".

Run:  .venv/bin/python benches/bench_rollout_fit.py [--iterations 30] [--budget 30] [--noise-var 0]
"""

from __future__ import annotations

import argparse

import koopfast
from koopfast.evaluate import evaluate, fresh_trajectories
from koopfast.study.stages import RANDOM_U


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--budget", type=float, default=30.0)
    parser.add_argument(
        "--noise-var", type=float, default=1e-3, help="process noise variance of the data (the paper's)"
    )
    args = parser.parse_args()
    from koopfast.learn import ModelConfig, TrainConfig, to_koopman_model, train_model

    system = koopfast.Pendulum()
    split = koopfast.generate_dataset(system, n_trajectories=8000, seed=0, process_noise_var=args.noise_var).split(
        seed=0
    )
    test = fresh_trajectories(system, n_starts=300, n_steps=1000, seed=2024, dt=split.train.dt)
    rows = []
    for iterations in (0, args.iterations, "auto"):
        cfg = TrainConfig(progress=False, time_budget_s=args.budget, rollout_fit_iterations=iterations)
        net, result = train_model(ModelConfig(n_states=2, n_inputs=1), split.train, split.validation, cfg, members=2)
        print(f"rollout_fit_iterations={iterations}: {result.wall_time_s:.1f} s, {result.rollout_fit}", flush=True)
        model = to_koopman_model(net, split.train.dt, data=split.train)
        ev = evaluate(model, system, test, rollouts=[("u=0", "corrected"), (RANDOM_U, "corrected")], one_step=False)
        err = {(inp, f"{h:g}s"): ev.rmse(inp, horizon_s=h) for inp in ("u=0", RANDOM_U) for h in (2.0, 10.0)}
        epochs = sum(1 for h in result.history if h.get("member") != "merged")
        rows.append((iterations, epochs, result.rollout_fit.get("kept", "-"), err))
    print("| rollout fit iterations | epochs (both members) | kept | 2 s, u = 0 | 10 s, u = 0 | 10 s, random u |")
    print("|---|---|---|---|---|---|")
    for iterations, epochs, kept, err in rows:
        print(
            f"| {iterations} | {epochs} | {kept} | {err[('u=0', '2s')]:.4f} | {err[('u=0', '10s')]:.4f} | {err[(RANDOM_U, '10s')]:.4f} |"
        )


if __name__ == "__main__":
    main()
