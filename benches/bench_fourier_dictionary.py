"""Does RLDK gain from a random Fourier dictionary tuned on the user's own data? And what do its
learned observables add to that dictionary?

For each dataset seed (8000 noisy pendulum trajectories, the train/validation split), the random
Fourier feature EDMDc is tuned over the reproduction's grid (50/100/200 features, length scales
0.5/1/2, ridges 1e-8/1e-5) by the data-only validation score, 10-step corrected windows of the
noisy validation trajectories (`tune_edmdc_features`' default, as a user would tune it; the
reproduction tunes on noise-free starts instead). RLDK with fixed Fourier features (the `fourier`
candidate of `koopfast.learn.ARCHITECTURES`: 64×64 tanh, ridge 1e-8, plain least squares) is then
trained with that tuned dictionary and with the candidate's own (100 features, length scale 1),
each with ``--observables`` learned observables, for ``--epochs`` epochs (epoch caps, not
seconds, so the rows do not depend on the machine's load; the candidate makes 2-10 epochs in
60 s). Every model is scored on the reproduction's held-out test (1000 noise-free starts, seed
2024, bounded starts, corrected rollouts, u = 0): 2 s and 10 s RMSE, separatrix misses.

Rows are appended to ``--out`` as JSON lines; a rerun skips the seeds already there (same options).

Run:  .venv/bin/python benches/bench_fourier_dictionary.py [--seeds 0 1 2 3 4] [--epochs 5]
          [--observables 16 4]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from bench_rows import append_row, load_rows


def run(seed: int, epochs: int, observables: list[int]) -> dict:
    import torch

    from koopfast import Pendulum, generate_dataset
    from koopfast.baselines import tune_edmdc_features
    from koopfast.evaluate import evaluate, fresh_trajectories
    from koopfast.learn import ARCHITECTURES, ModelConfig, TrainConfig, to_koopman_model, train_model
    from koopfast.study.stages import accuracy_summary

    torch.set_num_threads(2)
    system = Pendulum()
    split = generate_dataset(system, n_trajectories=8000, seed=seed).split(seed=seed)
    test = fresh_trajectories(system, n_starts=1000, dt=split.train.dt, seed=2024)

    def scores(model) -> dict:
        s = accuracy_summary(evaluate(model, system, test))
        return {"test_2s": s["corrected_2s_u0"], "test_10s": s["corrected_10s_u0"], "misses": s["separatrix_misses_u0"]}

    edmdc, _ = tune_edmdc_features(split.train, split.validation)
    tuned = (edmdc.info["n_features"], edmdc.info["length_scale"])
    rows = [{"model": "EDMDc, tuned on the data", "dictionary": tuned, "ridge": edmdc.info["ridge"], **scores(edmdc)}]
    candidate = ARCHITECTURES["fourier"]
    own = (candidate.model["fourier_features"], candidate.model["fourier_length_scale"])
    cfg = TrainConfig(**{**candidate.train, "time_budget_s": None, "max_epochs": epochs, "progress": False})
    for name, (features, scale) in (("tuned", tuned), ("own", own)):
        for n_obs in observables:
            model_config = ModelConfig(
                **{
                    **candidate.model,
                    "n_observables": n_obs,
                    "fourier_features": features,
                    "fourier_length_scale": scale,
                }
            )
            net, _ = train_model(model_config, split.train, split.validation, cfg)
            rows.append(
                {
                    "model": f"RLDK, {name} dictionary, {n_obs} observables",
                    "dictionary": (features, scale),
                    **scores(to_koopman_model(net, split.train.dt)),
                }
            )
    return {"seed": seed, "epochs": epochs, "observables": observables, "rows": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--epochs", type=int, default=5, help="RLDK's epochs (3 batches of 2048 windows each)")
    parser.add_argument("--observables", type=int, nargs="+", default=[16, 4], help="learned observables to try")
    parser.add_argument("--out", type=Path, default=Path("runs/bench_fourier_dictionary.jsonl"))
    args = parser.parse_args()
    key = lambda r: (r["seed"], r["epochs"], tuple(r["observables"]))  # noqa: E731
    done = {key(r): r for r in load_rows(args.out)}
    results = []
    for seed in args.seeds:
        k = (seed, args.epochs, tuple(args.observables))
        if k not in done:
            done[k] = run(seed, args.epochs, args.observables)
            append_row(args.out, done[k])
            print(f"seed {seed} done", flush=True)
        results.append(done[k])
    print(f"\n{args.epochs} RLDK epochs; test: 1000 starts, corrected RMSE, u = 0")
    print("| seed | model | dictionary (features, length scale) | test 2 s | test 10 s | separatrix misses |")
    print("|---|---|---|---|---|---|")
    for r in results:
        for row in r["rows"]:
            features, scale = row["dictionary"]
            print(
                f"| {r['seed']} | {row['model']} | {features}, {scale:g} | {row['test_2s']:.4f} | "
                f"{row['test_10s']:.3f} | {row['misses']} |"
            )
    print("\n| model | median test 2 s | median test 10 s | median misses |")
    print("|---|---|---|---|")
    for i, row in enumerate(results[0]["rows"]):
        column = lambda m: np.median([r["rows"][i][m] for r in results])  # noqa: E731
        print(f"| {row['model']} | {column('test_2s'):.4f} | {column('test_10s'):.3f} | {column('misses'):g} |")


if __name__ == "__main__":
    main()
