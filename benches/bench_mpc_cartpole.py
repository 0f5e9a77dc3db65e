"""T2 of the MPC study: the cart-pole held upright with the cart kept near home, |p| <= 0.4 m (soft),
|u| <= 20 N, from the eight starts of `examples/cartpole_upright.py` (0.1–0.3 rad off vertical).

Data as in that example (`generate_dataset(CartPole())`, 4000 half-second trajectories under
random forces); with ``--data feedback`` also 1000 (``--feedback-episodes``) episodes of 3 s closed on the cart-pole by an
LQR on DMDc of those data (|u| <= 20), from starts in ±(0.3 m, 0.5 m/s, 0.35 rad, 0.5 rad/s), the
controller seeing the state through noise of variance 1e-3 (which excites the input) and process
noise as in the random-force data: the region the controllers then work in. The contenders of
`mpc_tasks` are fitted on those data with its training (horizon 25, batches of 1024).
Every controller regulates to the origin with Q = diag(10, 1, 10, 1) on (p, ṗ, θ, θ̇), R = 0.1:

- "LQR": `design_lqr` (the default linearised design; on RLDK also the paper's lifted one) with
  |u| <= 20 — no position bound at all;
- "MPC, …": `design_mpc` with horizon 50, |u| <= 20 and the soft bound |p| <= 0.4 on each model
  and predictor, and on the cart-pole's own RK4 step (the limit).

Reported per controller, closed on the true cart-pole for 5 s: starts settled within 5 s
(every state within 0.05 of upright and home), the largest |p| over all starts and steps, the
median settling time and wall time per trajectory step on one thread.

    .venv/bin/python benches/bench_mpc_cartpole.py [--seeds 0 1 2 3 4] [--budget 60] [--json out.json]
"""

from __future__ import annotations

import json

import numpy as np
from mpc_tasks import arguments, contenders, run_loop, spread, table

import koopfast
from koopfast.baselines import fit_dmdc

OFFSETS = [0.1, -0.1, 0.15, -0.15, 0.2, -0.2, 0.3, -0.3]
Q, R, U_MAX, P_MAX, HORIZON, SECONDS = [10.0, 1.0, 10.0, 1.0], 0.1, 20.0, 0.4, 50, 5.0
TRAIN = {"horizon": 25, "batch_size": 1024, "batches_per_epoch": 5}
FEEDBACK_BOX, FEEDBACK_S, FEEDBACK_NOISE_VAR = np.array([0.3, 0.5, 0.35, 0.5]), 3.0, 1e-3


def with_feedback_episodes(plant, data, n_episodes: int):
    """`data` and `n_episodes` closed-loop episodes under an LQR on DMDc of `data` (the module's
    docstring), those that stay finite."""
    dmdc = fit_dmdc(data)
    starts = np.random.default_rng(1).uniform(-FEEDBACK_BOX, FEEDBACK_BOX, (n_episodes, 4))
    run = koopfast.closed_loop(
        dmdc, koopfast.design_lqr(dmdc, Q, R), starts, int(round(FEEDBACK_S / data.dt)), system=plant,
        u_max=U_MAX, measurement_noise_var=FEEDBACK_NOISE_VAR, process_noise_var=1e-3, seed=1,
        check_system=False, on_diverge="ignore",
    )  # fmt: skip
    kept = run.diverged < 0
    x, u = list(data.x) + list(run.states[kept]), list(data.u) + list(run.inputs[kept])
    print(f"feedback episodes: {kept.sum()} of {n_episodes} kept", flush=True)
    return koopfast.Dataset.from_trajectories(x, u, data.dt, system=plant)


def regulate(model, controller, starts, n_steps, plant) -> dict:
    run, us = run_loop(model, controller, starts, n_steps, plant)
    t = run.settling_time
    return {
        "settled": int(np.isfinite(t).sum()),
        "max_p": float(np.nanmax(np.abs(run.states[:, :, 0]))) if np.all(run.diverged < 0) else float("inf"),
        "median_settle": float(np.nanmedian(t)) if np.isfinite(t).any() else float("nan"),
        "us_per_step": us,
    }


