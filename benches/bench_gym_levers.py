"""Levers on RLDK's 0.48 s prediction on MuJoCo's InvertedPendulum-v5, against DMDc.

The data and the two test sets are those of `examples/gym_inverted_pendulum.py`:
- the test split of the example's episodes (random inputs, and feedback plus noise);
- 3000 fresh episodes under random inputs from unseen resets.

Each lever trains the default ensemble (two networks) once and changes one thing:
- the default: 60 s, with the horizon from the data (the median episode);
- a horizon of 40 or 60 steps, where the shorter episodes' windows are masked;
- three times the budget, 180 s.

Prints a markdown table of the 12-step RMSE and its ratio to DMDc's on both sets.

Run:  .venv/bin/python benches/bench_gym_levers.py
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

import gym_inverted_pendulum as example  # noqa: E402

import koopfast  # noqa: E402
import koopfast.gym  # noqa: E402
from koopfast.baselines import fit_dmdc  # noqa: E402

LEVERS = {
    "default (60 s, horizon from the data)": {},
    "horizon 40": {"horizon": 40},
    "horizon 60": {"horizon": 60},
    "180 s": {"time_budget_s": 180.0},
}


def main() -> None:
    from koopfast.learn import ModelConfig, TrainConfig, to_koopman_model, train_model

    plant = koopfast.gym.plant(example.ENV)
    split = example.collect_data(plant, 1000).split(seed=0)
    fresh = koopfast.gym.collect(example.ENV, 3000, seed=50_000)
    steps = int(round(example.PREDICTION_S / plant.env_dt))
    dmdc = fit_dmdc(split.train)
    base = example.prediction_rmse(dmdc, split.test, steps), example.prediction_rmse(dmdc, fresh, steps)
    rows = [("DMDc", "", base)]
    for name, overrides in LEVERS.items():
        cfg = TrainConfig(progress=False, **overrides)
        net, result = train_model(ModelConfig(n_states=4, n_inputs=1), split.train, split.validation, cfg, members=2)
        model = to_koopman_model(net, plant.env_dt, data=split.train)
        errors = example.prediction_rmse(model, split.test, steps), example.prediction_rmse(model, fresh, steps)
        rows.append((f"RLDK, {name}", f"{len(result.history)} epochs, horizon {result.horizon}", errors))
        print(rows[-1], flush=True)
    print("| model | training | test episodes | / DMDc's | fresh random-input episodes | / DMDc's |")
    print("|---|---|---|---|---|---|")
    for name, training, (test_err, fresh_err) in rows:
        print(
            f"| {name} | {training} | {test_err:.4f} | {test_err / base[0]:.2f} | "
            f"{fresh_err:.4f} | {fresh_err / base[1]:.2f} |"
        )


if __name__ == "__main__":
    main()
