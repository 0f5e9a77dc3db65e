"""Where an optimiser step of the default RLDK network goes: one network (2→64→64→16 tanh),
batches of 2048 windows of 60 steps on the paper's pendulum protocol (8000 trajectories).

Each step is split into the parts the trainer runs, timed one after the other:
- drawing the windows (`Trainer._windows`);
- lifting the true states of the least squares' windows (`objectives.lifted_pairs`);
- the per-batch least squares (`fit_koopman`);
- the corrected rollout, 60 steps, each of which re-lifts its prediction;
- the loss's backward pass;
- the Adam step.

The end-of-epoch validation (a fit on the refit sample, then a rollout over the validation
trajectories) is timed too; it is counted once per 3 batches, as an epoch has.

The step is timed under eight settings, each adding one lever to the one before:
- the previous default: a float64 network, ψ(x_eq) evaluated again at each re-lift (what `lift`
  did before `lift_offset`), the least squares' states lifted as one tensor, and validation as a
  torch rollout;
- a float32 network (the least squares stays float64);
- ψ(x_eq) once per rollout;
- the states lifted `LIFT_CHUNK` at a time;
- validation in the Rust engine;
- the corrected rollout computing only the state rows of K z + B u (the re-lift discards the
  others);
- ψ's last layer folded into K's state rows in the corrected rollout (`RLDK.rollout`);
- validation's rollouts in torch (float32) rather than in the engine, the refit sample still lifted
  in the engine: today's default.
A last column adds the least squares on 1024 of the 2048 windows (`TrainConfig(lstsq_windows=1024)`,
not the default: it costs accuracy per step, docs/training.md).

The settings take turns step by step, so a change in the machine's load falls on all of them.
Medians over `--steps` steps after two warm-up steps, with the torch thread count given. The
machine should be otherwise idle; report the ratios, not the seconds.

`--architecture fourier` times the candidate with fixed Fourier features beside the learned
observables (`koopfast.learn.ARCHITECTURES`) instead of the default network.

Run:  .venv/bin/python benches/bench_step_cost.py [--steps 10] [--threads 2] [--architecture single]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import koopfast
from koopfast.learn import ARCHITECTURES, ModelConfig, TrainConfig, build_model, objectives
from koopfast.learn.lstsq import fit_koopman
from koopfast.learn.networks import RLDK, KoopmanNet, to_koopman_model
from koopfast.learn.objectives import fit_windows, lifted_pairs, stability_penalty
from koopfast.learn.trainer import Trainer

PARTS = [
    "windows",
    "lift the least squares' windows",
    "least squares",
    "corrected rollout",
    "backward",
    "Adam",
    "validation / 3",
]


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
    z, uu, z_next, _ = lifted_pairs(model, *fit_windows(cfg, xw, uw, valid))
    t = lap("lift the least squares' windows", t)
    fit = fit_koopman(z, uu, z_next, ridge=cfg.ridge)
    K, B = fit.K.to(trainer.dtype), fit.B.to(trainer.dtype)
    t = lap("least squares", t)
    pred = model.rollout(xw[:, 0], uw, correct=True, K=K, B=B)[:, 1:]
    loss = (((pred - xw[:, 1:]) / model.norm_std) ** 2).mean() + stability_penalty(cfg, fit.K)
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


PREVIOUS = [
    "offset per lift",
    "one tensor",
    "torch validation",
    "all of K",
    "lifted rollout",
    "engine rollouts",
]
# name: (TrainConfig settings, the previous code's parts still in use)
SETTINGS = {
    "previous default": ({"dtype": "float64"}, set(PREVIOUS)),
    "+ float32": ({}, set(PREVIOUS)),
    "+ ψ(x_eq) once": ({}, set(PREVIOUS[1:])),
    "+ lift in pieces": ({}, set(PREVIOUS[2:])),
    "+ Rust validation": ({}, set(PREVIOUS[3:])),
    "+ K's state rows": ({}, set(PREVIOUS[4:])),
    "+ ψ's last layer folded": ({}, set(PREVIOUS[5:])),
    "+ validation rollouts in torch (default)": ({}, set()),
    "+ 1024 windows in the least squares": ({"lstsq_windows": 1024}, set()),
}
DEFAULT = "+ validation rollouts in torch (default)"


class LiftedRollout(RLDK):
    """The corrected rollout before `RLDK.rollout`: it formed each step's lifted state."""

    rollout = KoopmanNet.rollout


