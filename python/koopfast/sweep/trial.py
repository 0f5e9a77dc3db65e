"""One trial on a Ray Tune worker: data, training (or a least-squares fit), scores, model file."""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np

from ..baselines import fit_baseline, validation_error
from ..koopman_model import KoopmanModel
from .spec import configs, load_function, make_plant


def run_trial(config: dict) -> None:
    """One trial on a Tune worker; its metrics go to Tune (every epoch, then the final scores)."""
    spec, sections = config["spec"], config["sections"]
    cpus = int(spec["search"]["cpus_per_trial"])
    os.environ["RAYON_NUM_THREADS"] = str(cpus)  # before the Rust core's pool starts in this worker
    from ray import tune

    from ..data import load_dataset
    from ..generate import generate_dataset
    from ..learn import train_model
    from ..learn.networks import to_koopman_model

    system = make_plant(spec, sections["system"])
    data_kw = dict(sections["data"])
    data = load_dataset(data_kw.pop("file")) if "file" in data_kw else generate_dataset(system, **data_kw, threads=cpus)
    split = data.split(seed=int(data_kw.get("seed", 0)))
    model_config, train_config = configs(sections, system, threads=cpus)
    t_start = time.perf_counter()
    if model_config is None:
        model, epochs = _fit(sections["model"], split.train, cpus), 0
        validation = validation_error(model, split.validation, threads=cpus)
    else:

        def report(net, result) -> None:
            tune.report({"epoch": len(result.history), "validation_rmse": float(result.history[-1]["validation_rmse"])})

        members, model_config.members = model_config.members, 1  # an ensemble of single networks
        net, result = train_model(model_config, split.train, split.validation, train_config, members, report)
        model, epochs = to_koopman_model(net, data.dt, data=split.train), len(result.history)
        validation = float(result.history[-1]["validation_rmse"])
    training_s = time.perf_counter() - t_start
    metrics = score(model, system, spec["evaluate"], threads=cpus)
    path = str(Path(tune.get_context().get_trial_dir()) / "model.npz")
    if isinstance(model, KoopmanModel):
        model.save(path)
    else:  # EDMDc on a Python dictionary has no model file
        path = ""
    tune.report({
        **metrics, "epoch": epochs, "validation_rmse": validation, "training_s": training_s,
        "model_file": str(path), "scored": True,
    })  # fmt: skip


def _fit(model_fields: dict, train, threads: int):
    """The least-squares model `model_fields` names (its ``kind`` and fields) on `train`."""
    fields = dict(model_fields)
    kind = fields.pop("kind")
    if "dictionary" in fields:
        fields["dictionary"] = load_function("spec.model.dictionary", fields["dictionary"])
    return fit_baseline(kind, train, threads=threads, **fields)


def score(model, system, evaluate: dict, threads: int | None = None) -> dict:
    """A trained model's scores: corrected and pure lifted RMSE at each horizon, u = 0 and random u
    (the pendulum's bounded starts, with its separatrix misses), one-step RMSE, ρ(K), and the LQR
    design's settled starts and median settling time on the plant."""
    from ..control import design_lqr
    from ..errors import ControlDesignError
    from ..evaluate import evaluate as accuracy
    from ..evaluate import fresh_trajectories
    from ..loops import closed_loop

    horizons = [float(h) for h in evaluate["horizons_s"]]
    test = fresh_trajectories(
        system, n_starts=int(evaluate["test_starts"]), n_steps=int(round(max(horizons) / model.dt)), dt=model.dt,
        seed=int(evaluate["test_seed"]),
    )  # fmt: skip
    res = accuracy(model, system, test, horizons_s=horizons)
    out: dict = {}
    for label, entry in res.inputs.items():
        key = "u0" if label == "u=0" else "urand"
        for mode in ("corrected", "lifted"):
            for h in horizons:
                out[f"{mode}_{h:g}s_{key}"] = res.rmse(label, mode, h)
        if (misses := entry.mode("corrected").separatrix_misses) is not None:
            out[f"separatrix_misses_{key}"] = misses
    assert res.one_step is not None  # asked for by default
    out["one_step"] = res.one_step.pooled
    out["spectral_radius"] = float(np.abs(np.linalg.eigvals(model.K)).max())
    if evaluate["lqr_starts"]:
        design = dict(evaluate["lqr"])
        n_steps = int(round(design.pop("seconds") / model.dt))
        try:
            controller = design_lqr(model, **design)
        except ControlDesignError as exc:
            return {**out, "lqr_settled": 0, "lqr_error": str(exc).splitlines()[0]}
        starts = np.asarray(evaluate["lqr_starts"], dtype=float)
        loop = closed_loop(model, controller, starts, n_steps, system=system, threads=threads, on_diverge="ignore")
        settled = np.isfinite(loop.settling_time)
        out["lqr_settled"] = int(settled.sum())
        out["lqr_median_settling_s"] = float(np.median(loop.settling_time[settled])) if settled.any() else math.nan
    return out
