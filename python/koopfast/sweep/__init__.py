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

from .spec import EXAMPLE_SPEC, check_spec, grid_points, load_spec, make_plant, metric_names
from .trial import score
from .tune import sweep

__all__ = ["EXAMPLE_SPEC", "check_spec", "grid_points", "load_spec", "make_plant", "metric_names", "score", "sweep"]
