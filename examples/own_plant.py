"""Your own plant, your own data: a planar quadrotor learned from ragged measured trajectories.

The plant (6 states, 2 inputs, deviations from hover; unit mass and inertia):

    ẍ = −(g + u_thrust)·sin θ,   z̈ = (g + u_thrust)·cos θ − g,   θ̈ = u_torque

Here the "measurements" are simulated: 1000 trajectories of 100–200 steps (dt = 0.01) from random
starts under random piecewise-constant inputs, with a little measurement noise, kept as a list of
arrays of different lengths. Then, through the public API only: a dataset → RLDK training → save and
load → 1 s prediction against DMDc on held-out trajectories → LQR → the closed loop on the plant
defined in Python, from six starts.

    .venv/bin/python examples/own_plant.py            # 60 s of training
    .venv/bin/python examples/own_plant.py --quick    # a smoke run (the test suite runs this)
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

import koopfast
from koopfast.baselines import fit_dmdc

G, DT = 9.81, 0.01
STATES = ["x", "z", "theta", "x_dot", "z_dot", "theta_dot"]


def quadrotor(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """ẋ for states x (batch, 6) and inputs u (batch, 2) = [thrust, torque] around hover."""
    theta, thrust = x[:, 2], G + u[:, 0]
    return np.stack([x[:, 3], x[:, 4], x[:, 5], -thrust * np.sin(theta), thrust * np.cos(theta) - G, u[:, 1]], axis=1)


def measured_trajectories(plant, n: int, rng) -> tuple[list, list]:
    """Ragged trajectories as a user would have them: lists of (T_i + 1, 6) and (T_i, 2) arrays."""
    lengths = rng.integers(100, 201, n)
    x0 = rng.uniform([-1, -1, -0.4, -0.5, -0.5, -0.5], [1, 1, 0.4, 0.5, 0.5, 0.5], (n, 6))
    hold = 10  # inputs change every 0.1 s
    levels = rng.uniform([-2.0, -1.0], [2.0, 1.0], (n, 20, 2))
    u = np.repeat(levels, hold, axis=1)
    x = koopfast.simulate(plant, x0, u, DT, measurement_noise_var=1e-6, seed=1)
    return [x[i, : lengths[i] + 1] for i in range(n)], [u[i, : lengths[i]] for i in range(n)]


def prediction_rmse(model, test, steps: int) -> float:
    """RMSE of corrected rollouts over the first `steps` steps of every test trajectory."""
    errors = []
    for i in range(len(test)):
        x, u = test.trajectory(i)
        pred = model.rollout(x[None, 0], u[None, :steps], correct=True)[0]
        errors.append(pred[1:] - x[1 : steps + 1])
    return float(np.sqrt(np.mean(np.square(errors))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small data and three epochs")
    parser.add_argument("--save", help="also keep the trained model (with its controller) at this path")
    args = parser.parse_args()
    from koopfast.learn import ModelConfig, TrainConfig, build_model, to_koopman_model, train

    plant = koopfast.PythonSystem(
        quadrotor, 6, 2, name="planar-quadrotor", state_names=STATES, input_names=["thrust", "torque"]
    )
    rng = np.random.default_rng(0)
    xs, us = measured_trajectories(plant, 150 if args.quick else 1000, rng)
    data = koopfast.Dataset.from_trajectories(
        xs, us, DT, state_names=STATES, input_names=["thrust", "torque"], system=plant
    )
    print(data.summary().splitlines()[0])
    split = data.split(seed=0)

    cfg = TrainConfig(
        horizon=50,
        batch_size=512,
        batches_per_epoch=10,
        progress=False,
        **({"max_epochs": 3, "time_budget_s": None} if args.quick else {"time_budget_s": 60.0}),
    )
    net = build_model(ModelConfig(n_states=6, n_inputs=2, hidden=[64, 64], n_observables=16))
    result = train(net, split.train, split.validation, cfg)
    print(f"trained for {result.wall_time_s:.1f} s ({len(result.history)} epochs, {result.stop_reason})")
    with tempfile.TemporaryDirectory() as tmp:
        model = koopfast.load(to_koopman_model(net, DT, data=split.train).save(Path(tmp) / "quadrotor.npz"))
    assert model.system["name"] == "planar-quadrotor" and model.state_names == STATES

    dmdc = fit_dmdc(split.train)
    rldk_1s, dmdc_1s = prediction_rmse(model, split.test, 100), prediction_rmse(dmdc, split.test, 100)
    print(
        f"1 s corrected prediction RMSE on {len(split.test)} held-out "
        f"trajectories: RLDK {rldk_1s:.4f}, DMDc {dmdc_1s:.4f} "
        f"(ratio {rldk_1s / dmdc_1s:.2f})"
    )

    # The linearised design: LQR on the learned corrected map linearised at hover (a gain on the
    # state); the paper's lifted design leans on observable rows that training never makes predictive.
    lqr = koopfast.design_lqr(model, Q=[10, 10, 1, 1, 1, 1], R=1.0, design="linearised")
    starts = np.array(
        [
            [0.5, 0.0, 0, 0, 0, 0],
            [-0.5, 0.3, 0, 0, 0, 0],
            [0, -0.5, 0.2, 0, 0, 0],
            [0.3, 0.3, -0.2, 0.2, 0, 0],
            [-0.3, -0.3, 0.1, 0, 0.2, 0],
            [0, 0, 0.3, 0, 0, 0.3],
        ]
    )
    run = koopfast.closed_loop(model, lqr, starts, 1000, system=plant)
    settled = np.isfinite(run.settling_time)
    print(
        f"LQR (linearised design) on the Python plant: {settled.sum()} "
        f"of {len(starts)} starts settled within 0.05 by 10 s "
        f"(settling times {np.round(run.settling_time, 2).tolist()} s)"
    )
    lifted = koopfast.closed_loop(
        model,
        koopfast.design_lqr(model, Q=[10, 10, 1, 1, 1, 1], R=1.0),
        starts,
        1000,
        system=plant,
        on_diverge="ignore",
    )
    dmdc_run = koopfast.closed_loop(
        dmdc, koopfast.design_lqr(dmdc, Q=[10, 10, 1, 1, 1, 1], R=1.0), starts, 1000, system=plant, check_system=False
    )
    print(
        f"for comparison, settled: lifted design {np.isfinite(lifted.settling_time).sum()} "
        f"of 6, DMDc {np.isfinite(dmdc_run.settling_time).sum()} of 6"
    )
    print(f"the controller at one measured state {starts[0].tolist()}: u = {np.round(lqr(starts[0]), 3).tolist()}")
    if args.save:
        print(f"wrote {model.save(args.save, controller=lqr)}")


if __name__ == "__main__":
    main()
