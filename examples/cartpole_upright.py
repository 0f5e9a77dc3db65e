"""The cart-pole near upright: RLDK and DMDc from the built-in cart-pole protocol, LQR with
|u| <= 20 on the true plant from eight starts 0.1–0.3 rad off vertical.

Data: `generate_dataset(CartPole())`, whose protocol starts within 0.3 rad of upright (θ = 0) and
records half-second trajectories under random forces of ±10 N. Prediction is scored from the same
eight starts: 2 s of the uncontrolled fall (u = 0) against the noise-free truth (corrected rollouts).
RLDK's controller is the linearised design (LQR on its learned corrected map linearised at
upright); the paper's lifted design is shown beside it.

    .venv/bin/python examples/cartpole_upright.py            # 60 s of training
    .venv/bin/python examples/cartpole_upright.py --quick    # a smoke run (the test suite runs this)
"""

from __future__ import annotations

import argparse

import numpy as np

import koopfast
from koopfast.baselines import fit_dmdc

OFFSETS = [0.1, -0.1, 0.15, -0.15, 0.2, -0.2, 0.3, -0.3]
Q, R, U_MAX = [10.0, 1.0, 10.0, 1.0], 0.1, 20.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small data and three epochs")
    args = parser.parse_args()
    from koopfast.learn import ModelConfig, TrainConfig, build_model, to_koopman_model, train

    plant = koopfast.CartPole()
    data = koopfast.generate_dataset(plant, n_trajectories=400 if args.quick else 4000, seed=0)
    split = data.split(seed=0)
    cfg = TrainConfig(
        horizon=25,
        batch_size=1024,
        batches_per_epoch=5,
        progress=False,
        **({"max_epochs": 3, "time_budget_s": None} if args.quick else {"time_budget_s": 60.0}),
    )
    net = build_model(ModelConfig(n_states=4, n_inputs=1, hidden=[64, 64], n_observables=16))
    result = train(net, split.train, split.validation, cfg)
    print(
        f"trained for {result.wall_time_s:.1f} s ({len(result.history)} epochs); rho(K) = {result.spectral_radius:.4f}"
    )
    models = {"RLDK": to_koopman_model(net, data.dt, data=split.train), "DMDc": fit_dmdc(split.train)}

    starts = np.array([[0.0, 0.0, th, 0.0] for th in OFFSETS])
    runs = {}
    for name, design in (("RLDK", "linearised"), ("RLDK", "lifted"), ("DMDc", "lifted")):
        lqr = koopfast.design_lqr(models[name], Q=Q, R=R, u_max=U_MAX, design=design)
        run = runs[name, design] = koopfast.closed_loop(
            models[name], lqr, starts, 500, system=plant, on_diverge="ignore"
        )
        t = run.settling_time
        print(
            f"LQR on {name} ({design} design), true cart-pole, |u| <= {U_MAX:g}: "
            f"{np.isfinite(t).sum()} of {len(starts)} settled within 5 s; "
            f"settling times {np.round(t, 2).tolist()} s; max |u| {np.nanmax(np.abs(run.inputs)):.2f}"
        )

    u = np.zeros((len(starts), 200, 1))
    truth = koopfast.simulate(plant, starts, u, data.dt)
    for name, model in models.items():
        pred = model.rollout(starts, u, correct=True, on_diverge="ignore")
        rmse = float(np.sqrt(np.mean(np.nan_to_num(pred - truth, nan=1e6) ** 2)))
        print(f"{name} 2 s prediction RMSE from the eight starts (u = 0): {rmse:.4f}")


if __name__ == "__main__":
    main()