def main() -> None:
    ap = arguments(__doc__, "smoke run: small data, 3 epochs")
    ap.add_argument("--data", choices=["random", "feedback"], default="random", help="the training data (above)")
    ap.add_argument("--feedback-episodes", type=int, default=1000, help="closed-loop episodes with --data feedback")
    args = ap.parse_args()
    plant = koopfast.CartPole()
    data = koopfast.generate_dataset(plant, n_trajectories=400 if args.quick else 4000, seed=0)
    if args.data == "feedback":
        data = with_feedback_episodes(plant, data, 100 if args.quick else args.feedback_episodes)
    models = contenders(plant, data, args, TRAIN)
    starts = np.array([[0.0, 0.0, th, 0.0] for th in OFFSETS])
    n_steps = int(SECONDS / data.dt)
    bound = {"x_min": [-P_MAX, -np.inf, -np.inf, -np.inf], "x_max": [P_MAX, np.inf, np.inf, np.inf]}
    mpc = lambda model, **kw: koopfast.design_mpc(model, Q, R, horizon=HORIZON, u_max=U_MAX, **bound, **kw)  # noqa: E731

    rows: dict[str, list[dict]] = {}

    def add(label, model, controller):
        try:
            rows.setdefault(label, []).append(regulate(model, controller(), starts, n_steps, plant))
        except koopfast.ControlDesignError as exc:  # a learned model whose design fails is a failed start set
            print(f"{label}: {exc}")
            rows.setdefault(label, []).append({"settled": 0, "max_p": float("inf"), "median_settle": float("nan"),
                                               "us_per_step": float("nan")})  # fmt: skip

    dmdc, rff = models["DMDc"], models["RFF"]
    add("MPC, exact model", dmdc, lambda: mpc(dmdc, predictor="exact", plant=plant))
    add("LQR, DMDc", dmdc, lambda: koopfast.design_lqr(dmdc, Q, R, u_max=U_MAX))
    add("MPC, DMDc", dmdc, lambda: mpc(dmdc, predictor="lifted"))
    add("MPC, RFF lifted", rff, lambda: mpc(rff, predictor="lifted"))
    add("MPC, RFF corrected", rff, lambda: mpc(rff, predictor="corrected"))
    for model in models["RLDK"]:
        add("LQR, RLDK (linearised)", model, lambda: koopfast.design_lqr(model, Q, R, u_max=U_MAX))  # noqa: B023
        lifted_lqr = lambda: koopfast.design_lqr(model, Q, R, u_max=U_MAX, design="lifted")  # noqa: B023, E731
        add("LQR, RLDK (lifted)", model, lifted_lqr)
        for predictor in ("lifted", "linearised", "corrected"):
            add(f"MPC, RLDK {predictor}", model, lambda: mpc(model, predictor=predictor))  # noqa: B023
    summary = {
        label: {
            "settled": [r["settled"] for r in row],
            "max_p": [r["max_p"] for r in row],
            "median_settle": [r["median_settle"] for r in row],
            "us_per_step": float(np.nanmedian([r["us_per_step"] for r in row])),
        }
        for label, row in rows.items()
    }
    print(f"\n## T2: cart-pole, |p| <= {P_MAX} m soft, |u| <= {U_MAX:g}, {len(starts)} starts, "
          f"{len(models['RLDK'])} RLDK seeds\n")  # fmt: skip
    print(
        table(
            ["controller", f"starts settled in {SECONDS:g} s", "max |p| (m)", "median settling (s)", "µs / step"],
            [
                [label, spread(v["settled"]), spread(v["max_p"]), spread(v["median_settle"]), f"{v['us_per_step']:.0f}"]
                for label, v in summary.items()
            ],
        )
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": summary, "seeds": args.seeds}, f, indent=1)


if __name__ == "__main__":
    main()
