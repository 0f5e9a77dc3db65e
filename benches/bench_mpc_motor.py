"""T3 of the MPC study: the bilinear DC motor of Korda & Mezić (2018), measured through its speed.

Their setting (`Motor.m` in MilanKorda/KoopmanMPC): the scaled motor ẋ₁ = 19.108 − 39.315 x₁ −
32.229 x₂ u, ẋ₂ = −3.333 − 1.660 x₂ + 22.948 x₁ u written as a `PythonSystem` (the plant every loop
runs on), dt = 0.01 s; 200 trajectories of 1000 steps from starts and inputs uniform in [−1, 1];
only y = x₂ measured, lifted with one delay, ζ = [y_k, u_{k−1}, y_{k−1}] (`delay_dataset`); the
reference y_ref(k) = 0.5 cos(2πk/300) over 3 s with |u| <= 1 and |y| <= 0.4, so the bound cuts the
reference's peaks; Q = 1 on y, R = 0.01 on u (no feed-forward), terminal weight Q, horizon 1 s
(100 steps). Their RK4 has a slip (k4 uses k1); koopfast's plant is the classical RK4.

Controllers, all from their start x₀ = (−0.1, 0.1) (one step of u = 0 fills ζ's past) and 20
more starts in [−0.3, 0.3]² (inside the output bound):

- "MPC, 100 thin-plate RBF (theirs)": `fit_edmdc_features(features="thinplate", n_features=100)`
  on ζ, lifted predictor — their Koopman MPC;
- "MPC, DMDc", "MPC, RFF": DMDc and tuned random Fourier features on ζ, lifted predictor;
- "MPC, RLDK lifted / linearised / corrected": RLDK (`ModelConfig(n_states=3)`) on ζ per seed;
- "MPC, local linearisation (full state)": their L-MPC: the motor's RK4 step linearised at the
  measured *full* state and the last input each step (`predictor="local"`, `DcMotor`);
- "MPC, exact model (full state)": the time-varying MPC on the motor's own RK4 step.

Our MPC's output bound is soft (a slack with weight 1e4), where theirs is hard; a bound the
prediction cannot keep shows up here as a violation, not an infeasible QP. Reported: the tracking
RMSE of y against the reference clipped to the bound (what a controller can reach) and against
the reference itself, the largest violation of |y| <= 0.4 in % of the bound, and µs per step.

    .venv/bin/python benches/bench_mpc_motor.py [--seeds 0 1 2 3 4] [--budget 60] [--json out.json]
"""

from __future__ import annotations

import json
import time

import numpy as np
from mpc_tasks import arguments, spread, table, trained_rldk

import koopfast
from koopfast.baselines import fit_dmdc, fit_edmdc_features, tune_edmdc_features
from koopfast.delays import delay_closed_loop, delay_dataset

DT, N_SIM, HORIZON, Y_MAX, R = 0.01, 300, 100, 0.4, 0.01


def motor_rhs(x, u):
    """Their `dyn_motor_scaled.m`."""
    return np.stack(
        [
            19.10828025 - 39.3153 * x[..., 0] - 32.2293 * x[..., 1] * u[..., 0],
            -3.333333333 - 1.6599 * x[..., 1] + 22.9478 * x[..., 0] * u[..., 0],
        ],
        axis=-1,
    )


