"""Sweeps of training runs on Ray Tune: `sweep(spec, out)` and ``koopfast sweep SPEC``.

A spec (TOML or JSON, or the same as a dict) names the plant, the data, the model and training
settings, what is swept and how trials are scored (docs/sweeps.md has every key):

- ``system``: a built-in name (with ``system_parameters``) or ``"module:function"`` returning a
  `System` (your own plant, a `PythonSystem`);
- ``[data]``: `generate_dataset` keywords (``seed``, ``n_trajectories``, ``process_noise_var``, …)
  or ``file``, a dataset file; ``[model]``: `ModelConfig` fields; ``[train]``: `TrainConfig` fields
  (``time_budget_s`` is each trial's training budget); ``model.members`` RLDK networks are
  trained by `train_ensemble` and merged;
- ``[grid]``: ``"section.field" = [values]``, every combination, or ``section = [tables]``, each
  table's fields put in that section together (e.g. model kinds with their own fields);
  ``[random]``: ``"section.field" = {uniform | loguniform = [low, high]} or {choice = [...]}``,
  drawn ``[search].samples`` times;
- ``[search]``: ``samples``, ``algorithm = "optuna"`` (draw the ``[random]`` table by Optuna's TPE
  sampler, which learns from the finished trials' metric, instead of independently; needs the
  ``optuna`` package), ``scheduler = "asha"`` (stop bad trials early on the validation RMSE
  reported every epoch), ``metric`` and ``mode`` (what "best" is: default the corrected u = 0
  RMSE at the longest horizon, "min"),
  ``cpus_per_trial``;
- ``[evaluate]``: ``test_starts``, ``test_seed``, ``horizons_s``, and ``lqr_starts`` with the
  ``[evaluate.lqr]`` design (`design_lqr` keywords and ``seconds``).

Each trial: data → train (torch and the Rust core pinned to its CPU share) → evaluate (corrected
and pure lifted errors, one-step error, ρ(K), LQR settling on the plant) → model file. Results go to
``out``: ``results.csv`` (a row per trial, failed ones with their error), ``best_model.npz``,
``report.md`` (median and range over the last grid field, e.g. the seeds, for each combination of
the others) and ``sweep.png``; Tune's own state lives in ``out/tune`` so that a sweep interrupted
(Ctrl-C, a lost machine) resumes with ``resume=True`` without rerunning finished trials. A trial
that raises, or whose worker process dies, is recorded as failed and the sweep goes on.
"""

from __future__ import annotations

import copy
import csv
import importlib
import importlib.util
import io
import itertools
import json
import math
import os
import time
from pathlib import Path
from unittest import mock

import numpy as np

from ._core import InvalidInputError
from ._io import atomic_write
from ._ray import require_ray, start_ray
from .baselines import fit_dmdc, fit_edmdc, fit_edmdc_features, validation_error

SECTIONS = ("data", "model", "train")
# What a grid or random key may name: these, and "system" (the plant's parameters).
SWEPT = ("system", *SECTIONS)
DEFAULT_EVALUATE = {"test_starts": 200, "test_seed": 2024, "horizons_s": [2.0, 10.0], "lqr_starts": []}
DEFAULT_LQR = {"Q": [40.0, 4.0], "u_max": 5.0, "design": "linearised", "seconds": 10.0}
TOP_KEYS = {"name", "system", "system_parameters", *SECTIONS, "grid", "random", "search", "evaluate"}


# `koopfast sweep --write-example PATH`: a small spec to start from (a few seconds per trial).
EXAMPLE_SPEC = """\
name = "example"
system = "pendulum"            # or "my_module:make_plant", returning your own System

[data]                         # generate_dataset keywords, or file = "my_data.npz"
n_trajectories = 200
n_steps = 60
seed = 0

[model]                        # ModelConfig fields, or kind = "dmdc" / "fourier" / "rbf"
hidden = [16]
n_observables = 4

[train]                        # TrainConfig fields; time_budget_s per trial
max_epochs = 3
horizon = 5
batch_size = 32
batches_per_epoch = 3
time_budget_s = 30.0
validation_trajectories = 20
refit_trajectories = 50

[grid]                         # every combination is a trial
"train.seed" = [0, 1]

[search]
cpus_per_trial = 1

[evaluate]
test_starts = 20
horizons_s = [1.0, 2.0]
lqr_starts = [[1.0, 0.0], [-0.5, 0.5]]
"""


