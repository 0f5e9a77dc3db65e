"""LQR designs on learned pendulum models, on the true plant: the paper's lifted design (tuned:
Q = diag(40, 4, 0…), R = 1, |u| <= 5, design radius 0.995), the linearised design
(`design_lqr(design="linearised")`: the learned corrected map linearised at the origin, the same
Q, R and bound) and DMDc with the tuned design, per training seed of the default RLDK (two merged
networks, 60 s), from the paper's six starts and from 200 random starts in the training box.

    .venv/bin/python benches/bench_control_designs.py [--seeds 0 2 4 6 8] [--budget 60]
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np

import koopfast
from koopfast.baselines import fit_dmdc
from koopfast.models import ModelConfig, to_koopman_model
from koopfast.reproduce import LQR_STARTS
from koopfast.train import TrainConfig, train_ensemble

DESIGNS = {"lifted (tuned)": {"design_radius": 0.995}, "linearised": {"design": "linearised"}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--budget", type=float, default=60.0)
    args = parser.parse_args()
    plant = koopfast.Pendulum()
    split = koopfast.generate_dataset().split()
    random_starts = np.random.default_rng(7).uniform(-2, 2, (200, 2))
    rows = []

    def score(name: str, model, **design) -> None:
        lqr = koopfast.design_lqr(model, Q=[40.0, 4.0], R=1.0, u_max=5.0, **design)
        six = koopfast.closed_loop(model, lqr, np.array(LQR_STARTS), 2000, system=plant).settling_time
        many = koopfast.closed_loop(model, lqr, random_starts, 2000, system=plant).settling_time
        rows.append((name, int(np.sum(six <= 4.0)), np.round(six, 2).tolist(), int(np.isfinite(many).sum()), float(np.nanmedian(many))))

    score("DMDc (tuned)", fit_dmdc(split.train), design_radius=0.995)
    for seed in args.seeds:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            net, _ = train_ensemble(ModelConfig(), split.train, split.validation, TrainConfig(time_budget_s=args.budget, seed=seed, progress=False))
        model = to_koopman_model(net, split.train.dt, data=split.train)
        for name, design in DESIGNS.items():
            score(f"RLDK seed {seed}, {name}", model, **design)
    print("\n| model and design | six starts settled within 4 s | settling times (s) | 200 random starts settled | median settling (s) |")
    print("|---|---|---|---|---|")
    for name, within, six, settled, median in rows:
        print(f"| {name} | {within} of 6 | {six} | {settled} | {median:.2f} |")


if __name__ == "__main__":
    main()
