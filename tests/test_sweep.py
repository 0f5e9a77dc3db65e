"""`koopfast sweep` on a real local Ray (2 CPUs): a 4-trial sweep end to end, a trial that raises
and one whose worker process is killed, and an interrupted sweep resumed."""

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("ray")

import koopfast  # noqa: E402
from koopfast import InvalidInputError  # noqa: E402
from koopfast._ray import start_ray  # noqa: E402
from koopfast.sweep import check_spec, grid_points, load_spec, make_plant, score, sweep  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

# Your own plant (a PythonSystem pendulum): `mode` makes its trial raise or kill its own worker,
# tags from `held_from` on wait until the file `gate` exists, and every build of the plant is
# logged, so a test can count how often each trial ran.
PLANT = """
import os, signal, time
import numpy as np
import koopfast

def make(tag=0, mode="ok", held_from=None, gate=None):
    with open(os.environ["KOOPFAST_TEST_PLANT_LOG"], "a") as fh:
        fh.write(f"{tag}\\n")
    def rhs(x, u):
        if mode == "raise":
            raise RuntimeError("the plant failed on purpose")
        if mode == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        while held_from is not None and tag >= held_from and not os.path.exists(gate):
            time.sleep(0.05)
        return np.stack([x[:, 1], -9.81 / 5.0 * np.sin(x[:, 0]) + u[:, 0]], axis=1)
    protocol = {"x0_low": -2.0, "x0_high": 2.0, "u_low": -1.0, "u_high": 1.0, "n_steps": 60, "dt": 0.01}
    return koopfast.PythonSystem(rhs, 2, 1, name="test_pendulum", protocol=protocol, metadata={"tag": tag})
"""

TINY = {
    "data": {"n_trajectories": 120, "n_steps": 60, "seed": 0},
    "model": {"hidden": [8], "n_observables": 2},
    "train": {"max_epochs": 2, "horizon": 5, "batch_size": 32, "batches_per_epoch": 2, "time_budget_s": None,
              "validation_trajectories": 10, "refit_trajectories": 30},
    "evaluate": {"test_starts": 10, "horizons_s": [0.5, 1.0], "lqr_starts": [[1.0, 0.0], [-0.5, 0.5]]},
}  # fmt: skip


@pytest.fixture(scope="module")
def plant_log(tmp_path_factory):
    folder = tmp_path_factory.mktemp("plant")
    (folder / "sweep_test_plant.py").write_text(PLANT)
    log = folder / "builds.log"
    import ray

    with pytest.MonkeyPatch.context() as patch:
        # Ray's workers inherit this process's environment: they import the plant module from here.
        patch.setenv("PYTHONPATH", os.pathsep.join([str(folder), os.environ.get("PYTHONPATH", "")]))
        patch.setenv("KOOPFAST_TEST_PLANT_LOG", str(log))
        patch.syspath_prepend(str(folder))
        ray.shutdown()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            start_ray("test", num_cpus=2)
        yield log
        ray.shutdown()


def builds(log, tag) -> int:
    return log.read_text().split().count(str(tag)) if log.exists() else 0


def read_rows(out):
    with (out / "results.csv").open() as fh:
        return list(csv.DictReader(fh))


@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::FutureWarning")
def test_a_four_trial_sweep_end_to_end(plant_log, tmp_path):
    spec = {"name": "four", "system": "pendulum", **TINY,
            "grid": {"train.seed": [0, 1], "model.n_observables": [2, 4]}}  # fmt: skip
    rows = sweep(spec, tmp_path)
    assert len(rows) == 4 and {r["status"] for r in rows} == {"ok"}
    assert sorted((r["train.seed"], r["model.n_observables"]) for r in rows) == [(0, 2), (0, 4), (1, 2), (1, 4)]
    assert [r["trial"] for r in read_rows(tmp_path)] == [r["trial"] for r in rows]
    # Every row's scores are those of its model file, recomputed here (any thread count gives the same).
    system = koopfast.Pendulum()
    for row in rows:
        model = koopfast.load(row["model_file"])
        assert model.n_lifted == 2 + row["model.n_observables"] and row["epoch"] == 2
        again = score(model, system, check_spec(spec)["evaluate"])
        for key in ("corrected_1s_u0", "lifted_0.5s_urand", "one_step", "spectral_radius", "lqr_settled"):
            assert row[key] == pytest.approx(again[key], rel=1e-12), key
    # Best: the lowest corrected u = 0 error at the longest horizon (the default metric).
    best = min(rows, key=lambda r: r["corrected_1s_u0"])
    np.testing.assert_array_equal(koopfast.load(tmp_path / "best_model.npz").K, koopfast.load(best["model_file"]).K)
    report = (tmp_path / "report.md").read_text()
    assert "4 trials: 4 ok" in report and f"Best by corrected_1s_u0: trial {best['trial']}" in report
    assert (tmp_path / "sweep.png").stat().st_size > 1000


