"""How the autoencoder's defaults were chosen, and a check of koopfast's implementation of the
Lusch et al. (2018) objective against a separately written plain one.

Each run trains the deep-Koopman autoencoder for a wall-clock budget on the paper's noisy pendulum
dataset (8000 trajectories, seed 0, the reproduction's split) and scores it on 300 noise-free
*validation* starts (seed 77; the reproduction's test starts are seed 2024): corrected-rollout RMSE
over 2 s and 10 s (u = 0), one-step θ̇ RMSE, pure lifted RMSE over 10 s; and, for koopfast's
runs, what its reconstruction alone costs: the RMSE of x -> dec(enc(x)) on the true states, and
the 2 s RMSE of the exact plant step followed by that reconstruction at every step (the corrected
rollout's error if the latent dynamics were exact).

- ``--configs NAME ...``: runs of `koopfast.learn.train_model` with `TrainConfig.autoencoder`
  changed as named in ``CONFIGS`` (``defaults`` is the shipped setting);
- ``--plain``: `plain_lusch`, the published loss written here with nothing from koopfast.learn
  (encoder/decoder MLPs, K and B as trained parameters, reconstruction + multi-step prediction +
  multi-step latent linearity + L∞, Adam), same data, same budget, same scoring.

    .venv/bin/python benches/bench_autoencoder.py --configs defaults trained-operator --plain [--budget 60]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

import koopfast
from koopfast.evaluate import evaluate, fresh_trajectories
from koopfast.learn import ModelConfig, TrainConfig, to_koopman_model, train_model
from koopfast.study.stages import accuracy_summary

H64 = {"hidden": [64, 64]}
CONFIGS: dict[str, tuple[dict, dict]] = {
    # name: (TrainConfig.autoencoder overrides, ModelConfig overrides)
    "first-try": (
        {"batch_size": 1024, "batches_per_epoch": 5, "validation_trajectories": 400, "dtype": "float64", "lr": 1e-3},
        H64,
    ),  # fmt: skip
    "hidden-64": ({}, H64),
    "hidden-64-trained-operator": ({"operator": "trained"}, H64),
    "hidden-64-horizon-60": ({"horizon": 60}, H64),
    "hidden-64-latent-32": ({}, {**H64, "n_observables": 32}),
    "hidden-64-lr-1e-2": ({"lr": 1e-2}, H64),
    "defaults": ({}, {}),
    "prediction-x10": ({"prediction_weight": 10.0}, {}),
    "linearity-0.1": ({"linearity_weight": 0.1}, {}),
    "horizon-10": ({"horizon": 10, "horizon_start": 2}, {}),
    "no-warmup": ({"warmup_epochs": 0}, {}),
    "corrected-term": ({"corrected_weight": 1.0}, {}),
    "lr-1e-3": ({"lr": 1e-3}, {}),
    "batch-128": ({"batch_size": 128}, {}),
    "trained-operator": ({"operator": "trained"}, {}),
    "reconstruction-x10": ({"reconstruction_weight": 10.0}, {}),
    "reconstruction-x100": ({"reconstruction_weight": 100.0}, {}),
}


def scores(model, system, test) -> dict:
    s = accuracy_summary(evaluate(model, system, test))
    return {
        "2s": s["corrected_2s_u0"],
        "10s": s["corrected_10s_u0"],
        "one_step_theta_dot": s["one_step_theta_dot"],
        "lifted_10s": s["lifted_10s_u0"],
    }


def reconstruction_floor(net, system, test, seconds: float = 2.0) -> dict:
    """The reconstruction's RMSE on the true states (u = 0, bounded starts) and the `seconds` RMSE of
    the exact RK4 step followed by x -> dec(enc(x)) at every step."""
    net = net.double().eval()
    truth = test["truth"]["u=0"]
    bounded = ~np.any(np.abs(truth[..., 0]) > np.pi, axis=1)
    steps = int(round(seconds / 0.01))
    with torch.no_grad():
        recon = lambda x: net.project(net.lift(torch.as_tensor(x))).numpy()  # noqa: E731
        once = recon(truth[bounded, : steps + 1].reshape(-1, 2)) - truth[bounded, : steps + 1].reshape(-1, 2)
        x, errors = truth[bounded, 0], []
        for k in range(steps):
            x = recon(koopfast.simulate(system, x, np.zeros((len(x), 1, 1)), 0.01)[:, 1])
            errors.append(x - truth[bounded, k + 1])
    return {
        "reconstruction": float(np.sqrt(np.mean(once**2))),
        "reconstruction_floor_2s": float(np.sqrt(np.mean(np.square(errors)))),
    }


def run_config(name: str, split, system, test, budget: float, threads: int) -> dict:
    overrides, model_overrides = CONFIGS[name]
    cfg = TrainConfig.autoencoder(time_budget_s=budget, threads=threads, progress=False, **overrides)
    net, result = train_model(ModelConfig(kind="autoencoder", **model_overrides), split.train, split.validation, cfg)
    model = to_koopman_model(net, split.train.dt, data=split.train)
    row = {"config": name, "epochs": len(result.history), "wall_s": result.wall_time_s, **scores(model, system, test)}
    return {**row, **reconstruction_floor(net, system, test)}


def plain_lusch(split, system, test, budget: float, threads: int, seed: int = 0) -> dict:
    """The Lusch et al. loss with control, written from the paper: z = enc(x̃), x̂ = dec(z),
    z_{k+1} = K z_k + B u_k with K, B trained; α₁(L_recon + L_pred) + L_lin + α₂ L_∞ with the
    paper's α₁ = 0.1, α₂ = 1e-7 (on standardised states), S_p = 30 steps, Adam at 1e-3."""
    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    rng = np.random.default_rng(seed)
    x, u = split.train.x, split.train.u
    mean, std = x.reshape(-1, 2).mean(0), x.reshape(-1, 2).std(0)
    xt = torch.tensor((x - mean) / std, dtype=torch.float32)
    ut = torch.tensor(u, dtype=torch.float32)

    def net(sizes):
        layers = []
        for i in range(len(sizes) - 1):
            layers += [torch.nn.Linear(sizes[i], sizes[i + 1])] + ([torch.nn.Tanh()] if i < len(sizes) - 2 else [])
        return torch.nn.Sequential(*layers)

    latent, steps = 16, 30
    enc, dec = net([2, 128, 128, latent]), net([latent, 128, 128, 2])
    K = torch.nn.Linear(latent, latent, bias=False)
    B = torch.nn.Linear(1, latent, bias=False)
    with torch.no_grad():
        K.weight.copy_(torch.eye(latent))
    params = [*enc.parameters(), *dec.parameters(), *K.parameters(), *B.parameters()]
    opt = torch.optim.Adam(params, lr=1e-3)
    t0, epochs = time.perf_counter(), 0
    while time.perf_counter() - t0 < budget:
        traj = rng.integers(0, len(xt), 256)
        start = rng.integers(0, xt.shape[1] - steps, 256)
        idx = start[:, None] + np.arange(steps + 1)
        xw, uw = xt[traj[:, None], idx], ut[traj[:, None], idx[:, :steps]]
        z = enc(xw)
        recon = dec(z)
        zk, preds, lats = z[:, 0], [], []
        for k in range(steps):
            zk = K(zk) + B(uw[:, k])
            lats.append(zk)
            preds.append(dec(zk))
        lat, pred = torch.stack(lats, 1), torch.stack(preds, 1)
        l_recon = ((recon[:, 0] - xw[:, 0]) ** 2).mean()
        l_pred = ((pred - xw[:, 1:]) ** 2).mean()
        l_lin = ((lat - z[:, 1:]) ** 2).mean()
        l_inf = (recon[:, 0] - xw[:, 0]).abs().max() + (pred[:, 0] - xw[:, 1]).abs().max()
        loss = 0.1 * (l_recon + l_pred) + l_lin + 1e-7 * l_inf
        opt.zero_grad()
        loss.backward()
        opt.step()
        epochs += 1

    class Plain:
        """The trained networks as a model `evaluate` can score (corrected and pure lifted rollouts)."""

        dt = split.train.dt

        @torch.no_grad()
        def rollout(self, x0, u, correct=True, **_):
            xs = [np.asarray(x0, float)]
            z = enc(torch.tensor((xs[0] - mean) / std, dtype=torch.float32))
            for k in range(u.shape[1]):
                z = K(z) + B(torch.tensor(u[:, k], dtype=torch.float32))
                xs.append(dec(z).double().numpy() * std + mean)
                if correct:
                    z = enc(torch.tensor((xs[-1] - mean) / std, dtype=torch.float32))
            return np.stack(xs, axis=1)

    return {"config": "plain Lusch et al.", "batches": epochs, "wall_s": time.perf_counter() - t0,
            **scores(Plain(), system, test)}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", nargs="*", default=["defaults"], choices=sorted(CONFIGS))
    parser.add_argument("--plain", action="store_true", help="also run the plain implementation")
    parser.add_argument("--budget", type=float, default=60.0)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    system = koopfast.Pendulum()
    split = koopfast.generate_dataset(system, n_trajectories=8000, seed=0).split(seed=0)
    test = fresh_trajectories(system, n_starts=300, n_steps=1000, seed=77)
    runs = [run_config(name, split, system, test, args.budget, args.threads) for name in args.configs]
    if args.plain:
        runs.append(plain_lusch(split, system, test, args.budget, args.threads))
    for row in runs:
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
