"""The default model (`koopfast.learn.train_default`) on plants no test or other bench uses, as a
user would bring them: in physical units, with inputs on other scales than the states, stiff or
with several steady states, or open-loop unstable and known only from episodes under feedback.

Plants (each a numpy right-hand side run by `koopfast.simulate` through a `PythonSystem`, with
measurement noise of 1e-3 of each state's spread):
- ``cstr``: an exothermic CSTR (first-order A → B, Arrhenius rate; a cold and an ignited steady
  state), C_A in mol/L near 0.5 and T in K near 350, the coolant temperature in K as the input;
  time in minutes; stiff where it ignites, so its simulator takes 100 RK4 steps per sample;
- ``thermal``: three rooms in a row with radiative and conductive losses to 0 °C outside,
  temperatures in °C, two heaters in W (0–3000) as the inputs; dt = 60 s;
- ``power``: a synchronous machine on an infinite bus with flux decay (rotor angle in rad, speed
  deviation in rad/s, E'_q in pu), the field voltage in pu as the input;
- ``bioreactor``: a chemostat with substrate-inhibited Monod growth (two steady states), biomass
  and substrate in g/L, the dilution rate in 1/h (about 0.1) as the input;
- ``chain``: four masses in a row on cubic springs, eight states, a force on the last;
- ``cartpole-feedback``: a cart-pole kept upright by an LQR on its linearisation with noise on the
  input, short ragged episodes (40–120 steps): open-loop unstable, known only from data under feedback.

Contenders, fitted on the same training split:
- "default": `train_default` with `--budget` seconds;
- "DMDc";
- "expert": the best on the validation split (the training's validation score) of random Fourier
  features, Gaussian RBFs and thin-plate splines with `EXPERT_FEATURES` features, length scales
  `EXPERT_LENGTH_SCALES` (not the thin-plate's) and ridges `EXPERT_RIDGES`.

Scores: corrected rollouts of the plant's horizon from every 5th state of the test split, RMSE
with each state scaled by the training data's σ. The default's record says which candidate it kept,
which networks it left out and why, and how many non-finite batches its training recovered from.
One torch thread per run; rows are appended to `--out` as JSON lines and a rerun skips what is there.
Run:  OMP_NUM_THREADS=1 .venv/bin/python benches/bench_default_plants.py [--plants cstr thermal ...]
          [--seeds 0] [--budget 60]
"""

from __future__ import annotations

import argparse
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from bench_rows import append_row, load_rows

EXPERT_FEATURES = 400
EXPERT_LENGTH_SCALES = (0.1, 0.3, 1.0, 3.0, 10.0)
EXPERT_RIDGES = (1e-8, 1e-5, 1e-2)


@dataclass(frozen=True)
class Plant:
    """A bench plant: its right-hand side, sizes, step, names, starts and inputs (per trajectory:
    `levels` input levels, each held `hold` steps), episode lengths and scoring horizon."""

    rhs: object
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    dt: float
    x_low: tuple[float, ...]
    x_high: tuple[float, ...]
    u_low: tuple[float, ...]
    u_high: tuple[float, ...]
    hold: int
    steps: int
    horizon: int
    trajectories: int = 600
    substeps: int = 1  # RK4 steps per sample: the plant's own simulator step where it is stiff


