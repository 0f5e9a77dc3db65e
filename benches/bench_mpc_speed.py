"""Speed of the MPC on the learned model: the Rust loop against the same MPC in Python, and scale.

The model: the default RLDK (two merged 64×64 networks, 34 lifted states) trained for `--budget`
seconds on the reproduction's pendulum data, or `--model PATH`. The task: T1's reference
θ_ref = 1.2 sin(0.5 t) with |u| <= 2.5 (the bound is active on every start), Q = diag(10, 0.1),
R = 0.1, the lifted predictor (Korda & Mezić), horizons 20 and 50.

1. Controller time per step in the Rust loop, one thread: `closed_loop` on the Rust pendulum
   (whose RK4 step costs well under 1 % of it) over 20 starts × 1000 steps, median of 5 repeats.
2. The same MPC written in Python: the same condensed QP built in numpy, solved at every step
   with the PyPI package of the same method (quadprog: Goldfarb–Idnani, given the Hessian's
   inverse Cholesky factor once, as the Rust core factorises it once; quadprog has no warm start),
   Φ(x) by `model.lift` and the pendulum's RK4 step in numpy; 3 starts × 1000 steps, median of 3.
   Its inputs are checked against the Rust loop's (the same problem must give the same inputs).
3. Scale: 10,000 closed-loop trajectories × 1000 steps with the horizon-20 MPC through
   `monte_carlo`, in one process (the Rust threads) and on a local Ray.

    .venv/bin/python benches/bench_mpc_speed.py [--model PATH | --budget 30] [--skip-scale]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import koopfast
from koopfast.learn import ModelConfig
from koopfast.montecarlo import monte_carlo
from koopfast.study.stages import train_network

Q, R, U_MAX, HORIZONS = [10.0, 0.1], 0.1, 2.5, (20, 50)


def reference(dt: float, n_steps: int) -> np.ndarray:
    t = np.arange(n_steps + 1) * dt
    return np.stack([1.2 * np.sin(0.5 * t), 0.6 * np.cos(0.5 * t)], axis=1)


class PythonMPC:
    """The lifted-predictor MPC of `koopfast.mpc` (input bounds only) in numpy + quadprog."""

    def __init__(self, model, mpc, ref: np.ndarray):
        import scipy.linalg

        n, p, N = model.n_states, model.n_lifted, mpc.horizon
        A, B, C = model.K, model.B, np.eye(n, p)
        self.model, self.N, self.ref = model, N, ref
        self.u_rows = mpc.feedforward(model, ref)[:, 0]
        psi = np.vstack([C @ np.linalg.matrix_power(A, k + 1) for k in range(N)])
        blocks = [C @ np.linalg.matrix_power(A, j) @ B for j in range(N)]
        theta = np.zeros((N * n, N))
        for k in range(N):
            for j in range(k + 1):
                theta[k * n : (k + 1) * n, j] = blocks[k - j][:, 0]
        q_bar = scipy.linalg.block_diag(*([mpc.Q] * (N - 1) + [mpc.terminal]))
        self.psi, self.xi = psi, np.tile(model.x_eq, N)
        self.theta_t_q = theta.T @ q_bar
        self.r = float(mpc.R[0, 0])
        hessian = self.theta_t_q @ theta + self.r * np.eye(N)
        upper = np.linalg.cholesky(hessian).T  # H = UᵀU
        self.factor = np.linalg.inv(upper)  # quadprog's factorized=True takes U⁻¹
        self.constraints = np.vstack([np.eye(N), -np.eye(N)]).T  # Cᵀ x >= b: u >= −u_max, −u >= −u_max
        self.bounds = np.full(2 * N, -U_MAX)

    def input(self, x: np.ndarray, step: int) -> float:
        import quadprog

        N = self.N
        z0 = self.model.lift(x[None])[0]
        rows = np.minimum(np.arange(step + 1, step + N + 1), len(self.ref) - 1)
        u_ref = self.u_rows[np.minimum(np.arange(step, step + N), len(self.ref) - 1)]
        g = self.theta_t_q @ (self.psi @ z0 + self.xi - self.ref[rows].ravel()) - self.r * u_ref
        plan = quadprog.solve_qp(self.factor, -g, self.constraints, self.bounds, 0, True)[0]
        return float(np.clip(plan[0], -U_MAX, U_MAX))


def pendulum_rk4(x: np.ndarray, u: float, dt: float, g_over_l: float = 9.81 / 5.0) -> np.ndarray:
    f = lambda s: np.array([s[1], -g_over_l * np.sin(s[0]) + u])  # noqa: E731
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def python_loop(controller: PythonMPC, x0: np.ndarray, n_steps: int, dt: float) -> tuple[np.ndarray, float]:
    inputs = np.zeros((len(x0), n_steps))
    t0 = time.perf_counter()
    for i, x in enumerate(x0):
        for k in range(n_steps):
            inputs[i, k] = controller.input(x, k)
            x = pendulum_rk4(x, inputs[i, k], dt)
    return inputs, (time.perf_counter() - t0) / (len(x0) * n_steps) * 1e6


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=None, help="a saved RLDK model (default: train one)")
    ap.add_argument("--budget", type=float, default=30.0, help="training seconds when no --model")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--skip-scale", action="store_true", help="leave out the 10,000-trajectory runs")
    args = ap.parse_args()
    plant = koopfast.Pendulum()
    if args.model:
        model = koopfast.load(args.model)
    else:
        data = koopfast.generate_dataset(plant, n_trajectories=8000, seed=0)
        split = data.split(seed=0)
        model, _ = train_network(ModelConfig(), split.train, split.validation, args.budget, None, 0, {}, members=2)
    dt, n_steps = model.dt, args.steps
    ref = reference(dt, n_steps + max(HORIZONS))
    rng = np.random.default_rng(0)
    starts = rng.uniform(-1.0, 1.0, (20, 2))
    print(f"model: {model.kind}, {model.n_lifted} lifted states; {n_steps} steps of {dt} s")
    print("\n| horizon | Rust loop µs/step (1 thread) | Python + quadprog µs/step | ratio | max |Δu| Rust vs Python |")
    print("|---|---|---|---|---|")
    for horizon in HORIZONS:
        mpc = koopfast.design_mpc(model, Q, R, horizon=horizon, u_max=U_MAX, reference=ref, predictor="lifted")
        loop = lambda: koopfast.closed_loop(model, mpc, starts, n_steps, system=plant, threads=1)  # noqa: E731
        rust_us = median_time(loop, 5) / (len(starts) * n_steps) * 1e6
        py = PythonMPC(model, mpc, ref)
        few = starts[:3]
        runs = [python_loop(py, few, n_steps, dt) for _ in range(3)]
        python_us = float(np.median([r[1] for r in runs]))
        rust_inputs = koopfast.closed_loop(model, mpc, few, n_steps, system=plant, threads=1).inputs[..., 0]
        gap = float(np.abs(rust_inputs - runs[0][0]).max())
        print(f"| {horizon} | {rust_us:.1f} | {python_us:.0f} | {python_us / rust_us:.1f}× | {gap:.1e} |", flush=True)
    if args.skip_scale:
        return
    mpc = koopfast.design_mpc(model, Q, R, horizon=20, u_max=U_MAX, reference=ref, predictor="lifted")
    print(f"\n| 10,000 trajectories × {n_steps} steps, horizon 20 | wall (s) | µs per trajectory step |")
    print("|---|---|---|")
    for runner in ("local", "ray"):
        t0 = time.perf_counter()
        result = monte_carlo(model, mpc, plant, n_steps, n_starts=10_000, runner=runner, chunk_size=1250)
        wall = time.perf_counter() - t0
        label = "one process (Rust threads)" if runner == "local" else "local Ray (one task per CPU)"
        print(
            f"| {label} | {wall:.0f} | {wall / (10_000 * n_steps) * 1e6:.2f} |  (settled {result.settled_fraction:.3f})"
        )


if __name__ == "__main__":
    main()