def load_spec(path: str | os.PathLike) -> dict:
    """A sweep spec from a TOML (.toml) or JSON file, checked (`check_spec`)."""
    path = Path(path)
    if not path.is_file():
        raise InvalidInputError(f"spec: no such file {str(path)!r}")
    text = path.read_text()
    if path.suffix == ".toml":
        import tomllib

        try:
            spec = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise InvalidInputError(f"spec: {path} is not valid TOML: {exc}") from exc
    else:
        try:
            spec = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InvalidInputError(f"spec: {path} is not valid JSON: {exc}") from exc
    return check_spec(spec, base=path.parent)


def check_spec(spec: dict, base: Path | None = None) -> dict:
    """The spec with defaults filled in and dataset files made absolute (relative to `base`, the
    spec file's folder, else the working directory: trials run in their own folders);
    `InvalidInputError` naming the first bad key."""
    if not isinstance(spec, dict):
        raise InvalidInputError(f"spec: expected a table of settings, got {type(spec).__name__}")
    unknown = set(spec) - TOP_KEYS
    if unknown:
        raise InvalidInputError(f"spec: unknown key(s) {sorted(unknown)}; expected some of {sorted(TOP_KEYS)}")
    if "system" not in spec:
        raise InvalidInputError("spec.system: missing (a built-in name such as 'pendulum', or 'module:function')")
    spec = copy.deepcopy(spec)
    for section in (*SECTIONS, "grid", "random", "search", "evaluate", "system_parameters"):
        if not isinstance(spec.setdefault(section, {}), dict):
            raise InvalidInputError(f"spec.{section}: expected a table")
    absolute = lambda f: str((base or Path.cwd()) / Path(f).expanduser())  # noqa: E731
    if "file" in spec["data"]:
        spec["data"]["file"] = absolute(spec["data"]["file"])
    if isinstance(spec["grid"].get("data.file"), list):
        spec["grid"]["data.file"] = [absolute(f) for f in spec["grid"]["data.file"]]
    spec["evaluate"] = {**DEFAULT_EVALUATE, **spec["evaluate"]}
    spec["evaluate"]["lqr"] = {**DEFAULT_LQR, **spec["evaluate"].get("lqr", {})}
    search = spec["search"]
    search.setdefault("samples", 1)
    horizons = spec["evaluate"]["horizons_s"]
    if (
        not isinstance(horizons, list)
        or not horizons
        or not all(isinstance(h, (int, float)) and h > 0 for h in horizons)
    ):
        raise InvalidInputError(f"spec.evaluate.horizons_s: expected a list of seconds > 0, got {horizons!r}")
    search.setdefault("metric", f"corrected_{max(horizons):g}s_u0")
    if search["metric"] not in metric_names(spec["evaluate"]):
        raise InvalidInputError(
            f"spec.search.metric: {search['metric']!r} is not a score of this evaluation; "
            f"expected one of {metric_names(spec['evaluate'])}"
        )
    search.setdefault("mode", "min")
    if search["mode"] not in ("min", "max"):
        raise InvalidInputError(f"spec.search.mode: expected 'min' or 'max', got {search['mode']!r}")
    search.setdefault("cpus_per_trial", 1)
    search.setdefault("scheduler", None)
    if search["scheduler"] not in (None, "asha"):
        raise InvalidInputError(f"spec.search.scheduler: expected 'asha' or none, got {search['scheduler']!r}")
    search.setdefault("algorithm", "random")
    search.setdefault("seed", 0)
    if isinstance(search["seed"], bool) or not isinstance(search["seed"], int) or search["seed"] < 0:
        raise InvalidInputError(f"spec.search.seed: expected an integer >= 0, got {search['seed']!r}")
    if search["algorithm"] not in ("random", "optuna"):
        raise InvalidInputError(f"spec.search.algorithm: expected 'random' or 'optuna', got {search['algorithm']!r}")
    if search["algorithm"] == "optuna" and (spec["grid"] or not spec["random"]):
        raise InvalidInputError(
            "spec.search.algorithm: 'optuna' draws the [random] table and takes no [grid] "
            "(a grid's values can go in [random] as {choice = [...]})"
        )
    for table in ("grid", "random"):
        for key, values in spec[table].items():
            section, _, field = key.partition(".")
            if table == "grid" and key in SECTIONS:
                if not isinstance(values, list) or not values or not all(isinstance(v, dict) for v in values):
                    raise InvalidInputError(f"spec.grid.{key}: expected a non-empty list of tables of {key} fields")
                also = [k for k in (*spec["grid"], *spec["random"]) if k.startswith(f"{key}.")]
                if also:
                    raise InvalidInputError(f"spec.grid.{key}: sweeps the whole section, so {also} cannot sweep it too")
                continue
            if section not in SWEPT or not field:
                raise InvalidInputError(
                    f"spec.{table}: key {key!r} must be 'system.PARAMETER', 'data.FIELD', 'model.FIELD', 'train.FIELD'"
                    + (" (or in the grid 'data', 'model' or 'train' with a list of tables)" if table == "grid" else "")
                )
            if table == "grid" and (not isinstance(values, list) or not values):
                raise InvalidInputError(f"spec.grid.{key}: expected a non-empty list of values")
            if table == "random" and not (isinstance(values, dict) and len(values) == 1 and
                                          next(iter(values)) in ("uniform", "loguniform", "choice")):  # fmt: skip
                raise InvalidInputError(
                    f"spec.random.{key}: expected {{uniform|loguniform = [low, high]}} or {{choice = [...]}}"
                )
    # Build every grid point's configs once here, so a bad field fails before Ray starts.
    for point in grid_points(spec):
        _configs(_merged(spec, point), system=None)
    return spec


