"""Where an optimiser step of the default RLDK network goes: one network (2→64→64→16 tanh),
batches of 2048 windows of 60 steps on the paper's pendulum protocol (8000 trajectories).

Each step is split into the parts the trainer runs, timed one after the other:
- drawing the windows (`Trainer._windows`);
- lifting the windows' true states (`_pairs`);
- the per-batch least squares (`fit_koopman`);
- the corrected rollout, 60 steps, each of which re-lifts its prediction;
- the loss's backward pass;
- the Adam step.

The end-of-epoch validation (a fit on the refit sample, then a rollout over the validation
trajectories) is timed too; it is counted once per 3 batches, as an epoch has. The step is timed
in float64 and in float32, with the torch thread count given. Medians over `--steps` steps after
two warm-up steps. The machine should be otherwise idle; report the ratios, not the seconds.

Run:  .venv/bin/python benches/bench_step_cost.py [--steps 10] [--threads 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import koopfast
from koopfast.learn import ModelConfig, TrainConfig, build_model
from koopfast.learn.lstsq import fit_koopman
from koopfast.learn.trainer import Trainer, _pairs

PARTS = ["windows", "lift the data", "least squares", "corrected rollout", "backward", "Adam", "validation / 3"]


def time_step(trainer: Trainer) -> dict[str, float]:
    """Seconds of each part of one optimiser step, and of one validation."""
    model, cfg, out = trainer.model, trainer.config, {}

    def lap(name: str, t: float) -> float:
        now = time.perf_counter()
        out[name] = now - t
        return now

    t = time.perf_counter()
    xw, uw, valid = trainer._windows()
    t = lap("windows", t)
    z, uu, z_next, _ = _pairs(model, xw, uw, valid)
    t = lap("lift the data", t)
    fit = fit_koopman(z, uu, z_next, ridge=cfg.ridge)
    K, B = fit.K.to(trainer.dtype), fit.B.to(trainer.dtype)
    t = lap("least squares", t)
    pred = model.rollout(xw[:, 0], uw, correct=True, K=K, B=B)[:, 1:]
    loss = (((pred - xw[:, 1:]) / model.norm_std) ** 2).mean() + trainer._stability(fit.K)
    t = lap("corrected rollout", t)
    trainer.optimiser.zero_grad(set_to_none=True)
    loss.backward()
    t = lap("backward", t)
    trainer.optimiser.step()
    t = lap("Adam", t)
    model.eval()
    trainer._validate()
    model.train()
    out["validation / 3"] = (time.perf_counter() - t) / cfg.batches_per_epoch
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    split = koopfast.generate_dataset(seed=0).split(seed=0)
    rows = {}
    for dtype in ("float64", "float32"):
        net = build_model(ModelConfig(), seed=0)
        cfg = TrainConfig(progress=False, dtype=dtype, threads=args.threads)
        trainer = Trainer(net, split.train, split.validation, cfg)
        laps = [time_step(trainer) for _ in range(args.steps + 2)][2:]
        rows[dtype] = {part: float(np.median([lap[part] for lap in laps])) for part in PARTS}
        rows[dtype]["step"] = float(np.median([sum(lap.values()) for lap in laps]))
    print(f"torch {torch.__version__}, {args.threads} threads, medians over {args.steps} steps (ms)")
    print("| part | float64 | share | float32 | float64 / float32 |")
    print("|---|---|---|---|---|")
    for part in [*PARTS, "step"]:
        a, b = rows["float64"][part], rows["float32"][part]
        share = a / rows["float64"]["step"]
        print(f"| {part} | {1e3 * a:.1f} | {100 * share:.0f} % | {1e3 * b:.1f} | {a / b:.2f} |")


if __name__ == "__main__":
    main()
