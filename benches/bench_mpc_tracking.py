"""T1 of the MPC study: the pendulum tracking a smooth reference θ_ref(t) = a sin(ω t) under |u| <= u_max.

The reproduction's data (8000 noisy pendulum trajectories), the contenders of `mpc_tasks`. Every
controller has Q = diag(10, 0.1) on (θ − θ_ref, θ̇ − θ̇_ref), R = 0.1 on u − u_ff (u_ff the
feed-forward of the controller's own model along the reference), horizon 50 (0.5 s), and is closed
on the true pendulum for 12 s from the paper's six starts and `--random-starts` starts in [-2, 2]²:

- "LQR": the saturated LQR of the default linearised design with the same feed-forward — the MPC
  of horizon 1 with the Riccati terminal weight, which is exactly that law;
- "MPC, DMDc": a linear MPC on DMDc's model (all its predictors are the same);
- "MPC, RLDK lifted / linearised / corrected": `design_mpc(predictor=...)` on each RLDK;
- "MPC, RFF lifted / corrected": the same on the tuned Fourier-feature EDMDc;
- "MPC, exact model": the time-varying MPC on the pendulum's own RK4 step (the limit).

The error is θ's RMSE pooled over starts and steps after the first `SETTLE_S` seconds: from most
starts the loop first runs at the input bound to catch the reference, a transient every model
shares; the whole run's RMSE is reported beside it. First a screen of references (exact-model MPC
against DMDc's on the six paper starts), since a task only counts where the limit beats the linear
baseline by >= 1.3×; then every contender on each screened task that counts and on the issue's own
task. Also reported: steps at which |u| exceeds the bound, and the closed loop's time per
trajectory step (the controller and the Rust plant together; wall time × 2 threads, so
`bench_mpc_speed.py` is the one to read for one thread alone).

    .venv/bin/python benches/bench_mpc_tracking.py [--seeds 0 1 2 3 4] [--budget 60] [--random-starts 100] [--json out.json]
"""

from __future__ import annotations

import json

import numpy as np
from mpc_tasks import arguments, contenders, spread, table

import koopfast
from koopfast.study.settings import LQR_STARTS
from koopfast.study.stages import mpc_track, tracking_reference

# name: (amplitude a (rad), angular frequency ω (rad/s), u_max)
REFERENCES = {
    "1.2 sin 0.5t, |u| <= 2.5": (1.2, 0.5, 2.5),
    "1.2 sin 1.0t, |u| <= 2.5": (1.2, 1.0, 2.5),
    "2.0 sin 0.5t, |u| <= 2.5": (2.0, 0.5, 2.5),
    "2.0 sin 1.0t, |u| <= 4": (2.0, 1.0, 4.0),
    "2.6 sin 0.5t, |u| <= 2.5": (2.6, 0.5, 2.5),
}
ISSUE_TASK = "1.2 sin 0.5t, |u| <= 2.5"
HORIZON, SECONDS, SETTLE_S, SEPARATION = 50, 12.0, 3.0, 1.3
THREADS = 2  # the loops' Rust threads; µs / step is wall time × THREADS per trajectory step
WEIGHTS = {"Q": [10.0, 0.1], "R": 0.1}


def reference(a: float, w: float, dt: float, n_steps: int) -> np.ndarray:
    return tracking_reference(a, w, dt, n_steps + HORIZON)


def track(model, x0, ref, u_max, system, **design) -> dict:
    """One controller (`design_mpc(model, **design)`) closed on `system` along `ref`."""
    n_steps = len(ref) - HORIZON - 1
    settle = int(round(min(SETTLE_S, n_steps * model.dt / 2) / model.dt))
    design = {"horizon": HORIZON, **WEIGHTS, **design}
    return mpc_track(model, system, x0, ref, n_steps, settle, u_max, threads=THREADS, **design)[0]