def metric_names(evaluate: dict) -> list[str]:
    """The numeric scores a trial reports with the evaluation `evaluate` (see `score`)."""
    names = [
        f"{mode}_{h:g}s_{u}"
        for mode in ("corrected", "lifted")
        for u in ("u0", "urand")
        for h in evaluate["horizons_s"]
    ]
    names += ["separatrix_misses_u0", "separatrix_misses_urand", "one_step", "spectral_radius", "validation_rmse"]
    return names + (["lqr_settled", "lqr_median_settling_s"] if evaluate.get("lqr_starts") else [])


def grid_points(spec: dict) -> list[dict]:
    """Every combination of the grid, as {"section.field": value} (and {"section": table})."""
    keys = list(spec["grid"])
    return [dict(zip(keys, values)) for values in itertools.product(*(spec["grid"][k] for k in keys))]


def _merged(spec: dict, point: dict) -> dict:
    """The spec's sections with a trial's swept values put in."""
    out = {section: dict(spec[section]) for section in SECTIONS}
    out["system"] = dict(spec["system_parameters"])
    for key, value in point.items():
        section, _, field = key.partition(".")
        if field:
            out[section][field] = value
        else:
            out[section].update(value)
    return out


def _swept_value(spec: dict, sections: dict, key: str):
    """A trial's value of the swept `key`; for a whole section, the grid's table it took, as "k=v, …"."""
    section, _, field = key.partition(".")
    if field:
        return sections[section][field]
    table = next(t for t in spec["grid"][key] if all(sections[section].get(k) == v for k, v in t.items()))
    return ", ".join(f"{k}={v}" for k, v in table.items())


# Model kinds fitted by least squares instead of trained, with the model fields they take.
# "edmdc": monomials up to `degree`, or `dictionary`, a "module:function" of the state (e.g.
# "koopfast.baselines:pendulum_dictionary", the pendulum's exact structure: the noise floor).
FITTED = {"dmdc": ("ridge",), "fourier": ("n_features", "length_scale", "ridge"),
          "rbf": ("n_features", "length_scale", "ridge"), "edmdc": ("degree", "dictionary", "ridge")}  # fmt: skip


