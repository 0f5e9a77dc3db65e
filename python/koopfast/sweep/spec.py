"""Sweep specs: reading and checking them, the example spec, the grid's points and each trial's
settings (see the package docstring for the keys)."""

from __future__ import annotations

import copy
import importlib
import itertools
import json
import os
import sys
from pathlib import Path

from .._core import InvalidInputError
from ..baselines import BASELINES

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
        if sys.version_info >= (3, 11):
            import tomllib
        else:  # the ray extra installs tomli there
            import tomli as tomllib  # type: ignore[import-not-found, unused-ignore]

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
        configs(merged(spec, point), system=None)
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


def merged(spec: dict, point: dict) -> dict:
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


def swept_value(spec: dict, sections: dict, key: str):
    """A trial's value of the swept `key`; for a whole section, the grid's table it took, as "k=v, …"."""
    section, _, field = key.partition(".")
    if field:
        return sections[section][field]
    table = next(t for t in spec["grid"][key] if all(sections[section].get(k) == v for k, v in t.items()))
    return ", ".join(f"{k}={v}" for k, v in table.items())


def configs(sections: dict, system, threads: int | None = None):
    """ModelConfig, TrainConfig of a trial (the dataclasses are checked by construction); None,
    None for a least-squares kind (`koopfast.baselines.BASELINES`)."""
    kind = sections["model"].get("kind", "rldk")
    if kind in BASELINES:
        extra = set(sections["model"]) - {"kind", *BASELINES[kind]}
        if extra:
            raise InvalidInputError(f"spec.model: kind {kind!r} takes only {BASELINES[kind]}, got {sorted(extra)}")
        dictionary = sections["model"].get("dictionary")
        if dictionary is not None and not (isinstance(dictionary, str) and ":" in dictionary):
            raise InvalidInputError(f"spec.model.dictionary: expected 'module:function', got {dictionary!r}")
        return None, None
    from ..learn.config import TrainConfig
    from ..learn.networks import ModelConfig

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
    from ..systems import make_system

    name = spec["system"]
    if ":" not in name:
        return make_system(name, parameters)
    return load_function("spec.system", name)(**parameters)


def load_function(argument: str, name: str):
    """The function that "module:function" names."""
    module, _, function = name.partition(":")
    try:
        return getattr(importlib.import_module(module), function)
    except (ImportError, AttributeError) as exc:
        raise InvalidInputError(f"{argument}: cannot load {name!r}: {exc}") from exc
