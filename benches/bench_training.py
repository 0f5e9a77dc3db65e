"""Train RLDK and the autoencoder baseline on the paper's noisy pendulum dataset with equal time
budgets, fit DMDc, and report the accuracy targets of the training issue on 100 fresh noise-free
test starts. Prints a markdown table; writes the model files into --out.

"exact dictionary" is least squares on the pendulum's exact model structure (the noise floor of
the data, see bench_noise_floor.py).

Run:  .venv/bin/python benches/bench_training.py [--budget 60] [--out runs/training] [--seeds 0 1 2] [--no-autoencoder] [--members 2] [--set horizon=60]

With several seeds, RLDK is trained once per seed (weights and batch order), showing the spread;
its seed-s ensemble uses seeds s, s + 1, … for its members.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np
import torch

import koopfast
from koopfast.baselines import fit_dmdc, fit_edmdc, pendulum_dictionary
from koopfast.learn import DEFAULT_MEMBERS, ModelConfig, TrainConfig, to_koopman_model, train_model
from koopfast.study.evaluate import evaluate, fresh_trajectories


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--budget", type=float, default=60.0, help="training seconds per model")
    parser.add_argument("--out", default="runs/training")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="RLDK seeds (the autoencoder uses the first)")
    parser.add_argument("--no-autoencoder", action="store_true")
    parser.add_argument(
        "--members",
        type=int,
        help="RLDK networks trained by train_ensemble, sharing the "
        f"budget (default {DEFAULT_MEMBERS}; 1: a single network)",
        default=DEFAULT_MEMBERS,
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=JSON",
        help="a TrainConfig override, e.g. --set horizon=60 (repeatable)",
    )
    args = parser.parse_args()
    overrides = {}
    for item in args.set:
        field, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--set expects FIELD=JSON, got {item!r}")
        overrides[field] = json.loads(value)
    torch.set_num_threads(args.threads)
    out = Path(args.out)

    system = koopfast.Pendulum()
    data = koopfast.generate_dataset(system)
    split = data.split(seed=0)
    print(
        f"dataset: {data.n_trajectories} trajectories, train/validation/test "
        f"{len(split.train)}/{len(split.validation)}/{len(split.test)}; peak RSS {peak_rss_mib():.0f} MiB"
    )
    test = fresh_trajectories(system, n_starts=100, n_steps=1000, seed=2024)

    models, rows = {}, {}
    t0 = time.perf_counter()
    models["DMDc"] = fit_dmdc(split.train)
    rows["DMDc"] = {"train_s": time.perf_counter() - t0}
    # The noise floor of this dataset: least squares on the pendulum's exact model structure.
    t0 = time.perf_counter()
    models["exact dictionary"] = fit_edmdc(split.train, dictionary=pendulum_dictionary)
    rows["exact dictionary"] = {"train_s": time.perf_counter() - t0}
    runs = {(f"RLDK, seed {s}" if len(args.seeds) > 1 else "RLDK"): (ModelConfig(), s) for s in args.seeds}
    if not args.no_autoencoder:
        runs["autoencoder"] = (ModelConfig(kind="autoencoder"), args.seeds[0])
    for name, (cfg, seed) in runs.items():
        train_cfg = TrainConfig(time_budget_s=args.budget, seed=seed, **overrides)
        net, result = train_model(
            cfg, split.train, split.validation, train_cfg, members=args.members if cfg.kind == "rldk" else 1
        )
        model = to_koopman_model(net, data.dt, {"train_config": train_cfg.to_dict()})
        model.save(out / f"{name.lower().replace(', ', '_').replace(' ', '')}.npz")
        models[name] = model
        rows[name] = {
            "train_s": result.wall_time_s,
            "epochs": len(result.history),
            "stop": result.stop_reason,
            "cond": result.condition_number,
            "peak_rss_mib": peak_rss_mib(),
        }
        print(
            f"{name}: {len(result.history)} epochs in {result.wall_time_s:.1f} s ({result.stop_reason}); "
            f"cond(G) {result.condition_number:.2e}; peak RSS {peak_rss_mib():.0f} MiB"
        )

    results = {name: evaluate(m, system, test) for name, m in models.items()}
    out.mkdir(parents=True, exist_ok=True)
    (out / "evaluation.json").write_text(json.dumps({"results": results, "training": rows}, indent=1))
    first = next(iter(results.values()))["inputs"]
    counts = {k: (v["n_bounded"], v["n_over_the_top"]) for k, v in first.items()}
    print(
        f"\n100 fresh starts x0 ~ U(-2, 2)^2, noise-free truth, 10 s; RMSE over the bounded trajectories (bounded/over-the-top: {counts})\n"
    )
    print(
        "| model | train time | 10 s corrected, u = 0 | 10 s corrected, u random | 10 s lifted, u = "
        "0 | 10 s lifted, u random | 2 s corrected, u = 0 | one-step θ / θ̇ RMSE | max abs eig K |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name, res in results.items():
        get = lambda mode, inp, h="10s": res["inputs"][inp][mode]["bounded"][h]["pooled"]  # noqa: E731
        eig = np.abs(np.linalg.eigvals(models[name].K)).max()
        one = res["one_step"]
        print(
            f"| {name} | {rows[name]['train_s']:.1f} s | "
            f"{get('corrected', 'u=0'):.4f} | {get('corrected', 'u~U(-1,1)'):.4f} | "
            f"{get('lifted', 'u=0'):.4g} | {get('lifted', 'u~U(-1,1)'):.4g} | {get('corrected', 'u=0', '2s'):.4f} | "
            f"{one['theta']:.2e} / {one['theta_dot']:.2e} | {eig:.4f} |"
        )


if __name__ == "__main__":
    main()