def main() -> None:
    ap = arguments(__doc__, "smoke run: small data, 3 epochs, 2 s loops")
    ap.add_argument("--random-starts", type=int, default=100)
    args = ap.parse_args()
    plant = koopfast.Pendulum()
    data = koopfast.generate_dataset(plant, n_trajectories=1000 if args.quick else 8000, seed=0)
    dt = data.dt
    n_steps = int((2.0 if args.quick else SECONDS) / dt)
    rng = np.random.default_rng(7)
    x0 = np.vstack([LQR_STARTS, rng.uniform(-2, 2, (args.random_starts, 2))])
    six = np.array(LQR_STARTS)
    models = contenders(plant, data, args)
    dmdc, rff = models["DMDc"], models["RFF"]

    screen = {}
    for name, (a, w, u_max) in REFERENCES.items():
        ref = reference(a, w, dt, n_steps)
        exact = track(dmdc, six, ref, u_max, plant, predictor="exact", plant=plant)["rmse"]
        linear = track(dmdc, six, ref, u_max, plant, predictor="lifted")["rmse"]
        screen[name] = {"exact": exact, "dmdc": linear, "ratio": linear / exact}
    print(f"\n## Screen: exact-model MPC against DMDc-MPC, the six paper starts, θ RMSE after {SETTLE_S:g} s\n")
    print(table(["reference", "exact model", "DMDc", "DMDc / exact"],
                [[k, f"{v['exact']:.4f}", f"{v['dmdc']:.4f}", f"{v['ratio']:.2f}"] for k, v in screen.items()]))  # fmt: skip
    tasks = [k for k, v in screen.items() if v["ratio"] >= SEPARATION or k == ISSUE_TASK]

    results = {"screen": screen, "tasks": {}, "starts": len(x0), "seeds": args.seeds}
    for name in tasks:
        a, w, u_max = REFERENCES[name]
        ref = reference(a, w, dt, n_steps)
        rows = {
            "MPC, exact model": [track(dmdc, x0, ref, u_max, plant, predictor="exact", plant=plant)],
            "MPC, DMDc": [track(dmdc, x0, ref, u_max, plant, predictor="lifted")],
            "MPC, RFF lifted": [track(rff, x0, ref, u_max, plant, predictor="lifted")],
            "MPC, RFF corrected": [track(rff, x0, ref, u_max, plant, predictor="corrected")],
        }
        for model in models["RLDK"]:
            for label, design in (
                ("LQR (RLDK, linearised, feed-forward)", {"predictor": "linearised", "horizon": 1}),
                ("MPC, RLDK lifted", {"predictor": "lifted"}),
                ("MPC, RLDK linearised", {"predictor": "linearised"}),
                ("MPC, RLDK corrected", {"predictor": "corrected"}),
            ):
                rows.setdefault(label, []).append(track(model, x0, ref, u_max, plant, **design))
            print(f"{name}: RLDK seed done", flush=True)
        exact, linear = rows["MPC, exact model"][0]["rmse"], rows["MPC, DMDc"][0]["rmse"]
        gap = linear - exact
        results["tasks"][name] = {
            label: {
                "rmse": [r["rmse"] for r in row],
                "rmse_whole": [r["rmse_whole"] for r in row],
                "gap_closed": [(linear - r["rmse"]) / gap for r in row] if gap > 0 else None,
                "violations": sum(r["violations"] for r in row),
                "diverged": sum(r["diverged"] for r in row),
                "us_per_step": float(np.median([r["us_per_step"] for r in row])),
            }
            for label, row in rows.items()
        }
        print(f"\n## {name}: {len(x0)} starts, {n_steps * dt:.0f} s, {len(models['RLDK'])} RLDK seeds\n")
        print(
            table(
                ["controller", f"θ RMSE after {SETTLE_S:g} s (rad)", "gap to the exact model closed",
                 "θ RMSE, whole run", "bound violations", "µs / step"],
                [
                    [
                        label,
                        spread(v["rmse"]),
                        "—" if v["gap_closed"] is None or label in ("MPC, exact model", "MPC, DMDc")
                        else spread(v["gap_closed"]),
                        spread(v["rmse_whole"]),
                        v["violations"],
                        f"{v['us_per_step']:.0f}",
                    ]
                    for label, v in results["tasks"][name].items()
                ],
            )
        )  # fmt: skip
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
