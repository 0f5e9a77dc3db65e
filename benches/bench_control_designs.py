"""LQR on learned pendulum models, on the true plant, over training seeds (issue 17's study).

Models, each trained for the same budget per seed: the default RLDK (two merged networks), RLDK as
one network, the paper-size RLDK; DMDc once (it has no seed). Designs, all with Q = diag(40, 4) on
the state, R = 1, |u| <= 5, continuous time (on DMDc's linear model "lifted, no radius" and
"linearised" are the same design):

- "lifted": the paper's design on z⁺ = K z + B u with the tuned design radius 0.995;
- "lifted, discrete": the same with ``method="discrete"``;
- "lifted, no radius": the lifted design without the design radius;
- "linearised": ``design_lqr(design="linearised")``, the learned corrected map linearised at the
  origin, a gain on the state alone.

Scores: settling within 4 s from the paper's six starts, median settling time, cost and peak |u|
over 200 random starts in the training box. Then, per RLDK model, the numbers behind the lifted
design: eigenvalues of K outside the unit circle, the share of the first input that the gain takes
from the learned observables along the six plant trajectories, time at the input bound, and the gap
between the learned linearisation and the true one.

    .venv/bin/python benches/bench_control_designs.py [--seeds 0 1 2 3 4] [--budget 60]
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np

import koopfast
from koopfast.baselines import fit_dmdc
from koopfast.control import linearised_map
from koopfast.learn import ModelConfig, TrainConfig, to_koopman_model, train_model
from koopfast.study.reproduce import LQR_STARTS

DESIGNS = {
    "lifted": {"design": "lifted", "design_radius": 0.995},
    "lifted, discrete": {"design": "lifted", "design_radius": 0.995, "method": "discrete"},
    "lifted, no radius": {"design": "lifted"},
    "linearised": {"design": "linearised"},
}
MODELS = {
    "RLDK (default, 2 networks)": (ModelConfig(), 2),
    "RLDK (one network)": (ModelConfig(), 1),
    "RLDK (paper size)": (ModelConfig.paper(), 1),
}
U_MAX = 5.0


def true_linearisation(plant, dt: float) -> np.ndarray:
    """Jacobian at the origin of the plant's RK4 step (central differences), the map LQR needs."""
    steps = 1e-6 * np.eye(2)
    end = lambda x0: koopfast.simulate(plant, x0, np.zeros((2, 1, 1)), dt)[:, -1]  # noqa: E731
    return ((end(steps) - end(-steps)) / 2e-6).T


def scores(model, plant, random_starts, **design) -> dict:
    lqr = koopfast.design_lqr(model, Q=[40.0, 4.0], R=1.0, u_max=U_MAX, **design)
    six = koopfast.closed_loop(model, lqr, np.array(LQR_STARTS), 2000, system=plant, on_diverge="ignore")
    many = koopfast.closed_loop(model, lqr, random_starts, 2000, system=plant, on_diverge="ignore")
    return {
        "within": int(np.sum(six.settling_time <= 4.0)),
        "six": np.round(six.settling_time, 2).tolist(),
        "settled": int(np.isfinite(many.settling_time).sum()),
        "median": float(np.nanmedian(many.settling_time)),
        "cost": float(np.median(many.cost)),
        "peak_u": float(np.median(np.abs(many.inputs).max(axis=(1, 2)))),
        "lqr": lqr,
        "loop": six,
    }