def substep_rk4(rhs, substeps: int):
    """A simulator step of `substeps` classical RK4 steps (a `PythonSystem`'s ``step``)."""

    def step(x, u, dt):
        h = dt / substeps
        for _ in range(substeps):
            k1 = rhs(x, u)
            k2 = rhs(x + 0.5 * h * k1, u)
            k3 = rhs(x + 0.5 * h * k2, u)
            k4 = rhs(x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    return step


def cstr(x, u):
    """Exothermic CSTR (Seborg et al.'s parameters): C_A [mol/L], T [K]; coolant T_c [K]; per minute."""
    ca, t, tc = x[:, 0], x[:, 1], u[:, 0]
    rate = 7.2e10 * np.exp(-8750.0 / t) * ca
    dca = (1.0 - ca) - rate  # q/V = 1 per minute, feed 1 mol/L
    dt = (350.0 - t) + 5e4 / (1000.0 * 0.239) * rate + 5e4 / (100.0 * 1000.0 * 0.239) * (tc - t)
    return np.stack([dca, dt], axis=1)


def thermal(x, u):
    """Three rooms in a row [°C]; heaters in the first and last [W]; per second."""
    capacity = np.array([2e6, 3e6, 2e6])
    kelvin, outside = x + 273.15, 273.15
    loss = np.array([80.0, 60.0, 80.0]) * x + 1e-6 * (kelvin**4 - outside**4)
    flow = np.zeros_like(x)
    for i, j in ((0, 1), (1, 2)):
        q = 50.0 * (x[:, i] - x[:, j])
        flow[:, i] -= q
        flow[:, j] += q
    heat = np.stack([u[:, 0], np.zeros(len(x)), u[:, 1]], axis=1)
    return (heat - loss + flow) / capacity


def power(x, u):
    """Machine on an infinite bus with flux decay: δ [rad], ω [rad/s], E'_q [pu]; field voltage [pu]."""
    delta, omega, e = x[:, 0], x[:, 1], x[:, 2]
    x_line, xd, xd1, h, damping, t_d0, omega_s = 0.5, 1.8, 0.3, 5.0, 10.0, 8.0, 2 * np.pi * 60
    p_e = e * np.sin(delta) / (xd1 + x_line)
    domega = omega_s / (2 * h) * (0.8 - p_e - damping * omega / omega_s)
    de = (u[:, 0] - e * (xd + x_line) / (xd1 + x_line) + (xd - xd1) * np.cos(delta) / (xd1 + x_line)) / t_d0
    return np.stack([omega, domega, de], axis=1)


def bioreactor(x, u):
    """Chemostat with substrate inhibition: biomass, substrate [g/L]; dilution [1/h]; per hour."""
    biomass, substrate, dilution = x[:, 0], np.maximum(x[:, 1], 0.0), u[:, 0]
    growth = 0.53 * substrate / (0.12 + substrate + 0.4545 * substrate**2)
    return np.stack([(growth - dilution) * biomass, dilution * (4.0 - substrate) - growth * biomass / 0.4], axis=1)


def chain(x, u):
    """Four unit masses on cubic springs from a wall: positions, then velocities; force on the last."""
    q, v = x[:, :4], x[:, 4:]
    stretch = np.diff(np.concatenate([np.zeros((len(x), 1)), q], axis=1), axis=1)  # spring i pulls mass i
    spring = stretch + 0.5 * stretch**3
    force = -spring - 0.05 * v
    force[:, :-1] += spring[:, 1:]
    force[:, -1] += u[:, 0]
    return np.concatenate([v, force], axis=1)


def cartpole(x, u):
    """Cart-pole, pole upright at θ = 0: p, θ, ṗ, θ̇; force on the cart [N]."""
    cart, pole, half_length, g = 1.0, 0.1, 0.5, 9.81
    theta, dtheta, force = x[:, 1], x[:, 3], u[:, 0]
    s, c = np.sin(theta), np.cos(theta)
    total = cart + pole
    temp = (force + pole * half_length * dtheta**2 * s) / total
    ddtheta = (g * s - c * temp) / (half_length * (4.0 / 3.0 - pole * c**2 / total))
    ddp = temp - pole * half_length * ddtheta * c / total
    return np.stack([x[:, 2], dtheta, ddp, ddtheta], axis=1)


PLANTS = {
    "cstr": Plant(cstr, ("C_A", "T"), ("T_c",), 0.05, (0.3, 335.0), (0.9, 365.0), (295.0,), (305.0,), 10, 100, 20,
                  substeps=100),
    "thermal": Plant(
        thermal, ("T1", "T2", "T3"), ("P1", "P3"), 60.0, (10.0,) * 3, (30.0,) * 3, (0.0, 0.0), (3e3, 3e3), 30, 200, 30
    ),
    "power": Plant(power, ("delta", "omega", "E_q"), ("E_fd",), 0.01, (0.3, -2, 0.9), (1.2, 2, 1.3), (1.5,), (3.0,), 50, 300, 100),
    "bioreactor": Plant(bioreactor, ("X", "S"), ("D",), 0.1, (0.5, 0.05), (2.0, 3.5), (0.1,), (0.4,), 15, 150, 20),
    "chain": Plant(chain, tuple(f"q{i}" for i in range(4)) + tuple(f"v{i}" for i in range(4)), ("F",), 0.05,
                   (-0.5,) * 8, (0.5,) * 8, (-1.0,), (1.0,), 10, 200, 40),
    "cartpole-feedback": Plant(cartpole, ("p", "theta", "dp", "dtheta"), ("F",), 0.02, (-0.5, -0.2, -0.3, -0.3),
                               (0.5, 0.2, 0.3, 0.3), (-1.0,), (1.0,), 5, 120, 25, trajectories=1000),
}  # fmt: skip


def upright_gain(dt: float) -> np.ndarray:
    """An LQR gain of the cart-pole's linearisation at the upright (central differences)."""
    import scipy.linalg

    eps, x0, u0 = 1e-6, np.zeros((1, 4)), np.zeros((1, 1))
    a = np.stack([(cartpole(x0 + eps * e, u0) - cartpole(x0 - eps * e, u0))[0] / (2 * eps) for e in np.eye(4)], 1)
    b = ((cartpole(x0, u0 + eps) - cartpole(x0, u0 - eps))[0] / (2 * eps))[:, None]
    p = scipy.linalg.solve_continuous_are(a, b, np.diag([1.0, 10.0, 1.0, 1.0]), np.eye(1))
    return b.T @ p


def plant_data(name: str, seed: int):
    """`name`'s dataset: random starts and held random inputs (the cart-pole's: its LQR plus them)."""
    import koopfast

    plant = PLANTS[name]
    rng = np.random.default_rng(seed)
    n, m, count = len(plant.states), len(plant.inputs), plant.trajectories
    step = substep_rk4(plant.rhs, plant.substeps) if plant.substeps > 1 else None
    system = koopfast.PythonSystem(
        plant.rhs, n, m, name=name, step=step, state_names=list(plant.states), input_names=list(plant.inputs)
    )
    x0 = rng.uniform(plant.x_low, plant.x_high, (count, n))
    levels = rng.uniform(plant.u_low, plant.u_high, (count, -(-plant.steps // plant.hold), m))
    u = np.repeat(levels, plant.hold, axis=1)[:, : plant.steps]
    spread = np.asarray(plant.x_high) - np.asarray(plant.x_low)
    noise = (1e-3 * spread) ** 2
    if name != "cartpole-feedback":
        x = koopfast.simulate(system, x0, u, plant.dt, measurement_noise_var=noise, seed=seed)
        return koopfast.Dataset(x, u, plant.dt, system=system)
    gain = upright_gain(plant.dt)
    xs, applied = [x0], []
    for k in range(plant.steps):  # the loop under feedback: u = −G x + the held excitation
        uk = u[:, k] - xs[-1] @ gain.T
        applied.append(uk)
        xs.append(koopfast.simulate(system, xs[-1], uk[:, None], plant.dt, seed=seed + k)[:, 1])
    x, u = np.stack(xs, 1), np.stack(applied, 1)
    x = x + rng.normal(0.0, np.sqrt(noise), x.shape)
    lengths = rng.integers(40, plant.steps + 1, count)
    return koopfast.Dataset.from_trajectories(
        [x[i, : k + 1] for i, k in enumerate(lengths)], [u[i, :k] for i, k in enumerate(lengths)], plant.dt,
        system=system,
    )  # fmt: skip


def expert(split, seed: int) -> tuple:
    """The expert's dictionary: the best of the grid on the validation split, and its settings."""
    from koopfast.baselines import tune_edmdc_features

    best = None
    for features in ("fourier", "rbf", "thinplate"):
        scales = (1.0,) if features == "thinplate" else EXPERT_LENGTH_SCALES
        model, rows = tune_edmdc_features(
            split.train, split.validation, features, (EXPERT_FEATURES,), scales, EXPERT_RIDGES, seed=seed, threads=1
        )
        row = min(rows, key=lambda r: r["validation_rmse"])
        if best is None or row["validation_rmse"] < best[1]["validation_rmse"]:
            best = (model, {**row, "features": features})
    assert best is not None
    return best


def run(name: str, seed: int, budget: float) -> dict:
    import torch

    from koopfast.baselines import fit_dmdc
    from koopfast.errors import TrainingWarning
    from koopfast.learn import TrainConfig, train_default
    from koopfast.validation import validation_windows, window_rmse

    torch.set_num_threads(1)
    plant = PLANTS[name]
    data = plant_data(name, seed)
    split = data.split(seed=seed)
    models, seconds = {}, {}
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        models["default"], result = train_default(
            split.train, split.validation, TrainConfig(time_budget_s=budget, progress=False, threads=1, seed=seed)
        )
    seconds["default"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    models["DMDc"] = fit_dmdc(split.train)
    seconds["DMDc"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    models["expert"], settings = expert(split, seed)
    seconds["expert"] = time.perf_counter() - t0
    x, u = validation_windows(split.test, len(split.test), plant.horizon, plant.horizon)
    std = split.train.x_flat.std(axis=0)
    scale = np.where(std > 0, std, 1.0)
    scores = {k: window_rmse(model, x, u, 1, scale=scale) for k, model in models.items()}
    return {
        "plant": name,
        "seed": seed,
        "budget": budget,
        "scores": scores,
        "seconds": seconds,
        "kept": result.kept,
        "candidates": {r["name"]: r["validation_score"] for r in result.candidates},
        "left_out": {r["name"]: r["settings"]["not_made"] for r in result.candidates if "not_made" in r["settings"]},
        "recoveries": sum("recovered" in str(w.message) for w in caught if issubclass(w.category, TrainingWarning)),
        "expert": settings,
        "horizon_s": plant.horizon * plant.dt,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--plants", nargs="+", choices=list(PLANTS), default=list(PLANTS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--budget", type=float, default=60.0, help="the default's seconds")
    ap.add_argument("--out", type=Path, default=Path("runs/bench_default_plants.jsonl"))
    args = ap.parse_args()
    done = {(r["plant"], r["seed"], r["budget"]): r for r in load_rows(args.out)}
    rows = []
    for name in args.plants:
        for seed in args.seeds:
            key = (name, seed, args.budget)
            if key not in done:
                done[key] = run(name, seed, args.budget)
                append_row(args.out, done[key])
                print(f"{name} seed {seed} done: kept {done[key]['kept']}", flush=True)
            rows.append(done[key])
    print("\n| plant | seed | horizon | default | DMDc | expert (pick) | default / DMDc | default / expert | kept |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        s, e = r["scores"], r["expert"]
        pick = f"{e['features']}, ℓ {e['length_scale']:g}, ridge {e['ridge']:g}"
        print(
            f"| {r['plant']} | {r['seed']} | {r['horizon_s']:g} | {s['default']:.4g} | {s['DMDc']:.4g} | "
            f"{s['expert']:.4g} ({pick}) | {s['default'] / s['DMDc']:.2f} | {s['default'] / s['expert']:.2f} | "
            f"{r['kept']} |"
        )
    for r in rows:
        if r["left_out"] or r["recoveries"]:
            print(f"{r['plant']} seed {r['seed']}: {r['recoveries']} recoveries; left out: {r['left_out']}")


if __name__ == "__main__":
    main()