def _configs(sections: dict, system, threads: int | None = None):
    """ModelConfig, TrainConfig of a trial (the dataclasses are checked by construction); None,
    None for a fitted kind (`FITTED`)."""
    kind = sections["model"].get("kind", "rldk")
    if kind in FITTED:
        extra = set(sections["model"]) - {"kind", *FITTED[kind]}
        if extra:
            raise InvalidInputError(f"spec.model: kind {kind!r} takes only {FITTED[kind]}, got {sorted(extra)}")
        dictionary = sections["model"].get("dictionary")
        if dictionary is not None and not (isinstance(dictionary, str) and ":" in dictionary):
            raise InvalidInputError(f"spec.model.dictionary: expected 'module:function', got {dictionary!r}")
        return None, None
    from .learn.config import TrainConfig
    from .learn.networks import ModelConfig

    n_states, n_inputs = (system.n_states, system.n_inputs) if system is not None else (2, 1)
    try:
        model = ModelConfig(**{"n_states": n_states, "n_inputs": n_inputs, **sections["model"]})
        train = TrainConfig.for_kind(model.kind, **{**sections["train"], "progress": False, "threads": threads})
    except TypeError as exc:
        raise InvalidInputError(f"spec: {exc}") from exc
    return model, train


def make_plant(spec: dict, parameters: dict):
    """The spec's system with `parameters`: a built-in by name, or the `System` that
    "module:function" returns (the module importable on every Ray node)."""
    from .systems import make_system

    name = spec["system"]
    if ":" not in name:
        return make_system(name, parameters)
    return _load("spec.system", name)(**parameters)


def _load(argument: str, name: str):
    """The function that "module:function" names."""
    module, _, function = name.partition(":")
    try:
        return getattr(importlib.import_module(module), function)
    except (ImportError, AttributeError) as exc:
        raise InvalidInputError(f"{argument}: cannot load {name!r}: {exc}") from exc


def _trial(config: dict) -> None:
    """One trial on a Tune worker; its metrics go to Tune (every epoch, then the final scores)."""
    spec, sections = config["spec"], config["sections"]
    cpus = int(spec["search"]["cpus_per_trial"])
    os.environ["RAYON_NUM_THREADS"] = str(cpus)  # before the Rust core's pool starts in this worker
    from ray import tune

    from .data import load_dataset
    from .generate import generate_dataset
    from .learn import train_model
    from .learn.networks import to_koopman_model

    system = make_plant(spec, sections["system"])
    data_kw = dict(sections["data"])
    data = load_dataset(data_kw.pop("file")) if "file" in data_kw else generate_dataset(system, **data_kw, threads=cpus)
    split = data.split(seed=int(data_kw.get("seed", 0)))
    model_config, train_config = _configs(sections, system, threads=cpus)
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
    path = Path(tune.get_context().get_trial_dir()) / "model.npz"
    if hasattr(model, "save"):
        model.save(path)
    else:  # EDMDc on a Python dictionary has no model file
        path = ""
    tune.report({
        **metrics, "epoch": epochs, "validation_rmse": validation, "training_s": training_s,
        "model_file": str(path), "scored": True,
    })  # fmt: skip


def _fit(model_fields: dict, train, threads: int):
    """A least-squares model of a `FITTED` kind on `train`."""
    fields = dict(model_fields)
    kind = fields.pop("kind")
    if kind == "dmdc":
        return fit_dmdc(train, **fields)
    if kind == "edmdc":
        if "dictionary" in fields:
            fields["dictionary"] = _load("spec.model.dictionary", fields["dictionary"])
        return fit_edmdc(train, **fields)
    return fit_edmdc_features(train, kind, **fields, threads=threads)


