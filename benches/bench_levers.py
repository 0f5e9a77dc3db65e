"""Levers on RLDK's 10 s error against the tuned random-feature EDMDc, on the paper's protocol.

Each lever changes one thing of RLDK (one network, 64-64 tanh, 16 observables, H = 60) and is
trained on dataset seeds 0–4 of the paper's protocol (8000 noisy trajectories, the train split),
44 epochs (what one network made in the 60 s of the reproduction), one torch thread per run, so a
row does not depend on the machine's load. [K B] is then fitted by least squares on every training
pair, once with the training's ridge and once with the ridge (relative to the Gram matrix's mean
diagonal) that scores best on 300 noise-free validation starts, the dictionaries' selection
(`koopfast.study.stages.validation_starts`). The corrected rollout is scored on the reproduction's
1000 test starts (seed 2024, noise-free truth, bounded starts): 10 s RMSE with u = 0 and random u,
the separatrix misses (bounded starts the model sends over the top), the 10 s RMSE without them,
and the 2 s RMSE. The trained networks are kept in runs/bench_levers/.

The lever "fixed Fourier features beside ψ" lifts with Φ(x) = [x; ψ(x̃); cos(W x̃ + b)], 100 random
Fourier features of length scale 1 (the tuned dictionary's choice on seed 0) next to the learned
ones; it runs in torch here, not in the Rust engine.

The reference rows (`REFERENCES`) are least-squares models fitted on the same train splits and
scored the same way: the tuned dictionaries' settings and the exact structure (the noise floor).

``--lifted`` takes the kept networks through the refit that follows training in `koopfast.learn`
(ρ(K) ≤ 0.999 on the observable rows; the state rows, all that a corrected rollout reads, stay the
least squares) and scores their pure lifted rollouts in the Rust engine.

Rows are appended to ``--out`` as JSON lines, and a rerun skips the (lever, seed) pairs already
there, so an interrupted run loses at most the runs in flight. Prints a markdown table.

Run:  .venv/bin/python benches/bench_levers.py [--levers NAME …] [--seeds 0 1 2 3 4] [--jobs 2]
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
from pathlib import Path

import numpy as np
from bench_rows import append_row, load_rows

from koopfast.evaluate import capped, fresh_trajectories

LEVERS: dict[str, dict] = {
    "default (one network)": {},
    "float64 network (the previous default)": {"dtype": "float64"},
    "512 windows in the least squares": {"lstsq_windows": 512},
    "1024 windows in the least squares": {"lstsq_windows": 1024},
    "horizon 10": {"horizon": 10},
    "horizon 120": {"horizon": 120, "batch_size": 1024},
    "4 observables": {"n_observables": 4},
    "paper size (8×6 SELU, 2 observables, 89 epochs)": {
        "hidden": [6] * 8,
        "activation": "selu",
        "n_observables": 2,
        "epochs": 89,
    },
    "fixed Fourier features beside ψ": {"fourier": 100, "ridge": 1e-8},
    "noise-free data (diagnostic)": {"process_noise_var": 0.0},
}
# The refit's ridges tried on 300 noise-free validation starts (the dictionaries' selection), relative.
RIDGES = (1e-8, 1e-7, 1e-6, 1e-5, 1e-4)
NETS = Path("runs/bench_levers")
TRAIN_DEFAULT_RIDGE = 1e-9  # TrainConfig's, which the refit after training uses
# Least-squares models fitted on the same train splits and scored the same way: the dictionaries with
# the hyper-parameters the reproduction's tuning chose on seed 0, and the exact structure.
REFERENCES = {
    "EDMDc, Fourier features (100, length scale 1, ridge 1e-8)": ("fourier", 100, 1.0, 1e-8),
    "EDMDc, RBF (200, length scale 2, ridge 1e-5)": ("rbf", 200, 2.0, 1e-5),
    "exact structure, least squares (the noise floor)": None,
}
MODEL_KEYS = ("hidden", "activation", "n_observables")
TRAIN_KEYS = ("horizon", "batch_size", "ridge", "dtype", "lstsq_windows")


def run(lever: str, seed: int, epochs: int | None = None) -> dict:
    """One lever on one dataset seed: train, refit, score (see the module docstring)."""
    import torch

    from koopfast import Pendulum, generate_dataset
    from koopfast.learn import ModelConfig, TrainConfig
    from koopfast.learn.networks import RLDK
    from koopfast.learn.trainer import Trainer
    from koopfast.study.stages import validation_starts

    torch.set_num_threads(1)
    spec = LEVERS[lever]

    class WithFourierFeatures(RLDK):
        """RLDK with k fixed random Fourier features of the normalised state after ψ."""

        def __init__(self, config: ModelConfig, k: int):
            self.k_fixed = k
            super().__init__(config)
            g = torch.Generator().manual_seed(1000 + seed)
            self.register_buffer("W", torch.randn(k, config.n_states, generator=g, dtype=torch.float64))
            self.register_buffer("b", torch.rand(k, generator=g, dtype=torch.float64) * 2 * math.pi)

        @property
        def n_lifted(self) -> int:
            return self.config.n_states + self.n_observables + self.k_fixed

        def lift(self, x: torch.Tensor, offset: torch.Tensor | None = None) -> torch.Tensor:
            features = lambda v: torch.cos(self.normalise(v) @ self.W.T + self.b)  # noqa: E731
            return torch.cat([super().lift(x, offset), features(x) - features(self.x_eq[None, :])], dim=-1)

    system = Pendulum()
    data = generate_dataset(
        system, n_trajectories=8000, seed=seed, process_noise_var=spec.get("process_noise_var", 1e-3)
    )
    split = data.split(seed=seed)
    test = fresh_trajectories(system, n_starts=1000, dt=data.dt, seed=2024)
    model_config = ModelConfig(**{k: spec[k] for k in MODEL_KEYS if k in spec})
    torch.manual_seed(0)
    net = WithFourierFeatures(model_config, spec.get("fourier", 0))
    train_config = TrainConfig(
        max_epochs=epochs or spec.get("epochs", 44), time_budget_s=None, threads=1, progress=False, seed=0,
        **{k: spec[k] for k in TRAIN_KEYS if k in spec},
    )  # fmt: skip
    result = Trainer(net, split.train, split.validation, train_config, final_refit=False).fit()
    ridges = [train_config.ridge, *RIDGES]
    validation = validation_starts(system, 300, data.dt)
    with torch.no_grad():
        tr = split.train
        z = net.lift(torch.from_numpy(tr.x_flat))
        s, k = (torch.from_numpy(v) for v in tr.pair_indices())
        w = torch.cat([z[s], torch.from_numpy(tr.u_flat)[k]], 1)
        gram, rhs = w.T @ w / len(s), w.T @ z[s + 1] / len(s)
        # The training's own ridge is absolute (RLDK's refit); the grid's, like the dictionaries',
        # is relative to the Gram matrix's mean diagonal.
        scales = [gram.diagonal().mean() if spec.get("fourier") else 1.0] + [gram.diagonal().mean()] * len(RIDGES)
        fits = [
            torch.linalg.solve(gram + r * c * torch.eye(len(gram), dtype=gram.dtype), rhs)
            for r, c in zip(ridges, scales)
        ]
        scores = [_validation_rmse(net, theta, validation) for theta in fits]
        chosen = int(np.argmin(scores))
        row: dict = {"lever": lever, "seed": seed, "epochs": len(result.history), "chosen_ridge": ridges[chosen]}
        for suffix, theta in (("", fits[0]), ("_tuned", fits[chosen])):
            _set_operator(net, theta)
            _score(row, suffix, test, lambda x0, u: _corrected(net, x0, u))
        _set_operator(net, fits[0])
        NETS.mkdir(parents=True, exist_ok=True)
        torch.save(net.state_dict(), NETS / _net_file(lever, seed))
    return row


def _score(row: dict, suffix: str, test: dict, predict) -> None:
    """The row's scores of the corrected rollouts `predict(x0, u)` on `test`."""
    for label, u in test["u"].items():
        key = ("u0" if label == "u=0" else "urand") + suffix
        truth = test["truth"][label]
        pred = predict(test["x0"], u)
        bounded = ~np.any(np.abs(truth[..., 0]) > np.pi, axis=1)
        missed = np.any(~(np.abs(pred[bounded, :, 0]) <= np.pi), axis=1)
        err = capped(pred - truth[:, 1:])[bounded]
        row[f"10s_{key}"] = float(np.sqrt(np.mean(err**2)))
        row[f"2s_{key}"] = float(np.sqrt(np.mean(err[:, :200] ** 2)))
        row[f"misses_{key}"] = int(missed.sum())
        row[f"rest_{key}"] = float(np.sqrt(np.mean(err[~missed] ** 2)))