@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::FutureWarning")
def test_a_trial_that_raises_or_is_killed_is_recorded_and_the_sweep_completes(plant_log, tmp_path):
    spec = {"system": "sweep_test_plant:make", "system_parameters": {"tag": 100}, **TINY,
            "grid": {"system.mode": ["ok", "raise", "kill"]}}  # fmt: skip
    rows = {r["system.mode"]: r for r in sweep(spec, tmp_path)}
    assert rows["ok"]["status"] == "ok" and rows["ok"]["error"] == ""
    assert rows["raise"]["status"] == "failed" and "the plant failed on purpose" in rows["raise"]["error"]
    assert rows["kill"]["status"] == "failed" and rows["kill"]["error"]
    assert "Failed trials:" in (tmp_path / "report.md").read_text()
    assert sorted(r["status"] for r in read_rows(tmp_path)) == ["failed", "failed", "ok"]


@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::FutureWarning")
def test_least_squares_baselines_are_trials_too(plant_log, tmp_path):
    spec = {"system": "pendulum", **TINY, "model": {"n_features": 20},
            "grid": {"model.kind": ["fourier", "rbf"], "model.length_scale": [1.0]}}  # fmt: skip
    rows = {r["model.kind"]: r for r in sweep(spec, tmp_path)}
    for kind, row in rows.items():
        model = koopfast.load(row["model_file"])
        assert row["status"] == "ok" and row["epoch"] == 0 and model.kind == "edmdc" and model.n_lifted == 22, kind
        assert model.info["features"] == {"fourier": "fourier", "rbf": "rbf"}[kind]
    with pytest.raises(InvalidInputError, match="kind 'dmdc' takes only"):
        check_spec({"system": "pendulum", "model": {"kind": "dmdc", "hidden": [8]}})


@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::FutureWarning")
def test_whole_sections_in_the_grid_and_a_dictionary_fit(plant_log, tmp_path):
    from koopfast.baselines import fit_edmdc, pendulum_dictionary

    exact = {"kind": "edmdc", "dictionary": "koopfast.baselines:pendulum_dictionary"}
    spec = {"system": "pendulum", **TINY, "model": {}, "evaluate": {**TINY["evaluate"], "lqr_starts": []},
            "grid": {"model": [{"kind": "dmdc"}, exact], "data.seed": [0, 1]}}  # fmt: skip
    rows = sweep(spec, tmp_path)
    assert sorted((r["model"], r["data.seed"]) for r in rows) == [
        ("kind=dmdc", 0), ("kind=dmdc", 1),
        ("kind=edmdc, dictionary=koopfast.baselines:pendulum_dictionary", 0),
        ("kind=edmdc, dictionary=koopfast.baselines:pendulum_dictionary", 1),
    ]  # fmt: skip
    for row in rows:
        assert row["status"] == "ok", row["error"]
        if row["model"].startswith("kind=edmdc"):
            # A Python dictionary has no model file; its scores are those of the same fit made here.
            assert row["model_file"] == ""
            data = koopfast.generate_dataset(koopfast.Pendulum(), **{**TINY["data"], "seed": row["data.seed"]})
            again = score(fit_edmdc(data.split(seed=row["data.seed"]).train, dictionary=pendulum_dictionary),
                          koopfast.Pendulum(), check_spec(spec)["evaluate"])  # fmt: skip
            assert row["corrected_1s_u0"] == pytest.approx(again["corrected_1s_u0"], rel=1e-9)
    # The report: a row per model, each score's median and range over the dataset seeds.
    report = (tmp_path / "report.md").read_text()
    assert "Each score: median [min, max] over data.seed." in report
    table = [line for line in report.splitlines() if line.startswith("| kind=")]
    assert len(table) == 2 and all(line.split(" | ")[1] == "2" for line in table)
    exact_rows = sorted(r["corrected_1s_u0"] for r in rows if r["model"].startswith("kind=edmdc"))
    assert f"{np.median(exact_rows):.4g} [{exact_rows[0]:.4g}, {exact_rows[1]:.4g}]" in report
    with pytest.raises(InvalidInputError, match="spec.grid.model: expected a non-empty list of tables"):
        check_spec({"system": "pendulum", "grid": {"model": ["dmdc"]}})
    with pytest.raises(InvalidInputError, match="sweeps the whole section, so \\['model.hidden'\\] cannot"):
        check_spec({"system": "pendulum", "grid": {"model": [{"kind": "rldk"}], "model.hidden": [[8]]}})
    with pytest.raises(InvalidInputError, match="spec.model.dictionary: expected 'module:function'"):
        check_spec({"system": "pendulum", "model": {"kind": "edmdc", "dictionary": "pendulum"}})