def score(model, system, evaluate: dict, threads: int | None = None) -> dict:
    """A trained model's scores: corrected and pure lifted RMSE at each horizon, u = 0 and random u
    (the pendulum's bounded starts, with its separatrix misses), one-step RMSE, ρ(K), and the LQR
    design's settled starts and median settling time on the plant."""
    from .control import design_lqr
    from .errors import ControlDesignError
    from .loops import closed_loop
    from .study.evaluate import evaluate as accuracy
    from .study.evaluate import fresh_trajectories

    horizons = [float(h) for h in evaluate["horizons_s"]]
    test = fresh_trajectories(
        system, n_starts=int(evaluate["test_starts"]), n_steps=int(round(max(horizons) / model.dt)), dt=model.dt,
        seed=int(evaluate["test_seed"]),
    )  # fmt: skip
    res = accuracy(model, system, test, horizons_s=horizons)
    out: dict = {}
    for label, entry in res["inputs"].items():
        key = "u0" if label == "u=0" else "urand"
        for mode in ("corrected", "lifted"):
            for h in horizons:
                out[f"{mode}_{h:g}s_{key}"] = entry[mode]["bounded"][f"{h:g}s"]["pooled"]
        if "separatrix_misses" in entry["corrected"]:
            out[f"separatrix_misses_{key}"] = entry["corrected"]["separatrix_misses"]
    out["one_step"] = res["one_step"]["pooled"]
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


def _param_space(spec: dict, tune) -> dict:
    sections = _merged(spec, {})
    for key, values in spec["grid"].items():
        section, _, field = key.partition(".")
        if field:
            sections[section][field] = tune.grid_search(values)
        else:
            sections[section] = tune.grid_search([{**sections[section], **table} for table in values])
    for key, dist in spec["random"].items():
        section, _, field = key.partition(".")
        ((kind, args),) = dist.items()
        sections[section][field] = tune.choice(args) if kind == "choice" else getattr(tune, kind)(*args)
    return {"spec": spec, "sections": sections}


def sweep(spec, out, *, address: str | None = None, resume: bool = False, asha: bool | None = None) -> list[dict]:
    """Run the sweep `spec` (a file path or a dict) into the folder `out` (see the module
    docstring); returns the rows of results.csv. `address` (or ``RAY_ADDRESS``): an existing Ray
    cluster; none starts a local Ray on this machine's cores. `asha` overrides the spec's scheduler."""
    spec = load_spec(spec) if isinstance(spec, (str, os.PathLike)) else check_spec(spec)
    if asha is not None:
        spec["search"]["scheduler"] = "asha" if asha else None
    require_ray("sweep")
    if spec["search"]["algorithm"] == "optuna" and importlib.util.find_spec("optuna") is None:
        raise InvalidInputError("spec.search.algorithm: 'optuna' needs optuna, not installed: pip install optuna")
    from ray import tune

    out = Path(out).absolute()
    state = out / "tune"
    if state.exists() and not resume:
        raise InvalidInputError(f"out: {out} already holds a sweep; resume it, or choose another folder")
    if resume and not tune.Tuner.can_restore(str(state)):
        raise InvalidInputError(f"out: {out} holds no sweep to resume")
    out.mkdir(parents=True, exist_ok=True)
    start_ray("sweep", address)
    trainable = tune.with_resources(_trial, {"cpu": int(spec["search"]["cpus_per_trial"])})
    param_space = _param_space(spec, tune)
    if resume:
        tuner = tune.Tuner.restore(
            str(state), trainable, resume_errored=False, restart_errored=False, param_space=param_space
        )
    else:
        scheduler = None
        if spec["search"]["scheduler"] == "asha":
            from ray.tune.schedulers import ASHAScheduler

            # Rungs at 2, 8, 32, … reports (epochs); no trial is cut for reaching max_t, so every
            # survivor ends with its scores.
            scheduler = ASHAScheduler(metric="validation_rmse", mode="min", max_t=10**9, grace_period=2)
        tuner = tune.Tuner(
            trainable,
            param_space=param_space,
            # Reused worker processes: a fresh one per trial costs seconds of start-up and imports.
            tune_config=tune.TuneConfig(
                num_samples=int(spec["search"]["samples"]),
                scheduler=scheduler,
                search_alg=_search_algorithm(spec),
                reuse_actors=True,
            ),
            run_config=tune.RunConfig(
                name="tune", storage_path=str(out), failure_config=tune.FailureConfig(max_failures=0), verbose=1
            ),
        )
    # Tune checks every report for the searcher's metric; ours carry it only in the final one.
    lenient = {"TUNE_DISABLE_STRICT_METRIC_CHECKING": "1"} if spec["search"]["algorithm"] == "optuna" else {}
    with mock.patch.dict(os.environ, lenient):
        rows = [_row(spec, result) for result in tuner.fit()]
    write_results(spec, rows, out)
    return rows


