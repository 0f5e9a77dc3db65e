"""MuJoCo's InvertedPendulum-v5 as a koopfast plant: collect episodes → train RLDK → LQR → the
closed loop on the MuJoCo simulator, against an LQR on the simulator's exact linearisation and on DMDc.

The plant: a cart on a rail (slider) carrying a hinged pole, 4 states [slider, hinge, their rates],
one input (the cart's force, |u| <= 3), dt = 0.04 s; an episode ends when the pole leans more than
0.2 rad. The data, the usual way to excite an unstable plant: episodes from the environment's own
resets under inputs uniform on the action box (the pole falls within a few steps), then episodes
of up to 4 s under a stabilising feedback plus noise (an LQR on DMDc fitted to the first batch).
The model and the controllers use the defaults: `TrainConfig()`, the default ensemble of two
networks, and `design_lqr`'s default design and method.

    .venv/bin/python examples/gym_inverted_pendulum.py            # 2 × 1000 episodes, 60 s of training
    .venv/bin/python examples/gym_inverted_pendulum.py --quick    # a smoke run (the test suite runs this)
    .venv/bin/python examples/gym_inverted_pendulum.py --rollout-fit 0    # without the rollout fit
"""

from __future__ import annotations

import argparse

import numpy as np

import koopfast
import koopfast.gym
from koopfast.baselines import fit_dmdc, tune_edmdc_features

ENV = "InvertedPendulum-v5"
Q, R = [1.0, 10.0, 0.1, 0.1], 1.0
PREDICTION_S, LOOP_S = 0.5, 5.0
# Starts wider than the environment's resets (±0.01 on every state, already within the settling
# band) but inside what the data visits: slider, hinge (rad), their rates.
START_BOX = np.array([0.3, 0.1, 0.3, 0.3])


def prediction_rmse(model, test, steps: int) -> float:
    """RMSE of corrected rollouts over the first `steps` steps of the test episodes that have them."""
    errors = []
    for i in range(len(test)):
        x, u = test.trajectory(i)
        if len(u) >= steps:
            errors.append(model.rollout(x[None, 0], u[None, :steps], correct=True)[0, 1:] - x[1 : steps + 1])
    return float(np.sqrt(np.mean(np.square(errors))))


def collect_data(plant, n: int) -> koopfast.Dataset:
    """`n` episodes under random inputs and `n` of up to 100 steps under an LQR on DMDc of the
    first ones plus noise, as one dataset."""
    falling = koopfast.gym.collect(ENV, n, seed=0)
    feedback = koopfast.design_lqr(fit_dmdc(falling), Q=Q, R=R, u_max=plant.u_max)
    held = koopfast.gym.collect(ENV, n, policy=feedback, noise=0.5, max_steps=100, seed=n)
    episodes = [d.trajectory(i) for d in (falling, held) for i in range(len(d))]
    print(
        f"{2 * n} episodes: {n} under random inputs (median {int(np.median(falling.lengths))} steps), "
        f"{n} under feedback and noise (median {int(np.median(held.lengths))} steps)"
    )
    return koopfast.Dataset.from_trajectories(
        [x for x, _ in episodes], [u for _, u in episodes], plant.env_dt,
        state_names=plant.state_names, input_names=plant.input_names, system=plant,
    )  # fmt: skip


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
    data = collect_data(plant, 150 if args.quick else 1000)
    split = data.split(seed=0)
    quick = {"max_epochs": 3, "time_budget_s": None, "rollout_fit_windows": 500} if args.quick else {}
    cfg = TrainConfig(progress=False, rollout_fit_iterations=args.rollout_fit, **quick)
    net, result = train_model(ModelConfig(n_states=4, n_inputs=1), split.train, split.validation, cfg, members=2)
    print(f"RLDK: {len(result.history)} epochs, horizon {result.horizon} steps, {result.stop_reason}")
    if result.rollout_fit:
        print(f"rollout fit: {result.rollout_fit}")
    model = to_koopman_model(net, data.dt, data=split.train)
    dmdc = fit_dmdc(split.train)

    # The reference: the simulator's own linearisation at upright (finite differences of its step).
    # The pole's geometry tilts it by a milliradian, so upright drifts slightly.
    exact = koopfast.plant_linearisation(plant, data.dt)
    rff, _ = tune_edmdc_features(split.train, split.validation)
    steps = int(round(PREDICTION_S / data.dt))
    fresh = koopfast.gym.collect(ENV, 300 if args.quick else 3000, seed=50_000)  # random inputs, unseen starts
    print(f"{steps * data.dt:.2f} s corrected prediction RMSE over the episodes of >= {steps} steps:")
    print("| model | test episodes | / DMDc's | fresh random-input episodes | / DMDc's |")
    print("|---|---|---|---|---|")
    errors = {
        name: (prediction_rmse(m, split.test, steps), prediction_rmse(m, fresh, steps))
        for name, m in (("DMDc", dmdc), ("exact linearisation", exact), ("EDMDc, Fourier features (tuned)", rff),
                        ("RLDK", model))
    }  # fmt: skip
    for name, (test_err, fresh_err) in errors.items():
        base = errors["DMDc"]
        print(f"| {name} | {test_err:.4f} | {test_err / base[0]:.2f} | {fresh_err:.4f} | {fresh_err / base[1]:.2f} |")

    resets = koopfast.gym.reset_states(ENV, 10 if args.quick else 40, seed=10_000)  # starts unseen in the data
    wide = np.random.default_rng(1).uniform(-START_BOX, START_BOX, (10 if args.quick else 40, 4))
    n_steps = int(round(LOOP_S / data.dt))
    for label, starts in (("the reset box", resets), (f"the box ±{START_BOX.tolist()}", wide)):
        print(f"LQR, Q = {Q}, R = {R}, |u| <= 3, {LOOP_S:g} s on MuJoCo from {len(starts)} starts in {label}:")
        print("| model | method | settled | median settling time | median cost / exact's |")
        print("|---|---|---|---|---|")
        reference = None
        for name, linear in (("exact linearisation", exact), ("RLDK", model), ("DMDc", dmdc)):
            lqr = koopfast.design_lqr(linear, Q=Q, R=R, u_max=plant.u_max)
            run = koopfast.closed_loop(linear, lqr, starts, n_steps, system=plant, on_diverge="ignore")
            reference = run.cost if reference is None else reference
            settled = np.isfinite(run.settling_time)
            median_t = np.median(np.where(settled, run.settling_time, np.inf))
            print(
                f"| {name} | {lqr.method} | {settled.sum()}/{len(starts)} | {median_t:.2f} s | "
                f"{np.median(run.cost / reference):.3f} |"
            )


if __name__ == "__main__":
    main()