@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::FutureWarning")
@pytest.mark.parametrize("algorithm", ["random", "optuna"])
def test_random_and_optuna_searches_draw_seeded_values_in_range(plant_log, tmp_path, algorithm):
    if algorithm == "optuna":
        pytest.importorskip("optuna")
    spec = {"system": "pendulum", **TINY, "evaluate": {**TINY["evaluate"], "lqr_starts": []},
            "random": {"train.lr": {"loguniform": [1e-3, 1e-2]}, "model.n_observables": {"choice": [2, 4]}},
            "search": {"samples": 3, "algorithm": algorithm, "seed": 7}}  # fmt: skip
    draws = []
    for run in ("a", "b"):
        rows = sweep(spec, tmp_path / run)
        assert [r["status"] for r in rows] == ["ok"] * 3
        assert all(1e-3 <= r["train.lr"] <= 1e-2 and r["model.n_observables"] in (2, 4) for r in rows)
        assert {koopfast.load(r["model_file"]).n_lifted for r in rows} <= {4, 6}
        draws.append(sorted((r["train.lr"], r["model.n_observables"]) for r in rows))
    assert draws[0] == draws[1] and len(set(draws[0])) == 3  # the same seed, the same draws
    with pytest.raises(InvalidInputError, match="'optuna' draws the \\[random\\] table and takes no \\[grid\\]"):
        check_spec({**spec, "grid": {"train.seed": [0, 1]}, "search": {"algorithm": "optuna"}})
    with pytest.raises(InvalidInputError, match="spec.search.algorithm: expected 'random' or 'optuna'"):
        check_spec({**spec, "search": {"algorithm": "bayes"}})


def _finished_tags(out) -> set:
    """Tags of the trials whose final result Tune has written."""
    tags = set()
    for path in out.glob("tune/*/result.json"):
        for line in path.read_text().splitlines():
            result = json.loads(line)
            if result.get("scored") is True:
                tags.add(result["config"]["sections"]["system"]["tag"])
    return tags


@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::FutureWarning")
def test_an_interrupted_sweep_resumes_without_rerunning_finished_trials(plant_log, tmp_path):
    tags = [10, 11, 12, 13]
    # The last two trials wait for the gate, so the interrupt lands while they run, whatever the
    # machine's speed; the gate opens before the resume.
    gate = tmp_path / "gate"
    spec = {"system": "sweep_test_plant:make", "system_parameters": {"held_from": 12, "gate": str(gate)}, **TINY,
            "grid": {"system.tag": tags}, "evaluate": {**TINY["evaluate"], "lqr_starts": []}}  # fmt: skip
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    out = tmp_path / "out"
    child = subprocess.Popen(
        [sys.executable, "-m", "koopfast", "sweep", str(tmp_path / "spec.json"), "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    finished: set = set()
    deadline = time.monotonic() + 600  # a guard against a hung child, not a timing assertion
    while finished != {10, 11} and child.poll() is None and time.monotonic() < deadline:
        time.sleep(0.5)
        finished = _finished_tags(out)
    assert finished == {10, 11} and child.poll() is None, f"trials {finished} finished; the sweep ended or hung"
    child.send_signal(signal.SIGINT)
    output = child.communicate(timeout=300)[0]
    assert child.returncode == 0 and "--resume" in output, output[-3000:]
    assert {r["status"] for r in read_rows(out)} == {"ok", "unfinished"}
    assert _finished_tags(out) == {10, 11}
    with pytest.raises(InvalidInputError, match="already holds a sweep"):
        sweep(tmp_path / "spec.json", out)
    gate.touch()
    rows = sweep(tmp_path / "spec.json", out, resume=True)
    assert sorted(r["system.tag"] for r in rows) == tags and {r["status"] for r in rows} == {"ok"}
    for tag in finished:
        assert builds(plant_log, tag) == 1, tag  # not run again
    assert all(builds(plant_log, tag) >= 1 for tag in tags)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"grid": {"train.seed": 3}}, "spec.grid.train.seed: expected a non-empty list"),
        ({"grid": {"optimiser.lr": [1]}}, "must be 'system.PARAMETER'"),
        ({"train": {"no_such_field": 1}}, "no_such_field"),
        ({"search": {"metric": "accuracy"}}, "spec.search.metric: 'accuracy' is not a score"),
        ({"search": {"scheduler": "pbt"}}, "spec.search.scheduler"),
        ({"random": {"train.lr": {"normal": [0, 1]}}}, "spec.random.train.lr"),
        ({"colour": "blue"}, "unknown key"),
    ],
)
def test_bad_specs_are_refused_before_ray_starts(change, message):
    with pytest.raises(InvalidInputError, match=message):
        check_spec({"system": "pendulum", **TINY, **change})


