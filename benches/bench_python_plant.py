"""Cost of a plant defined in Python: `simulate` and the LQR closed loop with the pendulum as a
`PythonSystem` (numpy right-hand side, RK4 in numpy; lifting and control law in Rust) against the
built-in Rust pendulum, 1000 steps, batch 1 and 1000, round-robin medians.

    .venv/bin/python benches/bench_python_plant.py [--repeats 5]
"""

from __future__ import annotations

import argparse

import numpy as np
from bench_rollout import round_robin

import koopfast
from koopfast.baselines import fit_dmdc

STEPS = 1000


def rhs(x, u):
    return np.stack([x[:, 1], -9.81 / 5.0 * np.sin(x[:, 0]) + u[:, 0]], axis=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    mine, builtin = koopfast.PythonSystem(rhs, 2, 1, name="python-pendulum"), koopfast.Pendulum()
    model = fit_dmdc(koopfast.generate_dataset(n_trajectories=500, seed=0))
    lqr = koopfast.design_lqr(model, Q=[40.0, 4.0], u_max=5.0)
    print("| task | batch | built-in (Rust) | PythonSystem | per step, PythonSystem |")
    print("|---|---|---|---|---|")
    for batch in (1, 1000):
        rng = np.random.default_rng(1)
        x0, u = rng.uniform(-2, 2, (batch, 2)), rng.uniform(-1, 1, (batch, STEPS, 1))
        impls = {
            "simulate, built-in": lambda: koopfast.simulate(builtin, x0, u, 0.01),
            "simulate, python": lambda: koopfast.simulate(mine, x0, u, 0.01),
            "closed loop, built-in": lambda: koopfast.closed_loop(model, lqr, x0, STEPS, system=builtin),
            "closed loop, python": lambda: koopfast.closed_loop(model, lqr, x0, STEPS, system=mine, check_system=False),
        }
        med = round_robin(impls, args.repeats)
        for task in ("simulate", "closed loop"):
            rust, py = med[f"{task}, built-in"], med[f"{task}, python"]
            print(f"| {task} | {batch} | {rust * 1e3:.2f} ms | {py * 1e3:.1f} ms | {py / STEPS * 1e6:.0f} µs |")


if __name__ == "__main__":
    main()