def diagnosis(model, plant, lqr, loop, a_true) -> dict:
    """Why the lifted design behaves as it does on this model."""
    n = model.n_states
    lam = np.abs(np.linalg.eigvals(model.K))
    z = model.lift(loop.states.reshape(-1, n)) - model.lift(np.zeros((1, n)))
    from_state = np.abs(z[:, :n] @ lqr.gain[0, :n])
    from_obs = np.abs(z[:, n:] @ lqr.gain[0, n:])
    early = loop.inputs[:, : int(4.0 / model.dt)]
    a_lin, _ = linearised_map(model, np.zeros(n))
    return {
        "outside": int(np.sum(lam > 1.0)),
        "max_eig": float(lam.max()),
        "obs_share": float(np.median(from_obs / (from_state + from_obs + 1e-12))),
        "saturated": float(np.mean(np.abs(early) >= U_MAX - 1e-9)),
        "lin_gap": float(np.abs(a_lin - a_true).max()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--seeds", type=int, nargs="*", default=[0, 1, 2, 3, 4], help="training seeds (none: DMDc alone)"
    )
    parser.add_argument("--budget", type=float, default=60.0)
    args = parser.parse_args()
    plant = koopfast.Pendulum()
    split = koopfast.generate_dataset().split()
    random_starts = np.random.default_rng(7).uniform(-2, 2, (200, 2))
    a_true = true_linearisation(plant, split.train.dt)
    rows, why = [], []
    dmdc = fit_dmdc(split.train)
    for design_name, design in DESIGNS.items():  # for a linear model the lifted and linearised maps are one
        rows.append(("DMDc", "-", design_name, scores(dmdc, plant, random_starts, **design)))
    print(
        f"DMDc: max abs(A − A_true) = {np.abs(dmdc.K - a_true).max():.2e}; "
        f"A[1, 0] = {dmdc.K[1, 0]:.5f} against the true {a_true[1, 0]:.5f}"
    )
    for seed in args.seeds:
        for name, (mcfg, members) in MODELS.items():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                cfg = TrainConfig(time_budget_s=args.budget, seed=seed, progress=False)
                net, _ = train_model(mcfg, split.train, split.validation, cfg, members=members)
            model = to_koopman_model(net, split.train.dt, data=split.train)
            for design_name, design in DESIGNS.items():
                s = scores(model, plant, random_starts, **design)
                rows.append((name, seed, design_name, s))
                if design_name == "lifted":
                    why.append((name, seed, s["within"], diagnosis(model, plant, s["lqr"], s["loop"], a_true)))
            print(
                f"seed {seed}, {name}: "
                + "; ".join(
                    f"{d} {r['within']}/6 median {r['median']:.2f}" for m, sd, d, r in rows if (m, sd) == (name, seed)
                ),
                flush=True,
            )
    print(
        "\n| model | seed | design | six starts within 4 s | settling times (s) | random starts settled | median settling (s) | median cost | median peak abs(u) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name, seed, design, r in rows:
        print(
            f"| {name} | {seed} | {design} | {r['within']} of 6 | {r['six']} | "
            f"{r['settled']}/200 | {r['median']:.2f} | {r['cost']:.3g} | {r['peak_u']:.2f} |"
        )
    print(
        "\n| model | seed | lifted: within 4 s | eigenvalues of K with abs > 1 | max abs eig | median share of u from observables | time at abs(u) = 5 in the first 4 s | max abs(A_learned − A_true) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, seed, within, d in why:
        print(
            f"| {name} | {seed} | {within} of 6 | {d['outside']} | {d['max_eig']:.4f} "
            f"| {d['obs_share']:.2f} | {d['saturated']:.2f} | {d['lin_gap']:.2e} |"
        )
    print(
        "\nSummary per model and design: seeds with all six starts within 4 s; median over seeds of the random-start median settling time"
    )
    print("| model | design | seeds with 6 of 6 | median settling (s), median over seeds [min, max] |")
    print("|---|---|---|---|")
    for name in ["DMDc", *MODELS]:
        for design in DESIGNS:
            sel = [r for m, _, d, r in rows if m == name and d == design]
            if not sel:
                continue
            med = [r["median"] for r in sel]  # NaN: no random start settled
            print(
                f"| {name} | {design} | {sum(r['within'] == 6 for r in sel)} of {len(sel)} "
                f"| {np.median(med):.2f} [{np.nanmin(med):.2f}, {np.nanmax(med):.2f}] |"
            )


if __name__ == "__main__":
    main()
