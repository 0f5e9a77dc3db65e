"""The command line: the quick reproduction end to end (files, JSON keys, figures, sane numbers),
each stage's subcommand on a small problem, and clear errors for bad arguments and files."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

import koopfast
from koopfast._defaults import DEFAULT_MEMBERS
from koopfast.cli import main

pytest.importorskip("torch")
pytest.importorskip("matplotlib")

FIGURES = [
    "one_step_prediction.png",
    "prediction_10s.png",
    "lqr_response.png",
    "lqr_inputs.png",
    "training_trajectories.png",
    "training_loss.png",
    "ours_vs_autoencoder.png",
    "absolute_error.png",
    "error_vs_horizon.png",
    "noise_sweep.png",
    "training_efficiency.png",
    "upright_stabilisation.png",
    "mpc_tracking.png",
]
MODELS = [
    "RLDK",
    "RLDK (one network)",
    "RLDK (paper size)",
    "autoencoder",
    "train_default",
    "DMDc",
    "EDMDc (degree 3)",
    "exact dictionary (noise floor)",
    "EDMDc (Fourier features)",
    "EDMDc (RBF)",
]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    assert main(["reproduce", "pendulum", "--quick", "--out", str(out), "--threads", "1"]) == 0
    return out, json.loads((out / "results.json").read_text())


def test_quick_reproduction_writes_every_file(quick_run):
    out, results = quick_run
    for name in [
        "results.json",
        "report.md",
        "dataset.npz",
        "model_rldk.npz",
        "model_rldk_one_network.npz",
        "model_rldk_paper_size.npz",
        "model_autoencoder.npz",
        "model_train_default.npz",
        "model_edmdc_fourier_features.npz",
        "model_edmdc_rbf.npz",
        *FIGURES,
    ]:
        assert (out / name).stat().st_size > 1000, name
    for name in FIGURES:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(results["figures"]) == sorted(FIGURES)
    assert not list(out.glob(".*.tmp")), "no temporary files left behind"
    default = koopfast.load(out / "model_train_default.npz")
    assert default.info["default"]["kept"] == results["training"]["train_default"]["kept"]
    report = (out / "report.md").read_text()
    for heading in (
        "## Training speed",
        "## Accuracy",
        "## LQR on the true pendulum, paper design",
        "## LQR on the true pendulum, tuned design",
        "## LQR over training seeds",
        "## RLDK and train_default against the tuned dictionaries over dataset seeds",
        "## Training efficiency on the clock",
        "## Noise sweep",
        "## Upright",
        "## MPC tracking",
        "## Timings",
    ):
        assert heading in report


def test_results_have_the_documented_keys_and_sane_numbers(quick_run):
    _, results = quick_run
    for key in (
        "config",
        "versions",
        "timings_s",
        "command",
        "dataset",
        "training",
        "training_speed",
        "accuracy",
        "error_vs_horizon_u0",
        "lqr",
        "control_seeds",
        "dataset_seeds",
        "efficiency",
        "noise_sweep",
        "upright",
        "mpc_tracking",
        "figures",
    ):
        assert key in results, key
    assert results["versions"]["koopfast"] and results["versions"]["torch"]
    assert (
        results["config"]["quick"] is True and results["timings_s"]["total"] > 0
    )  # no bound: a loaded machine is slow
    assert set(results["accuracy"]) == set(MODELS)
    for name, acc in results["accuracy"].items():
        s = acc["summary"]
        assert 0 < s["corrected_10s_u0"] < 10 and 0 < s["corrected_2s_u0"] < 10, name
        assert 0 < s["one_step_theta_dot"] < 1, name
        assert math.isfinite(acc["max_abs_eig_K"])
        bounded = acc["full"]["inputs"]["u=0"]["n_bounded"]
        assert 0 <= s["separatrix_misses_u0"] <= bounded and s["corrected_10s_u0_rest"] >= 0, name
    for name in ("RLDK", "RLDK (one network)", "RLDK (paper size)", "autoencoder"):
        tr = results["training"][name]
        assert (
            tr["epochs"] == results["config"]["train"]["max_epochs"] * (DEFAULT_MEMBERS if name == "RLDK" else 1)
            and tr["wall_time_s"] > 0
            and tr["history"]
        )
    assert {h["member"] for h in results["training"]["RLDK"]["history"]} == {*range(DEFAULT_MEMBERS), "merged"}
    # Stable observable rows: the pure lifted rollouts of both RLDK models stay within the unit circle.
    assert (
        results["accuracy"]["RLDK"]["max_abs_eig_K"] <= 0.999
        and results["accuracy"]["RLDK (one network)"]["max_abs_eig_K"] <= 0.999
    )
    # The learned models beat DMDc at 10 s even in the quick run.
    assert (
        results["accuracy"]["RLDK"]["summary"]["corrected_10s_u0"]
        < results["accuracy"]["DMDc"]["summary"]["corrected_10s_u0"]
    )
    mpc = results["mpc_tracking"]["rows"]
    assert set(mpc) >= {"MPC, exact model", "MPC, DMDc", "MPC, RLDK lifted", "MPC, RLDK corrected"}
    for label, row in mpc.items():
        assert row["violations"] == 0 and row["max_abs_u"] <= 2.5 + 1e-12, label
        assert 0 < row["rmse"] < 3 and 0 < row["rmse_whole"] < 3, label
    tuned = results["lqr"]["designs"]["tuned"]["models"]
    for name, st in tuned.items():
        assert len(st["settling_time_s"]) == 6 and max(st["max_abs_u"]) <= 5.0 + 1e-12, name
    assert results["lqr"]["designs"]["tuned"]["spec"]["design"] == "linearised"
    seeds = results["control_seeds"]
    assert seeds["seeds"] == [0, 1] and set(seeds["designs"]) == {"tuned", "tuned, lifted"}
    for block in seeds["designs"].values():
        for row in [*block["RLDK"].values(), block["DMDc"]]:
            assert len(row["six_settling_time_s"]) == 6 and 0 <= row["random_settled"] <= 50
            assert row["six_within_4s"] == sum(t is not None and t <= 4.0 for t in row["six_settling_time_s"])
    assert set(results["noise_sweep"]["rmse"]) == {"0", "0.0001", "0.001", "0.01"}
    sweep = results["noise_sweep"]["rmse"]
    for var, row in sweep.items():
        assert all(v is not None and v > 0 for v in row.values()), var
        # Least squares on the exact model structure beats linear least squares at every noise level.
        assert row["exact dictionary"] < row["DMDc"], var
    assert sweep["0"]["exact dictionary"] < 1e-3  # noise-free data and the exact structure: nearly exact
    # The dictionaries were chosen on their (one-point, in the quick run) grid and refitted per dataset seed.
    for name in ("EDMDc (Fourier features)", "EDMDc (RBF)"):
        chosen = results["training"][name]["chosen"]
        assert (
            chosen["n_features"] == 20
            and chosen["validation_rmse"] == results["training"][name]["grid"][0]["validation_rmse"]
        )
    # The default: one of its four candidates kept, and its record.
    default = results["training"]["train_default"]
    names = [c["name"] for c in default["candidates"]]
    assert default["kept"] in names and len(names) == 4 and default["wall_time_s"] > 0
    assert "train_default" in tuned and "train_default" in results["lqr"]["designs"]["paper"]["models"]
    ds = results["dataset_seeds"]
    assert ds["seeds"] == [0, 1] and set(ds["per_seed"]) == {
        "RLDK",
        "train_default",
        "EDMDc (Fourier features)",
        "EDMDc (RBF)",
        "DMDc",
    }
    assert ds["default_kept"]["0"] == default["kept"] and set(ds["default_kept"]) == {"0", "1"}
    for name, per_seed in ds["per_seed"].items():
        values = [r["corrected_10s_u0"] for r in per_seed.values()]
        assert ds["spread"][name]["corrected_10s_u0"]["median"] == pytest.approx(float(np.median(values)))
        misses = [r["separatrix_misses_u0"] for r in per_seed.values()]
        assert ds["spread"][name]["separatrix_misses_u0"]["max"] == max(misses)
    assert ds["per_seed"]["RLDK"]["0"]["corrected_10s_u0"] == results["accuracy"]["RLDK"]["summary"]["corrected_10s_u0"]
    ef = results["efficiency"]
    for name, runs in ef["runs"].items():
        run = runs["0"]
        times = [p["time_s"] for p in run["points"]]
        assert times == sorted(times) and run["points"][-1]["final"] and run["epochs"] == 3, name
        assert all(0 < p["2s"] <= p["10s"] * 10 for p in run["points"]), name
        # The final point is the trained model itself: its 2 s error is the accuracy stage's (same test starts).
        assert run["points"][-1]["2s"] == pytest.approx(results["accuracy"][name]["summary"]["corrected_2s_u0"])
    up = results["upright"]
    assert len(up["held"]) == 8 and max(up["max_abs_u"]) <= up["u_max"] + 1e-12
    curve = np.array(results["error_vs_horizon_u0"]["rmse"]["RLDK"]["corrected"])
    assert curve.shape == (1001,) and curve[0] == 0 and np.all(np.isfinite(curve))


def test_stage_subcommands_on_a_small_problem(tmp_path, capsys):
    data, model = tmp_path / "d.npz", tmp_path / "m.npz"
    assert main(["generate", "--out", str(data), "--n-trajectories", "60", "--n-steps", "100"]) == 0
    assert (
        main(
            [
                "train",
                "--data",
                str(data),
                "--out",
                str(model),
                "--max-epochs",
                "2",
                "--hidden",
                "16",
                "--n-observables",
                "4",
                "--horizon",
                "10",
            ]
        )
        == 0
    )
    assert model.exists() and model.with_suffix(".history.json").exists()
    assert main(["evaluate", str(model), "--n-starts", "5", "--seconds", "2", "--out", str(tmp_path / "ev.json")]) == 0
    assert "one_step" in json.loads((tmp_path / "ev.json").read_text())[str(model)]
    assert (
        main(["control", str(model), "--seconds", "3", "--start", "0.5", "0", "--out", str(tmp_path / "lqr.json")]) == 0
    )
    out = capsys.readouterr().out
    assert "| [0.5, 0.0] |" in out and "on the model" in out and "on the pendulum" in out
    result = json.loads((tmp_path / "lqr.json").read_text())
    assert len(result["model"]["settling_time_s"]) == len(result["pendulum"]["settling_time_s"]) == 1
    mpc_argv = [
        "control",
        str(model),
        "--controller",
        "mpc",
        "--horizon",
        "10",
        "--seconds",
        "3",
        "--start",
        "0.5",
        "0",
    ]
    assert main([*mpc_argv, "--out", str(tmp_path / "mpc.json")]) == 0
    assert "MPC (horizon 10, lifted predictor, Q = [40.0, 4.0] on the state, |u| <= 5.0)" in capsys.readouterr().out
    result = json.loads((tmp_path / "mpc.json").read_text())
    assert result["controller"] == "mpc" and max(result["pendulum"]["max_abs_u"]) <= 5.0
    assert main([*mpc_argv, "--predictor", "exact"]) == 0  # on the pendulum's own RK4 step
    assert "MPC (horizon 10, exact predictor" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["train", "--data", "missing.npz", "--out", "m.npz"], "not found"),
        (["evaluate", "missing.npz"], "model file not found"),
        (["control", "DATASET", "--seconds", "1"], "not a koopfast model"),
        (
            ["control", "MODEL", "--system", "pendulum", "--start", "1", "2", "3"],
            "--start: expected 2 numbers per start",
        ),
        (["control", "MODEL"], "the file records no system; name it with --system"),
        (["evaluate", "TRAINED", "--system", "duffing"], "trained on 'pendulum', not 'duffing'"),
        (["train", "--data", "DATASET", "--out", "m.npz", "--members", "0"], "--members: expected >= 1"),
        (
            ["train", "--data", "DATASET", "--out", "m.npz", "--kind", "autoencoder", "--members", "2"],
            "single-member RLDK",
        ),
        (
            ["train", "--data", "DATASET", "--out", "m.npz", "--architectures", "frobnicate"],
            "architectures: expected names among",
        ),
        (
            ["train", "--data", "DATASET", "--out", "m.npz", "--architectures", "auto", "--members", "2"],
            "--architectures: chooses among RLDK candidates",
        ),
    ],
)
def test_bad_files_and_arguments_exit_2_with_a_message(tmp_path, capsys, argv, message):
    data, model = tmp_path / "d.npz", tmp_path / "m.npz"
    main(["generate", "--out", str(data), "--n-trajectories", "20", "--n-steps", "20"])
    from reference import random_model

    random_model(n_observables=2, hidden=(4,)).save(model)
    from koopfast.baselines import fit_dmdc

    trained = fit_dmdc(koopfast.load_dataset(data)).save(tmp_path / "dmdc.npz")
    argv = [
        str(data) if a == "DATASET" else str(model) if a == "MODEL" else str(trained) if a == "TRAINED" else a
        for a in argv
    ]
    assert main(argv) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv",
    [
        ["reproduce", "pendulum"],
        ["reproduce", "cartpole", "--out", "x"],
        ["train", "--data", "d", "--out", "m", "--budget", "-1"],
        ["frobnicate"],
    ],
)
def test_argument_errors_are_reported_by_argparse(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "error:" in capsys.readouterr().err


def test_peak_memory_counts_what_a_block_allocates():
    # In a fresh interpreter: in the suite's long-lived process the block can land on pages an earlier
    # test left resident, which is no growth (CI saw 0.0).
    script = """
import sys, numpy as np
from koopfast.study.memory import PeakMemory
with PeakMemory() as memory:
    block = np.ones(80 * 2**20 // 8)  # 80 MiB, touched
print(memory.growth_mib)
"""
    growth = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout.strip()
    if sys.platform.startswith("linux"):
        assert 75 <= float(growth) < 200
    else:
        assert growth == "None"
