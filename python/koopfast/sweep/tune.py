"""Running a sweep on Ray Tune: the parameter space, the searcher and scheduler, resuming."""

from __future__ import annotations

import contextlib
import importlib.util
import os
from collections.abc import Iterator
from pathlib import Path

from .._core import InvalidInputError
from .._ray import require_ray, start_ray
from .report import row, write_results
from .spec import check_spec, load_spec, merged
from .trial import run_trial


@contextlib.contextmanager
def _environment(variables: dict[str, str]) -> Iterator[None]:
    """`variables` set in ``os.environ`` for the block, the previous values restored after it."""
    before = {k: os.environ.get(k) for k in variables}
    os.environ.update(variables)
    try:
        yield
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _param_space(spec: dict, tune) -> dict:
    sections = merged(spec, {})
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
    trainable = tune.with_resources(run_trial, {"cpu": int(spec["search"]["cpus_per_trial"])})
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
    with _environment(lenient):
        rows = [row(spec, result) for result in tuner.fit()]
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
