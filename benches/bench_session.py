"""Per-step cost of a controller stepped from Python: a session (`controller.session()`) against
the memoryless call (`controller(x)`) and against the whole step of koopfast's Rust loop.

The model: the default RLDK (two merged 64×64 networks, 34 lifted states) trained for `--budget`
seconds on the pendulum, or `--model PATH`. The controllers: the default LQR design
(Q = [40, 4], R = 1, |u| <= 5) and the lifted MPC of T1 (θ_ref = 1.2 sin(0.5 t), Q = diag(10, 0.1),
R = 0.1, |u| <= 2.5) at horizons 20 and 50. Each is run once by `closed_loop` on the Rust pendulum
(one start, `--steps` steps, one thread: its time per step is the lift, the law and the plant's
RK4 step); the session and the memoryless call are then given that loop's states one at a time
and their time per call measured. The Rust loop is timed alone, its law built once as the
session's is. The three alternate over `--rounds` rounds; medians are quoted.
The session's inputs are checked against the loop's.

    .venv/bin/python benches/bench_session.py [--model PATH | --budget 20] [--steps 1000] [--rounds 7]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import koopfast
from koopfast.feedback import scoring


def reference(dt: float, n_steps: int) -> np.ndarray:
    t = np.arange(n_steps + 1) * dt
    return np.stack([1.2 * np.sin(0.5 * t), 0.6 * np.cos(0.5 * t)], axis=1)


def default_model(budget: float) -> koopfast.KoopmanModel:
    from koopfast.learn import ModelConfig, TrainConfig, to_koopman_model, train_model

    split = koopfast.generate_dataset(n_trajectories=2000, seed=0).split(seed=0)
    config = TrainConfig(time_budget_s=budget, progress=False)
    net, _ = train_model(ModelConfig(), split.train, split.validation, config, members=2)
    return to_koopman_model(net, split.train.dt, data=split.train)


def per_step_us(fn, states: np.ndarray) -> float:
    t0 = time.perf_counter()
    for x in states:
        fn(x)
    return (time.perf_counter() - t0) / len(states) * 1e6


def model_and_reference(doc: str):
    """The options of this bench and `bench_c_export` (the module docstring's), the model they
    name, and T1's reference over `--steps`."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=None, help="a saved RLDK model (default: train one)")
    ap.add_argument("--budget", type=float, default=20.0, help="training seconds when no --model")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    model = koopfast.load(args.model) if args.model else default_model(args.budget)
    return args, model, reference(model.dt, args.steps)


def main() -> None:
    args, model, path = model_and_reference(__doc__)
    controllers = {
        "LQR (linearised)": koopfast.design_lqr(model, Q=[40.0, 4.0], R=1.0, u_max=5.0),
        **{
            f"lifted MPC, horizon {h}": koopfast.design_mpc(
                model, Q=[10.0, 0.1], R=0.1, horizon=h, u_max=2.5, reference=path
            )
            for h in (20, 50)
        },
    }
    x0 = np.array([[0.0, 0.6]])
    print(f"model: {model.kind}, {model.n_lifted} lifted states; {args.steps} steps, {args.rounds} rounds, one thread")
    print("| controller | Rust loop, whole step (µs) | session (µs) | memoryless call (µs) | session / Rust step |")
    print("|---|---|---|---|---|")
    for name, controller in controllers.items():
        run = koopfast.closed_loop(model, controller, x0, args.steps, system=koopfast.Pendulum(), threads=1)
        states = run.states[0, :-1]
        check = controller.session()
        got = np.stack([check(x) for x in states])
        assert np.abs(got - run.inputs[0]).max() <= 1e-12, "the session must give the loop's inputs"
        # The Rust loop alone: its law built once, as the session's is.
        targets = controller.targets(model)
        law, rating = controller.native_law(model, targets), scoring(model, controller, targets, None, 0.05)
        native, plant = model.native(), koopfast.Pendulum()
        loop, session, memoryless = [], [], []
        for _ in range(args.rounds):
            t0 = time.perf_counter()
            native.closed_loop_plant(plant, law, rating, x0, args.steps, model.dt, [0.0], [0.0], 0, 1)
            loop.append((time.perf_counter() - t0) / args.steps * 1e6)
            session.append(per_step_us(controller.session(), states))
            memoryless.append(per_step_us(controller, states))
        a, b, c = np.median(loop), np.median(session), np.median(memoryless)
        print(f"| {name} | {a:.1f} | {b:.1f} | {c:.1f} | {b / a:.2f} |")


if __name__ == "__main__":
    main()
