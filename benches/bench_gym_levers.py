"""Levers on RLDK's 0.48 s prediction on MuJoCo's InvertedPendulum-v5, against DMDc.

``--data example`` (the default): the data and the two test sets of
`examples/gym_inverted_pendulum.py`:
- the test split of the example's episodes (random inputs, and feedback plus noise);
- 3000 fresh episodes under random inputs from unseen resets.

``--data random --noise A``: 3000 episodes under random inputs uniform in ±A × the action box
(A = 0.3: the pole falls more slowly, median 10 steps), and 3000 fresh episodes of the same kind.

Each lever trains RLDK once and changes one thing:
- the default ensemble of two networks: 60 s, with the horizon from the data (the median episode),
  and its rollout fit "auto" (the probe decides);
- a horizon of 40 or 60 steps, where the shorter episodes' windows are masked;
- three times the budget, 180 s;
- one network for the whole 60 s;
- one network with 100 fixed random Fourier features beside its learned observables (the
  architecture search's `fourier` candidate);
- the architecture search (`train_architectures`, its "auto" candidates) on the same 60 s;
- one network whose [K B] is trained with it on the multi-step loss (`operator="trained"`)
  instead of fitted per batch by one-step least squares;
- the default ensemble with the final rollout fit of its state rows asked for (`rollout_fit_iterations=30`:
  [K B]'s state rows refitted on 8000 corrected rollouts of the training horizon), or turned off (0).

The tuned random Fourier features are the reference for what a nonlinear model can gain. Prints a
markdown table of the 12-step RMSE and its ratio to DMDc's on both sets.

Run:  .venv/bin/python benches/bench_gym_levers.py [--data random --noise 0.3] [--levers NAME ...] [--rollout-fit N]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

import gym_inverted_pendulum as example  # noqa: E402

import koopfast  # noqa: E402
import koopfast.gym  # noqa: E402
from koopfast.baselines import fit_dmdc, tune_edmdc_features  # noqa: E402
from koopfast.learn import ARCHITECTURES, Architecture  # noqa: E402

# name: the candidate trained (`koopfast.learn.Architecture`), or "search" for `train_architectures`
# over the "auto" candidates on the same budget
_DEFAULT = ARCHITECTURES["ensemble"]
LEVERS: dict[str, Architecture | str] = {
    "default": _DEFAULT,
    "horizon 40": replace(_DEFAULT, train={"horizon": 40}),
    "horizon 60": replace(_DEFAULT, train={"horizon": 60}),
    "180 s": replace(_DEFAULT, train={"time_budget_s": 180.0}),
    "one network": ARCHITECTURES["single"],
    "fixed Fourier features": ARCHITECTURES["fourier"],
    "trained operator": replace(ARCHITECTURES["single"], train={"operator": "trained"}),
    "rollout fit": replace(_DEFAULT, train={"rollout_fit_iterations": 30}),
    "no rollout fit": replace(_DEFAULT, train={"rollout_fit_iterations": 0}),
    "architecture search": "search",
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", choices=["example", "random"], default="example")
    parser.add_argument("--noise", type=float, default=0.3, help="--data random: input amplitude, of the box")
    parser.add_argument("--levers", nargs="+", choices=list(LEVERS), default=list(LEVERS))
    parser.add_argument(
        "--rollout-fit", type=int, default=None, metavar="ITERATIONS",
        help="rollout_fit_iterations for every lever that does not set its own (default: the default, auto)",
    )  # fmt: skip
    args = parser.parse_args()
    from koopfast.learn import ModelConfig, TrainConfig, to_koopman_model, train_architectures, train_model

    plant = koopfast.gym.plant(example.ENV)
    if args.data == "example":
        data = example.collect_data(plant, 1000)
        fresh = koopfast.gym.collect(example.ENV, 3000, seed=50_000)
    else:
        data = koopfast.gym.collect(example.ENV, 3000, noise=args.noise, seed=0)
        fresh = koopfast.gym.collect(example.ENV, 3000, noise=args.noise, seed=50_000)
    split = data.split(seed=0)
    steps = int(round(example.PREDICTION_S / plant.env_dt))
    score = lambda m: (example.prediction_rmse(m, split.test, steps), example.prediction_rmse(m, fresh, steps))  # noqa: E731
    rows = [("DMDc", "", score(fit_dmdc(split.train)))]
    rows.append(("EDMDc, Fourier features (tuned)", "", score(tune_edmdc_features(split.train, split.validation)[0])))
    for name in args.levers:
        lever, base_config = LEVERS[name], ModelConfig(n_states=4, n_inputs=1)
        common = {"progress": False} | (
            {} if args.rollout_fit is None else {"rollout_fit_iterations": args.rollout_fit}
        )
        if lever == "search":
            net, result = train_architectures(base_config, split.train, split.validation, TrainConfig(**common))
            training = f"kept {result.architecture}, {len(result.history)} epochs, horizon {result.horizon}"
        else:
            cfg = TrainConfig(**{**common, **lever.train})
            net, result = train_model(
                replace(base_config, **lever.model), split.train, split.validation, cfg, members=lever.members
            )
            training = f"{len(result.history)} epochs, horizon {result.horizon}"
        model = to_koopman_model(net, plant.env_dt, data=split.train)
        rows.append((f"RLDK, {name}", training, score(model)))
        print(rows[-1], result.rollout_fit, flush=True)
    base = rows[0][2]
    print("| model | training | test episodes | / DMDc's | fresh episodes | / DMDc's |")
    print("|---|---|---|---|---|---|")
    for name, training, (test_err, fresh_err) in rows:
        print(
            f"| {name} | {training} | {test_err:.4f} | {test_err / base[0]:.2f} | "
            f"{fresh_err:.4f} | {fresh_err / base[1]:.2f} |"
        )


if __name__ == "__main__":
    main()