def reference(name: str, seed: int) -> dict:
    """A `REFERENCES` model fitted on dataset `seed`'s train split and scored like the levers."""
    from koopfast import Pendulum, generate_dataset
    from koopfast.baselines import fit_edmdc, fit_edmdc_features, pendulum_dictionary

    system = Pendulum()
    split = generate_dataset(system, n_trajectories=8000, seed=seed, threads=1).split(seed=seed)
    test = fresh_trajectories(system, n_starts=1000, dt=split.train.dt, seed=2024)
    settings = REFERENCES[name]
    if settings is None:
        model = fit_edmdc(split.train, dictionary=pendulum_dictionary)
    else:
        model = fit_edmdc_features(split.train, *settings, seed=0, threads=1)
    row: dict = {"lever": name, "seed": seed, "epochs": 0}
    _score(row, "", test, lambda x0, u: model.rollout(x0, u, threads=1, on_diverge="ignore")[:, 1:])
    return row


def _set_operator(net, theta) -> None:
    net.K.copy_(theta.T[:, : net.n_lifted])
    net.B.copy_(theta.T[:, net.n_lifted :])


def _corrected(net, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The corrected rollout (states after each step) in torch."""
    import torch

    x, uu, xs = torch.from_numpy(x0), torch.from_numpy(u), []
    for step in range(u.shape[1]):
        x = net.project(net.step(net.lift(x), uu[:, step]))
        xs.append(x)
    return torch.stack(xs, 1).numpy()


def _validation_rmse(net, theta, validation) -> float:
    """`koopfast.baselines.validation_error` of the model with [K B] = θᵀ: the corrected rollout's
    RMSE over the whole validation trajectories, states scaled by σ."""
    _set_operator(net, theta)
    x = validation.x
    pred = _corrected(net, x[:, 0], validation.u)
    err = ((pred - x[:, 1:]) / net.norm_std.numpy()) ** 2
    return float(np.sqrt(err.mean())) if np.all(np.isfinite(err)) else float("inf")


def lifted(lever: str, seed: int) -> dict:
    """A kept network (not the fixed-feature lever, which has no engine form) refitted as
    `koopfast.learn` refits after training, ρ(K) ≤ 0.999 on the observable rows, and scored by
    `evaluate` in the Rust engine: its corrected 10 s error (the bench's, the state rows being the
    same least squares) and its pure lifted 10 s error, u = 0."""
    import torch

    from koopfast import Pendulum, generate_dataset
    from koopfast.evaluate import evaluate
    from koopfast.learn import ModelConfig
    from koopfast.learn.networks import RLDK, to_koopman_model
    from koopfast.learn.refit import refit
    from koopfast.study.stages import accuracy_summary

    torch.set_num_threads(1)
    spec = LEVERS[lever]
    net = RLDK(ModelConfig(**{k: spec[k] for k in MODEL_KEYS if k in spec}))
    state = torch.load(NETS / _net_file(lever, seed))
    net.load_state_dict({k: v for k, v in state.items() if k not in ("W", "b")})
    system = Pendulum()
    split = generate_dataset(system, n_trajectories=8000, seed=seed, threads=1).split(seed=seed)
    refit(net, split.train, ridge=TRAIN_DEFAULT_RIDGE, radius=0.999)
    summary = accuracy_summary(
        evaluate(
            to_koopman_model(net, split.train.dt),
            system,
            fresh_trajectories(system, n_starts=1000, dt=split.train.dt, seed=2024),
        )
    )
    return {"lever": lever, "seed": seed, "corrected_10s_u0": summary["corrected_10s_u0"],
            "lifted_10s_u0": summary["lifted_10s_u0"], "spectral_radius": float(torch.linalg.eigvals(net.K).abs().max())}  # fmt: skip


def _net_file(lever: str, seed: int) -> str:
    return f"{lever}-{seed}.pt".replace(" ", "_").replace("/", "_")


def _run(job: tuple[str, int, int | None]) -> dict:
    return reference(*job[:2]) if job[0] in REFERENCES else run(*job)


def table(rows: list[dict], levers: list[str]) -> str:
    def spread(values: list[float], spec: str) -> str:
        return f"{np.median(values):{spec}} [{min(values):{spec}}, {max(values):{spec}}]"

    lines = [
        "| lever (refit ridge) | seeds | 10 s, u = 0 | 10 s, random u | separatrix misses, u = 0 | 10 s without the misses, u = 0 | 2 s, u = 0 |",
        "|---|---|---|---|---|---|---|",
    ]
    for lever in levers:
        got = [r for r in rows if r["lever"] == lever]
        variants = (
            [("", "its own")]
            if lever in REFERENCES
            else [("", "training's"), ("_tuned", "chosen on validation starts")]
        )
        for suffix, ridge in variants if got else []:
            cols = [spread([r[k + suffix] for r in got], spec) for k, spec in
                    (("10s_u0", ".3f"), ("10s_urand", ".3f"), ("misses_u0", ".0f"), ("rest_u0", ".3f"), ("2s_u0", ".4f"))]  # fmt: skip
            lines.append(f"| {lever} ({ridge}) | {len(got)} | " + " | ".join(cols) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--levers", nargs="+", default=[*LEVERS, *REFERENCES], choices=[*LEVERS, *REFERENCES], metavar="NAME"
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="dataset seeds")
    parser.add_argument("--jobs", type=int, default=2, help="runs at a time (one torch thread each)")
    parser.add_argument("--epochs", type=int, help="epochs of every lever (default: each lever's own)")
    parser.add_argument(
        "--lifted", action="store_true", help="refit the kept networks with the stable refit; pure lifted errors"
    )
    parser.add_argument("--out", type=Path, default=Path("runs/bench_levers.jsonl"), help="rows, appended")
    args = parser.parse_args()
    if args.lifted:
        print("| lever | seed | 10 s corrected, u = 0 | 10 s pure lifted, u = 0 | ρ(K) |\n|---|---|---|---|---|")
        for lever in args.levers:
            for seed in args.seeds if lever in LEVERS and "fourier" not in LEVERS[lever] else []:
                if (NETS / _net_file(lever, seed)).exists():
                    r = lifted(lever, seed)
                    print(f"| {lever} | {seed} | {r['corrected_10s_u0']:.3f} | {r['lifted_10s_u0']:.3g} | {r['spectral_radius']:.4f} |", flush=True)  # fmt: skip
        return
    done = load_rows(args.out)
    seen = {(r["lever"], r["seed"]) for r in done}
    jobs = [(lever, seed, args.epochs) for lever in args.levers for seed in args.seeds if (lever, seed) not in seen]
    with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
        for row in pool.imap_unordered(_run, jobs):
            append_row(args.out, row)
            done.append(row)
            print(f"{row['lever']}, seed {row['seed']}: 10 s u = 0 {row['10s_u0']:.3f}", flush=True)
    print(table([r for r in done if r["seed"] in args.seeds], args.levers))


if __name__ == "__main__":
    main()