def test_spec_files_and_plants(tmp_path):
    (tmp_path / "bad.toml").write_text("system = ")
    with pytest.raises(InvalidInputError, match="not valid TOML"):
        load_spec(tmp_path / "bad.toml")
    (tmp_path / "ok.toml").write_text('system = "pendulum"\n[data]\nfile = "data.npz"\n[grid]\n"train.seed" = [0, 1]\n')
    spec = load_spec(tmp_path / "ok.toml")
    assert spec["data"]["file"] == str(tmp_path / "data.npz")  # relative to the spec's folder
    assert make_plant(spec, {"damping": 0.1}).parameters()["damping"] == 0.1
    with pytest.raises(InvalidInputError, match="spec.system: cannot load"):
        make_plant({"system": "no_such_module:make"}, {})


def test_the_example_and_the_studies_are_valid_specs(tmp_path, capsys):
    from koopfast.cli import main

    assert main(["sweep", "--write-example", str(tmp_path / "example.toml")]) == 0
    example = load_spec(tmp_path / "example.toml")
    assert len(grid_points(example)) == 2
    studies = {p.stem: load_spec(p) for p in (ROOT / "benches" / "sweeps").glob("*.toml")}
    assert {"seed_spread", "noise_floor", "eight_trials"} <= set(studies)
    for name, study in studies.items():  # every combination of the grid, each a valid trial
        assert len(grid_points(study)) == math.prod(len(v) for v in study["grid"].values()), name
    points = grid_points({**example, "grid": {"train.seed": [0, 1, 2], "model": [{"kind": "dmdc"}, {"kind": "rldk"}]}})
    assert len(points) == 6 and {p["train.seed"] for p in points} == {0, 1, 2}
    assert main(["sweep", str(tmp_path / "example.toml")]) == 2
    assert "give a SPEC and --out" in capsys.readouterr().err


@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::FutureWarning")
def test_asha_stops_the_worse_trial_at_its_first_rung_and_members_merge(plant_log, tmp_path):
    # One trial at a time (two CPUs each), in grid order: the noise-free data's trial sets the first
    # rung (2 reports); the noisy data's validation error is far worse there and ASHA stops it.
    spec = {"system": "pendulum", **TINY, "model": {**TINY["model"], "members": 2},
            "train": {**TINY["train"], "max_epochs": 3}, "grid": {"data.process_noise_var": [0.0, 0.01]},
            "search": {"cpus_per_trial": 2}}  # fmt: skip
    rows = {float(r["data.process_noise_var"]): r for r in sweep(spec, tmp_path, asha=True)}
    assert rows[0.0]["status"] == "ok" and koopfast.load(rows[0.0]["model_file"]).members == 2
    assert rows[0.01]["status"] == "unfinished" and int(float(rows[0.01]["epoch"])) == 2


def test_the_report_orders_numbers_by_value_and_the_rest_as_the_grid():
    from koopfast.sweep.report import _by_value

    rows = [{"n": 32000, "m": "kind=rldk", "e": 1.0}, {"n": 8000, "m": "kind=dmdc", "e": 2.0},
            {"n": 32000, "m": "kind=rldk", "e": 3.0}]  # fmt: skip
    assert _by_value(rows, "n", "e") == [("8000", [2.0]), ("32000", [1.0, 3.0])]
    assert [v for v, _ in _by_value(rows, "m", "e")] == ['"kind=rldk"', '"kind=dmdc"']