def main() -> None:
    ap = arguments(__doc__, "smoke run: 40 trajectories, 3 epochs")
    args = ap.parse_args()
    plant = koopfast.PythonSystem(motor_rhs, 2, 1, name="korda_mezic_motor")
    builtin = koopfast.DcMotor()
    rng = np.random.default_rng(115123)
    n_traj = 40 if args.quick else 200
    x0, u = rng.uniform(-1, 1, (n_traj, 2)), rng.uniform(-1, 1, (n_traj, 1000, 1))
    x = koopfast.simulate(plant, x0, u, DT)
    gap = np.abs(koopfast.simulate(builtin, x0[:5], u[:5], DT) - x[:5]).max()
    print(f"DcMotor against their right-hand side as a PythonSystem: max |Δx| = {gap:.1e} over 1000 steps")
    data = delay_dataset(x[..., 1:], u, DT, delays=1, output_names=["y"], input_names=["u"])
    split = data.split(seed=0)

    t0 = time.perf_counter()
    zeta_models = {
        "MPC, 100 thin-plate RBF (theirs)": [fit_edmdc_features(split.train, "thinplate", n_features=100)],
        "MPC, DMDc": [fit_dmdc(split.train)],
    }
    rff, _ = tune_edmdc_features(split.train, split.validation, "fourier", seed=0)
    zeta_models["MPC, RFF (tuned)"] = [rff]
    print(f"least-squares models fitted and tuned in {time.perf_counter() - t0:.0f} s")
    rldk = trained_rldk(split, args)
    k = np.arange(N_SIM + HORIZON + 1)
    y_ref = 0.5 * np.cos(2 * np.pi * k / N_SIM)
    reachable = np.clip(y_ref, -Y_MAX, Y_MAX)[1 : N_SIM + 1]
    starts = np.vstack([[-0.1, 0.1], np.random.default_rng(3).uniform(-0.3, 0.3, (20, 2))])
    zeta_design = dict(
        Q=[1.0, 0.0, 0.0], R=R, horizon=HORIZON, u_max=1.0, u_ref=0.0, terminal=np.diag([1.0, 0.0, 0.0]),
        reference=np.stack([y_ref, np.zeros_like(y_ref), y_ref], axis=1),
        x_min=[-Y_MAX, -np.inf, -np.inf], x_max=[Y_MAX, np.inf, np.inf],
    )  # fmt: skip

    def score(y: np.ndarray, inputs: np.ndarray, us: float) -> dict:
        return {
            "rmse_reachable": float(np.sqrt(np.mean((y[:, 1:] - reachable) ** 2))),
            "rmse": float(np.sqrt(np.mean((y[:, 1:] - y_ref[1 : N_SIM + 1]) ** 2))),
            "violation_pct": float(max(0.0, np.abs(y).max() - Y_MAX) / Y_MAX * 100),
            "max_u": float(np.abs(inputs).max()),
            "us_per_step": us,
        }

    rows: dict[str, list[dict]] = {}

    def on_zeta(label, model, **design):
        mpc = koopfast.design_mpc(model, **zeta_design, **design)
        t = time.perf_counter()
        run = delay_closed_loop(model, mpc, plant, starts, N_SIM, [[0.0, 1.0]], delays=1)
        us = (time.perf_counter() - t) / (len(starts) * N_SIM) * 1e6
        rows.setdefault(label, []).append(score(run.outputs[..., 0], run.inputs, us))

    for label, (model,) in zeta_models.items():
        on_zeta(label, model, predictor="lifted")
    for net in rldk:
        for predictor in ("lifted", "linearised", "corrected"):
            on_zeta(f"MPC, RLDK {predictor}", net, predictor=predictor)
    # The full-state controllers: their start after the same one step of u = 0, then closed_loop.
    carrier = fit_dmdc(koopfast.Dataset.from_trajectories(x, u, DT))  # sizes and dt for the loop
    first = koopfast.simulate(plant, starts, np.zeros((len(starts), 1, 1)), DT)[:, 1]
    state_design = dict(
        Q=[0.0, 1.0], R=R, horizon=HORIZON, u_max=1.0, u_ref=0.0, terminal=np.diag([0.0, 1.0]),
        reference=np.stack([np.zeros_like(y_ref), y_ref], axis=1),
        x_min=[-np.inf, -Y_MAX], x_max=[np.inf, Y_MAX], plant=builtin,
    )  # fmt: skip
    for label, predictor in (
        ("MPC, local linearisation (full state)", "local"),
        ("MPC, exact model (full state)", "exact"),
    ):
        mpc = koopfast.design_mpc(carrier, predictor=predictor, **state_design)
        t = time.perf_counter()
        run = koopfast.closed_loop(carrier, mpc, first, N_SIM, system=plant, check_system=False, on_diverge="ignore")
        us = (time.perf_counter() - t) / (len(starts) * N_SIM) * 1e6
        rows.setdefault(label, []).append(score(run.states[..., 1], run.inputs, us))

    summary = {label: {key: [r[key] for r in row] for key in row[0]} for label, row in rows.items()}
    print(f"\n## T3: DC motor, y = speed, |y| <= {Y_MAX}, |u| <= 1, {len(starts)} starts, {len(rldk)} RLDK seeds\n")
    print(
        table(
            ["controller", "RMSE to the reachable reference", "RMSE to the reference", "max violation of |y| <= 0.4",
             "max |u|", "µs / step"],
            [
                [label, spread(v["rmse_reachable"]), spread(v["rmse"]), spread(v["violation_pct"]) + " %",
                 f"{max(v['max_u']):.3f}", f"{np.median(v['us_per_step']):.0f}"]
                for label, v in summary.items()
            ],
        )
    )  # fmt: skip
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": summary, "seeds": args.seeds}, f, indent=1)


if __name__ == "__main__":
    main()