class AllOfK(LiftedRollout):
    """The rollout before it advanced only K's state rows: every row of K z + B u at each step."""

    @property
    def n_projected(self) -> int:
        return self.n_lifted


def with_engine_rollouts(trainer: Trainer) -> None:
    """Validation as before it rolled a float32 network out in torch: in the engine, as for float64."""
    validate = trainer._validate

    def validate_in_the_engine():
        trainer.dtype = torch.float64
        try:
            return validate()
        finally:
            trainer.dtype = torch.float32

    trainer._validate = validate_in_the_engine  # type: ignore[method-assign]


def trainer_for(split, settings: dict, previous: set[str], threads: int, architecture: str) -> tuple[Trainer, int]:
    """A trainer of the setting, and the number of states it lifts at a time."""
    candidate = ARCHITECTURES[architecture]
    net = build_model(ModelConfig(**candidate.model), seed=0)
    if "all of K" in previous:
        net.__class__ = AllOfK
    elif "lifted rollout" in previous:
        net.__class__ = LiftedRollout
    if "offset per lift" in previous:  # the lifting before `lift_offset`: ψ(x_eq) at every call
        net.lift = lambda x, offset=None: type(net).lift(net, x)  # type: ignore[method-assign]
    config = TrainConfig(progress=False, threads=threads, **candidate.train, **settings)
    trainer = Trainer(net, split.train, split.validation, config)
    if "torch validation" in previous:
        trainer._engine_form = lambda: None  # type: ignore[method-assign]
    else:  # the trainer runs only RLDK itself in the engine, not the subclasses above
        trainer._engine_form = lambda: to_koopman_model(net, split.train.dt)  # type: ignore[method-assign]
    if "engine rollouts" in previous and "torch validation" not in previous and config.dtype == "float32":
        with_engine_rollouts(trainer)
    return trainer, 10**9 if "one tensor" in previous else objectives.LIFT_CHUNK


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--architecture",
        default="single",
        choices=[name for name, a in ARCHITECTURES.items() if a.members == 1],
        help="the network: a one-network candidate of koopfast.learn.ARCHITECTURES (default: the default network)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    split = koopfast.generate_dataset(seed=0).split(seed=0)
    trainers = {name: trainer_for(split, *spec, args.threads, args.architecture) for name, spec in SETTINGS.items()}
    laps: dict[str, list] = {name: [] for name in SETTINGS}
    for step in range(args.steps + 2):
        for name, (trainer, chunk) in trainers.items():
            objectives.LIFT_CHUNK = chunk
            lap = time_step(trainer)
            if step >= 2:
                laps[name].append(lap)
    rows = {
        name: {
            **{part: float(np.median([lap[part] for lap in got])) for part in PARTS},
            "step": float(np.median([sum(lap.values()) for lap in got])),
        }
        for name, got in laps.items()
    }
    names, first = list(SETTINGS), rows["previous default"]
    print(
        f"{args.architecture}: torch {torch.__version__}, {args.threads} threads, medians over {args.steps} steps (ms)"
    )
    print("| part | " + " | ".join(names) + " | previous / default |")
    print("|---|" + "---|" * (len(names) + 1))
    for part in [*PARTS, "step"]:
        cells = [f"{1e3 * rows[name][part]:.1f}" for name in names]
        print(f"| {part} | " + " | ".join(cells) + f" | {first[part] / rows[DEFAULT][part]:.2f} |")


if __name__ == "__main__":
    main()