def _search_algorithm(spec: dict):
    """Tune's searcher, seeded by ``search.seed``: grid and independent random draws, or Optuna's
    TPE on the spec's metric, fed only the final scored reports (the epochs' reports carry the
    validation RMSE, not the metric)."""
    search = spec["search"]
    if search["algorithm"] == "random":
        from ray.tune.search import BasicVariantGenerator

        return BasicVariantGenerator(random_state=int(search["seed"]))
    from ray.tune.search.optuna import OptunaSearch

    class FinalScores(OptunaSearch):
        def on_trial_result(self, trial_id: str, result: dict) -> None:
            if self.metric in result:
                super().on_trial_result(trial_id, result)

    return FinalScores(metric=search["metric"], mode=search["mode"], seed=int(search["seed"]))


def _row(spec: dict, result) -> dict:
    """A results.csv row of a Tune result: the swept values, status, scores, error."""
    sections = result.config["sections"]
    swept = {key: _swept_value(spec, sections, key) for key in (*spec["grid"], *spec["random"])}
    metrics = result.metrics or {}
    # "unfinished": no scores yet, because the sweep was interrupted (--resume runs it) or, with
    # ASHA, because the scheduler stopped it.
    status = "failed" if result.error is not None else "ok" if metrics.get("scored") else "unfinished"
    kept = {
        k: v for k, v in metrics.items() if k in METRIC_KEYS or k.startswith(("corrected_", "lifted_", "separatrix_"))
    }
    error = "" if result.error is None else (str(result.error).strip().splitlines() or [""])[-1][:300]
    return {"trial": Path(result.path).name, "status": status, **swept, **kept, "error": error}


METRIC_KEYS = ("epoch", "validation_rmse", "one_step", "spectral_radius", "lqr_settled", "lqr_median_settling_s",
               "lqr_error", "training_s", "model_file")  # fmt: skip


def write_results(spec: dict, rows: list[dict], out: Path) -> None:
    """results.csv, best_model.npz (the finished trial with the lowest spec metric), report.md and
    sweep.png (the metric against the first swept field, median and range over the rest)."""
    columns = list(dict.fromkeys(k for row in rows for k in row))

    table = io.StringIO(newline="")
    writer = csv.DictWriter(table, fieldnames=columns)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write(out / "results.csv", lambda f: f.write(table.getvalue().encode()))
    metric = spec["search"]["metric"]
    done = [r for r in rows if r["status"] == "ok" and isinstance(r.get(metric), (int, float))]
    pick = min if spec["search"]["mode"] == "min" else max
    best = pick(done, key=lambda r: r[metric]) if done else None
    if best is not None and best["model_file"]:
        atomic_write(out / "best_model.npz", lambda f: f.write(Path(best["model_file"]).read_bytes()))
    swept = [*spec["grid"], *spec["random"]]
    lines = [f"# Sweep {spec.get('name', '')}".rstrip(), "",
             f"{len(rows)} trials: " + ", ".join(f"{n} {s}" for s, n in _counts(rows).items()) + ".", ""]  # fmt: skip
    if best is not None:
        where = "its model is best_model.npz" if best["model_file"] else "a fitted dictionary, it has no model file"
        lines += [f"Best by {metric}: trial {best['trial']} ({', '.join(f'{k} = {best[k]}' for k in swept)}), "
                  f"{metric} = {best[metric]:.4g}; {where}.", ""]  # fmt: skip
    if done:
        lines += _table(spec, done, metric)
        if swept and _figure(spec, done, metric, out / "sweep.png"):
            lines += ["", "![sweep](sweep.png)"]
    failed = [r for r in rows if r["status"] == "failed"]
    if failed:
        lines += ["", "Failed trials:", *(f"- {r['trial']}: {r['error']}" for r in failed)]
    atomic_write(out / "report.md", lambda f: f.write(("\n".join(lines) + "\n").encode()))


