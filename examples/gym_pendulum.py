"""Gymnasium's classic-control Pendulum-v1 held upright under its torque limit: collect episodes →
train RLDK → LQR at upright → the closed loop on the environment, against an LQR on the
environment's exact linearisation and on DMDc.

The plant: [θ, θ̇] with θ = 0 upright, θ̈ = 3g/(2l)·sin θ + 3/(ml²)·u (g = 10, m = l = 1), |u| <= 2,
|θ̇| clipped at 8, a semi-implicit Euler step of dt = 0.05 s. Upright is unstable (a mode at
3.9 rad/s), and with |u| <= 2 gravity wins beyond about 0.42 rad. The data: 2 s episodes (40
steps) from resets near upright (θ in ±0.5 rad, θ̇ in ±1 rad/s, through the environment's reset
options) under inputs uniform on ±2: the pendulum falls and swings. Longer episodes spin it
through many turns; θ is not wrapped, so the data would then spread over ±25 rad, with 6 % of it
near upright, and a 60 s training does not learn the periodic dynamics there. The task: 20
starts within ±0.3 rad and ±1 rad/s, each held upright (within 0.05 of it in both states, to the
end) within 3 s.

    .venv/bin/python examples/gym_pendulum.py            # 2000 episodes, 60 s of training
    .venv/bin/python examples/gym_pendulum.py --quick    # a smoke run (the test suite runs this)
    .venv/bin/python examples/gym_pendulum.py --rollout-fit 0    # without the rollout fit
"""

from __future__ import annotations

import argparse

import numpy as np

import koopfast
import koopfast.gym
from koopfast.baselines import fit_dmdc

ENV = "Pendulum-v1"
Q, R = [10.0, 1.0], 1.0
LOOP_S, HOLD_BY_S = 5.0, 3.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer episodes and three epochs")
    parser.add_argument(
        "--rollout-fit", type=lambda v: v if v == "auto" else int(v), default="auto", metavar="ITERATIONS",
        help="L-BFGS iterations of the refit of RLDK's state rows on multi-step rollouts, 0 for none "
        "(TrainConfig.rollout_fit_iterations; default: auto, a probe decides)",
    )  # fmt: skip
    args = parser.parse_args()
    from koopfast.learn import ModelConfig, TrainConfig, to_koopman_model, train_model

    plant = koopfast.gym.plant(ENV)
    near_upright = {"x_init": 0.5, "y_init": 1.0}
    data = koopfast.gym.collect(ENV, 200 if args.quick else 2000, max_steps=40, seed=0, reset_options=near_upright)
    print(data.summary().splitlines()[0])
    split = data.split(seed=0)
    quick = {"max_epochs": 3, "time_budget_s": None} if args.quick else {}
    cfg = TrainConfig(progress=False, rollout_fit_iterations=args.rollout_fit, **quick)
    net, result = train_model(ModelConfig(), split.train, split.validation, cfg, members=2)
    print(f"RLDK: {len(result.history)} epochs, horizon {result.horizon} steps, {result.stop_reason}")
    if result.rollout_fit:
        print(f"rollout fit: {result.rollout_fit}")
    model = to_koopman_model(net, data.dt, data=split.train)
    dmdc = fit_dmdc(split.train)

    exact = koopfast.plant_linearisation(plant, data.dt)  # finite differences of the environment's step
    starts = np.random.default_rng(1).uniform([-0.3, -1.0], [0.3, 1.0], (20, 2))
    n_steps = int(round(LOOP_S / data.dt))
    print(f"LQR at upright, Q = {Q}, R = {R}, |u| <= 2, {LOOP_S:g} s on {ENV} from 20 starts in ±0.3 rad, ±1 rad/s:")
    print(f"| model | method | held within {HOLD_BY_S:g} s | slowest | median cost / exact's |")
    print("|---|---|---|---|---|")
    reference = None
    for name, linear in (("exact linearisation", exact), ("RLDK", model), ("DMDc", dmdc)):
        lqr = koopfast.design_lqr(linear, Q=Q, R=R, u_max=plant.u_max)
        run = koopfast.closed_loop(linear, lqr, starts, n_steps, system=plant, on_diverge="ignore")
        reference = run.cost if reference is None else reference
        held = run.settling_time <= HOLD_BY_S
        slowest = np.max(np.where(np.isfinite(run.settling_time), run.settling_time, np.inf))
        print(
            f"| {name} | {lqr.method} | {held.sum()}/{len(starts)} | {slowest:.2f} s | "
            f"{np.median(run.cost / reference):.3f} |"
        )


if __name__ == "__main__":
    main()