def _table(spec: dict, rows: list[dict], metric: str) -> list[str]:
    """The report's table: a row per combination of the grid fields but the last, each score's
    median [min, max] over the last (e.g. the seeds) and over random draws."""
    grid = list(spec["grid"])
    by, over = grid[:-1], grid[-1:] + list(spec["random"])
    scores = [metric] + [
        k for k in metric_names(spec["evaluate"])
        if k != metric and k.startswith(("corrected_", "separatrix_misses_")) and any(k in r for r in rows)
    ]  # fmt: skip
    longest = f"{max(spec['evaluate']['horizons_s']):g}s"
    scores += [k for k in (f"lifted_{longest}_u0", "lqr_settled") if k != metric and any(k in r for r in rows)]
    groups: dict = {}
    for r in rows:
        groups.setdefault(tuple(json.dumps(r[k]) for k in by), []).append(r)
    spread = f"median [min, max] over {', '.join(over)}" if over else "the one trial"
    lines = [f"Each score: {spread}.", "", "| " + " | ".join([*by, "trials", *scores]) + " |",
             "|" + "---|" * (len(by) + 1 + len(scores))]  # fmt: skip
    for key, got in groups.items():
        cells = [str(json.loads(v)) for v in key] + [str(len(got))]
        for score_name in scores:
            values = [r[score_name] for r in got if isinstance(r.get(score_name), (int, float))]
            values = [v for v in values if math.isfinite(v)]
            cells.append(f"{np.median(values):.4g} [{min(values):.4g}, {max(values):.4g}]" if values else "–")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _counts(rows: list[dict]) -> dict:
    counts: dict = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    return counts


def _by_value(rows: list[dict], key: str, metric: str) -> list[tuple]:
    """(value, the metric of the rows with it) for each value of `key`: numbers in order, other
    values in the order of the trials (the grid's)."""
    values = list(dict.fromkeys(json.dumps(r[key]) for r in rows))
    if all(isinstance(json.loads(v), (int, float)) for v in values):
        values.sort(key=json.loads)
    return [(v, [r[metric] for r in rows if json.dumps(r[key]) == v]) for v in values]


def _figure(spec: dict, rows: list[dict], metric: str, path: Path) -> bool:
    """The metric against the first swept field: a line per combination of the grid fields between
    the first and the last, the median and range over the rest at each value; False without
    matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    swept = [*spec["grid"], *spec["random"]]
    key, between = swept[0], list(spec["grid"])[1:-1]
    ticks = [v for v, _ in _by_value(rows, key, metric)]
    series: dict = {}
    for r in rows:
        series.setdefault(", ".join(str(r[k]) for k in between), []).append(r)
    fig, ax = plt.subplots(figsize=(6, 4))
    for n, (label, members) in enumerate(series.items()):
        groups = _by_value(members, key, metric)
        xs = np.array([ticks.index(v) for v, _ in groups]) + 0.08 * (n - (len(series) - 1) / 2)
        med = np.array([np.median(g) for _, g in groups])
        lo, hi = med - np.array([min(g) for _, g in groups]), np.array([max(g) for _, g in groups]) - med
        ax.errorbar(xs, med, yerr=[lo, hi], fmt="o-", capsize=4, label=label or None)
    values = [r[metric] for r in rows if isinstance(r[metric], (int, float)) and r[metric] > 0]
    if values and max(values) > 20 * min(values):
        ax.set_yscale("log")
    ax.set_xticks(np.arange(len(ticks)), [str(json.loads(v)) for v in ticks])
    ax.set_xlabel(key)
    ax.set_ylabel(f"{metric} (median, range)")
    if len(series) > 1:
        ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, dpi=120, format="png"))
    plt.close(fig)
    return True
