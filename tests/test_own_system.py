"""Your own system and data: ragged trajectories, a plant in Python, models that know their
system, the controller as a callable, python-control export, protocols, and bad input."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import koopfast
from koopfast import Dataset, InvalidInputError, PythonSystem, load_dataset
from koopfast.baselines import fit_dmdc
from koopfast.systems import RecordedSystem

ROOT = Path(__file__).resolve().parents[1]


def pendulum_rhs(x, u, g_over_l=9.81 / 5.0):
    return np.stack([x[:, 1], -g_over_l * np.sin(x[:, 0]) + u[:, 0]], axis=1)


def ragged(n=30, seed=0):
    rng = np.random.default_rng(seed)
    lengths = rng.integers(20, 60, n)
    x0 = rng.uniform(-1, 1, (n, 2))
    u = rng.uniform(-1, 1, (n, 60, 1))
    x = koopfast.simulate(koopfast.Pendulum(), x0, u, 0.01)
    return [x[i, : lengths[i] + 1] for i in range(n)], [u[i, : lengths[i]] for i in range(n)], lengths


def test_ragged_trajectories_are_stored_without_loss(tmp_path):
    xs, us, lengths = ragged()
    plant = PythonSystem(pendulum_rhs, 2, 1, name="my-pendulum", metadata={"length": 5.0})
    ds = Dataset.from_trajectories(xs, us, 0.01, state_names=["angle", "rate"], input_names=["torque"], system=plant)
    assert (
        ds.lengths.tolist() == lengths.tolist()
        and len(ds.x_flat) == sum(lengths + 1)
        and len(ds.u_flat) == sum(lengths)
    )
    for i in (0, 7, 29):
        np.testing.assert_array_equal(ds.trajectory(i)[0], xs[i])
        np.testing.assert_array_equal(ds.trajectory(i)[1], us[i])
    x, u, x_next = ds.pairs()
    assert len(x) == sum(lengths)
    np.testing.assert_array_equal(x_next[lengths[0] - 1], xs[0][-1])  # the last pair of trajectory 0
    with pytest.raises(InvalidInputError, match="different lengths"):
        _ = ds.x
    back = load_dataset(ds.save(tmp_path / "mine.npz"))
    assert (
        back.lengths.tolist() == lengths.tolist()
        and np.array_equal(back.x_flat, ds.x_flat)
        and np.array_equal(back.u_flat, ds.u_flat)
    )
    assert back.state_names == ["angle", "rate"] and back.input_names == ["torque"]
    assert back.system == RecordedSystem("my-pendulum", 2, 1, {"length": 5.0})
    parts = back.split(0.5, 0.25, 0.25, seed=1)
    assert sorted(np.concatenate([p.indices for p in parts]).tolist()) == list(range(30))
    assert sum(p.lengths.sum() for p in parts) == lengths.sum()
    with pytest.raises(InvalidInputError, match="regenerate"):
        back.regenerate()


@pytest.mark.parametrize(
    "change,match",
    [
        (lambda xs, us: (xs, us[:-1]), "30 state trajectories but 29 input trajectories"),
        (lambda xs, us: (xs[:3] + [xs[3][:-1]], us[:4]), r"x\[3\]/u\[3\]: a trajectory of \d+ inputs needs"),
        (
            lambda xs, us: (
                [np.where(np.arange(len(x))[:, None] == 5, np.nan, x) if i == 2 else x for i, x in enumerate(xs)],
                us,
            ),
            "x: trajectory 2 has a non-finite value \\(nan\\) at step 5",
        ),
        (
            lambda xs, us: (xs, [np.full_like(u, np.inf) if i == 4 else u for i, u in enumerate(us)]),
            "u: trajectory 4 has a non-finite value",
        ),
        (lambda xs, us: (xs[:1] + [np.zeros((len(xs[1]), 3))], us[:2]), r"x\[1\]/u\[1\]: 3 states"),
        (lambda xs, us: ("not arrays", us), "x: expected a 3-D array"),
        (lambda xs, us: ([np.zeros((4, 2, 2))], [np.zeros((3, 1))]), r"x\[0\]: expected a 2-D array"),
    ],
)
def test_bad_trajectories_are_named(change, match):
    xs, us, _ = ragged()
    x, u = change(xs, us)
    with pytest.raises(InvalidInputError, match=match):
        Dataset.from_trajectories(x, u, 0.01)


def test_bad_dataset_arguments_are_named():
    xs, us, _ = ragged(3)
    with pytest.raises(InvalidInputError, match="dt: expected a finite number > 0"):
        Dataset.from_trajectories(xs, us, 0.0)
    with pytest.raises(InvalidInputError, match="system: cart_pole has 4 states and 1 inputs, the data 2 and 1"):
        Dataset.from_trajectories(xs, us, 0.01, system=koopfast.CartPole())
    with pytest.raises(InvalidInputError, match="state_names: expected 2 distinct names"):
        Dataset.from_trajectories(xs, us, 0.01, state_names=["a", "a"])
    with pytest.raises(InvalidInputError, match="x/u: expected x"):
        Dataset(np.zeros((3, 5, 2)), np.zeros((3, 5, 1)), 0.01)


def test_a_python_plant_simulates_like_the_built_in_one():
    rng = np.random.default_rng(1)
    x0, u = rng.uniform(-2, 2, (7, 2)), rng.uniform(-1, 1, (7, 300, 1))
    mine = koopfast.simulate(PythonSystem(pendulum_rhs, 2, 1, name="p"), x0, u, 0.01)
    np.testing.assert_allclose(mine, koopfast.simulate(koopfast.Pendulum(), x0, u, 0.01), rtol=0, atol=1e-12)
    # A discrete step instead of RK4: x⁺ = 0.5 x + u.
    half = PythonSystem(n_states=1, n_inputs=1, name="half", step=lambda x, u, dt: 0.5 * x + u)
    np.testing.assert_allclose(koopfast.simulate(half, [[8.0]], np.zeros((1, 3, 1)), 0.1)[0, :, 0], [8, 4, 2, 1])
    # Noise is seeded; a diverging trajectory is reported and the others are unaffected.
    noisy = PythonSystem(pendulum_rhs, 2, 1, name="p")
    a = koopfast.simulate(noisy, x0, u, 0.01, process_noise_var=1e-4, seed=3)
    assert np.array_equal(a, koopfast.simulate(noisy, x0, u, 0.01, process_noise_var=1e-4, seed=3))
    blow = PythonSystem(lambda x, u: x**2, 1, 1, name="blow")
    with pytest.warns(koopfast.NonFiniteWarning, match="1 of 2 trajectories"):
        x = koopfast.simulate(blow, [[100.0], [0.0]], np.zeros((2, 200, 1)), 0.01)
    assert np.isnan(x[0, -1]).all() and np.all(x[1] == 0.0)


def test_errors_inside_the_users_function_reach_the_caller_unchanged():
    class PlantFault(Exception):
        pass

    def broken(x, u):
        raise PlantFault("sensor model failed")

    with pytest.raises(PlantFault, match="sensor model failed"):
        koopfast.simulate(PythonSystem(broken, 2, 1, name="b"), [[0.0, 0.0]], np.zeros((1, 3, 1)), 0.01)
    with pytest.raises(InvalidInputError, match="rhs: w's rhs returned shape \\(1, 3\\), expected \\(1, 2\\)"):
        koopfast.simulate(
            PythonSystem(lambda x, u: np.zeros((1, 3)), 2, 1, name="w"), [[0.0, 0.0]], np.zeros((1, 3, 1)), 0.01
        )
    with pytest.raises(InvalidInputError, match="rhs: a PythonSystem needs"):
        PythonSystem(None, 2, 1)
    with pytest.raises(InvalidInputError, match="name: expected a non-empty name other than the built-in"):
        PythonSystem(pendulum_rhs, 2, 1, name="pendulum")
    with pytest.raises(InvalidInputError, match="known by name only"):
        koopfast.simulate(RecordedSystem("x", 2, 1), [[0.0, 0.0]], np.zeros((1, 3, 1)), 0.01)


@pytest.fixture(scope="module")
def pendulum_model():
    return fit_dmdc(koopfast.generate_dataset(n_trajectories=200, n_steps=50, seed=5))


def test_the_closed_loop_on_a_python_plant_matches_the_rust_plant(pendulum_model):
    model = pendulum_model
    mine = PythonSystem(pendulum_rhs, 2, 1, name="p")
    lqr = koopfast.design_lqr(model, Q=[40.0, 4.0], R=1.0, u_max=5.0)
    x0 = np.array([[1.0, 0.0], [-1.5, 1.0], [2.0, 2.0]])
    rust = koopfast.closed_loop(model, lqr, x0, 800, system=koopfast.Pendulum())
    python = koopfast.closed_loop(model, lqr, x0, 800, system=mine, check_system=False)
    np.testing.assert_allclose(python.states, rust.states, rtol=0, atol=1e-9)
    np.testing.assert_allclose(python.inputs, rust.inputs, rtol=0, atol=1e-9)
    np.testing.assert_allclose(python.cost, rust.cost, rtol=1e-9)
    np.testing.assert_array_equal(python.settling_time, rust.settling_time)
    assert python.on == "p" and np.all(np.abs(python.inputs) <= 5.0)
    with pytest.raises(InvalidInputError, match="trained on 'pendulum', not 'p'"):
        koopfast.closed_loop(model, lqr, x0, 10, system=mine)


def test_the_controller_is_a_callable_and_is_saved_with_its_model(pendulum_model, tmp_path):
    model = pendulum_model
    lqr = koopfast.design_lqr(model, Q=[40.0, 4.0], R=1.0, u_max=2.0, x_ref=[0.1, 0.0])
    x = np.array([[0.5, -0.2], [1.5, 1.0], [-0.3, 0.0]])
    # u_ref defaults to the input that holds x_ref (`KoopmanModel.steady_input`).
    u_ref = model.steady_input([0.1, 0.0])
    want = np.clip(u_ref - (model.lift(x) - model.lift(np.array([[0.1, 0.0]]))) @ lqr.gain.T, -2.0, 2.0)
    np.testing.assert_allclose(lqr(x), want, rtol=0, atol=1e-12)
    assert lqr(x[0]).shape == (1,) and np.allclose(lqr(x[0]), want[0])
    with pytest.raises(InvalidInputError, match="x: expected one state"):
        lqr(np.zeros((2, 2, 2)))
    back = koopfast.load_controller(model.save(tmp_path / "m.npz", controller=lqr))
    assert back is not None and np.array_equal(back.gain, lqr.gain) and back.method == "continuous"
    np.testing.assert_array_equal(back(x), lqr(x))
    np.testing.assert_array_equal(back.u_max, [2.0])


def test_a_model_exports_to_python_control(pendulum_model):
    import control

    model = pendulum_model
    ss = model.to_statespace()
    assert isinstance(ss, control.StateSpace) and ss.dt == model.dt
    u = np.random.default_rng(0).uniform(-1, 1, (1, 100, 1))
    x0 = np.array([[0.7, -0.1]])
    assert ss.ninputs == 2 and ss.input_labels[-1] == "1"  # the constant term's input, held at 1
    response = control.forced_response(ss, U=np.stack([u[0, :, 0], np.ones(100)]), X0=x0[0])
    np.testing.assert_allclose(response.outputs.T, model.rollout(x0, u, correct=False)[0, :100], rtol=0, atol=1e-12)


def test_models_know_their_system_and_refuse_another(tmp_path):
    vdp = koopfast.generate_dataset(koopfast.VanDerPol(mu=0.5), n_trajectories=60, n_steps=40, seed=1)
    model = koopfast.load(fit_dmdc(vdp).save(tmp_path / "vdp.npz"))
    assert model.system == {"name": "van_der_pol", "parameters": {"mu": 0.5}} and model.state_names == ["x", "x_dot"]
    from koopfast.evaluate import evaluate

    with pytest.raises(InvalidInputError, match="trained on 'van_der_pol', not 'pendulum'"):
        evaluate(model, koopfast.Pendulum())
    with pytest.raises(InvalidInputError, match=r"trained on van_der_pol with \{'mu': 0.5\}, not \{'mu': 2.0\}"):
        evaluate(model, koopfast.VanDerPol(mu=2.0))
    report = evaluate(model, koopfast.VanDerPol(mu=0.5))
    assert set(report.inputs["u=0"].mode("corrected").all["10s"].states) == {"x", "x_dot"}


def test_protocols_come_from_the_system():
    cart = koopfast.generate_dataset(
        koopfast.CartPole(), n_trajectories=50, seed=0, process_noise_var=0.0, x0_noise_var=0.0
    )
    assert cart.n_steps == 50 and cart.config["x0_high"] == [0.5, 0.5, 0.3, 0.5] and cart.config["u_high"] == 10.0
    assert np.all(np.abs(cart.x[:, 0, 2]) <= 0.3) and np.abs(cart.u).max() > 9
    assert cart.state_names == ["p", "p_dot", "theta", "theta_dot"]
    pend = koopfast.generate_dataset(n_trajectories=5)
    assert (pend.config["x0_low"], pend.config["x0_high"], pend.n_steps, pend.dt) == (-2.0, 2.0, 200, 0.01)


def test_training_on_ragged_data_uses_every_trajectory():
    torch = pytest.importorskip("torch")  # noqa: F841
    from koopfast.learn import ModelConfig, TrainConfig, build_model, train

    xs, us, lengths = ragged(60, seed=2)
    split = Dataset.from_trajectories(xs, us, 0.01).split(seed=0)
    cfg = TrainConfig(horizon=40, batch_size=64, batches_per_epoch=3, max_epochs=2, time_budget_s=None, progress=False)
    assert np.sum(split.train.lengths < 40) > 0
    result = train(build_model(ModelConfig(hidden=[16], n_observables=4)), split.train, split.validation, cfg)
    assert len(result.history) == 2 and np.isfinite(result.history[-1]["validation_rmse"])
    assert result.horizon == 40  # as asked, with the shorter trajectories' windows masked
    with pytest.raises(
        InvalidInputError, match=r"model_config: built for 4 states and 1 inputs, train_set has 2 and 1"
    ):
        train(build_model(ModelConfig(n_states=4, hidden=[8], n_observables=2)), split.train, split.validation, cfg)


def test_the_default_horizon_follows_short_trajectories():
    torch = pytest.importorskip("torch")  # noqa: F841
    from koopfast.learn import ModelConfig, TrainConfig, build_model, train

    # Unstable plants give short episodes: here 5 to 40 steps, shorter than the default horizon of 60.
    xs, us, _ = ragged(80, seed=5)
    rng = np.random.default_rng(0)
    cut = rng.integers(5, 41, len(xs))
    data = Dataset.from_trajectories([x[: c + 1] for x, c in zip(xs, cut)], [u[:c] for u, c in zip(us, cut)], 0.01)
    split = data.split(seed=0)
    cfg = TrainConfig(batch_size=64, batches_per_epoch=2, max_epochs=2, time_budget_s=None, progress=False)
    result = train(build_model(ModelConfig(hidden=[16], n_observables=4)), split.train, split.validation, cfg)
    assert result.horizon == int(np.median(split.train.lengths)) < 40
    assert np.isfinite(result.history[-1]["validation_rmse"])


def test_short_windows_are_drawn_from_every_trajectory_and_masked_past_their_end():
    torch = pytest.importorskip("torch")
    from koopfast.learn import ModelConfig, TrainConfig, build_model
    from koopfast.learn.trainer import Trainer

    xs, us, _ = ragged(40, seed=3)
    xs[:5], us[:5] = [x[:4] for x in xs[:5]], [u[:3] for u in us[:5]]  # five trajectories of 3 steps
    data = Dataset.from_trajectories(xs, us, 0.01)
    net = build_model(ModelConfig(hidden=[8], n_observables=2))
    trainer = Trainer(
        net, data, data, TrainConfig(horizon=30, batch_size=4000, dtype="float64", progress=False), final_refit=False
    )
    assert trainer.horizon == 30 and trainer.sampler.masked
    # Rebuild each window from the data: its first state (simulated states are distinct floats)
    # names the trajectory and step it starts at; its valid steps are the trajectory's, in order.
    xw, uw, valid = trainer._windows()
    start = {}
    for j in range(len(data)):
        x = data.trajectory(j)[0]
        start.update({x[s].tobytes(): (j, s) for s in range(len(x) - 1)})
    seen = set()
    for i in range(len(xw)):
        steps = int(valid[i].sum())
        j, s = start[xw[i, 0].numpy().tobytes()]
        x, u = data.trajectory(j)
        assert steps == min(30, data.lengths[j])
        np.testing.assert_array_equal(xw[i, : steps + 1].numpy(), x[s : s + steps + 1])
        np.testing.assert_array_equal(uw[i, :steps].numpy(), u[s : s + steps])
        seen.add(j)
    assert seen == set(range(len(data)))

    # The loss ignores what lies past a window's end: windows whose data end after 8 steps, padded
    # with noise, give the loss of 8-step windows.
    full = Trainer(net, data, data, TrainConfig(horizon=20, batch_size=64, progress=False), final_refit=False)
    xw, uw, _ = full._windows()
    padded_x, padded_u = xw.clone(), uw.clone()
    padded_x[:, 9:] += torch.randn_like(padded_x[:, 9:])
    padded_u[:, 8:] += torch.randn_like(padded_u[:, 8:])
    valid = torch.zeros(uw.shape[:2], dtype=torch.bool)
    valid[:, :8] = True
    short = Trainer(net, data, data, TrainConfig(horizon=8, batch_size=64, progress=False), final_refit=False)
    with torch.no_grad():
        masked = full._loss(padded_x, padded_u, valid)
        reference = short._loss(xw[:, :9], uw[:, :8])
    assert masked.item() == pytest.approx(reference.item(), rel=1e-12)


NAN_CHILD = """
import numpy as np, koopfast
from koopfast.learn import ModelConfig, build_model
from koopfast.learn import TrainConfig, train
x = np.zeros((20, 31, 2)); x[3, 7, 1] = np.nan
ds = koopfast.Dataset(x, np.zeros((20, 30, 1)), 0.01)
"""


def test_nan_training_data_is_an_error_not_a_crash(tmp_path):
    child = subprocess.run([sys.executable, "-c", NAN_CHILD], capture_output=True, text=True)
    assert child.returncode == 1 and "x: trajectory 3 has a non-finite value (nan) at step 7" in child.stderr
    good = koopfast.generate_dataset(n_trajectories=20, n_steps=30).save(tmp_path / "d.npz")
    with np.load(good) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["x"][40, 0] = np.nan
    np.savez(tmp_path / "nan.npz", **arrays)
    cli = subprocess.run(
        [
            sys.executable,
            "-m",
            "koopfast",
            "train",
            "--data",
            str(tmp_path / "nan.npz"),
            "--out",
            str(tmp_path / "m.npz"),
        ],
        capture_output=True,
        text=True,
    )
    assert cli.returncode == 2 and "trajectory 1 has a non-finite value (nan) at step 9" in cli.stderr


@pytest.mark.parametrize(
    "system,params", [("pendulum", []), ("van_der_pol", ["--param", "mu=1.5"]), ("duffing", []), ("cart_pole", [])]
)
def test_every_cli_subcommand_works_for_every_built_in_system(system, params, tmp_path):
    pytest.importorskip("torch")
    from koopfast.cli import main

    data, model = tmp_path / "d.npz", tmp_path / "m.npz"
    assert (
        main(["generate", "--system", system, *params, "--out", str(data), "--n-trajectories", "60", "--n-steps", "40"])
        == 0
    )
    assert (
        main(
            [
                "train",
                "--data",
                str(data),
                "--out",
                str(model),
                "--max-epochs",
                "1",
                "--hidden",
                "8",
                "--n-observables",
                "2",
                "--horizon",
                "10",
                "--members",
                "1",
                "--threads",
                "1",
            ]
        )
        == 0
    )
    saved = koopfast.load(model)
    assert saved.system["name"] == system and len(saved.state_names) == saved.n_states
    out = tmp_path / "eval.json"
    assert main(["evaluate", str(model), "--n-starts", "5", "--seconds", "2", "--out", str(out)]) == 0
    report = json.loads(out.read_text())[str(model)]
    assert set(report["inputs"]["u=0"]["corrected"]["all"]["2s"]) == {"pooled", *saved.state_names}
    control_out = tmp_path / "control.json"
    assert main(["control", str(model), "--seconds", "2", "--out", str(control_out)]) == 0
    result = json.loads(control_out.read_text())
    assert len(result["model"]["settling_time_s"]) == len(result[system]["settling_time_s"]) == 6


def test_the_cli_refuses_a_custom_system_it_cannot_simulate(tmp_path, capsys):
    from koopfast.cli import main

    xs, us, _ = ragged(10)
    model = fit_dmdc(Dataset.from_trajectories(xs, us, 0.01, system=PythonSystem(pendulum_rhs, 2, 1, name="rig")))
    path = model.save(tmp_path / "rig.npz")
    assert main(["evaluate", str(path)]) == 2
    assert "trained on the custom system 'rig'" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("script", ["own_plant.py", "cartpole_upright.py"])
def test_the_examples_run(script):
    pytest.importorskip("torch")
    run = subprocess.run(
        [sys.executable, str(ROOT / "examples" / script), "--quick"], capture_output=True, text=True, timeout=600
    )
    assert run.returncode == 0, run.stderr
    assert "settled" in run.stdout and "prediction RMSE" in run.stdout


def test_the_linearised_design_matches_references(pendulum_model, tmp_path):
    torch = pytest.importorskip("torch")
    import scipy.linalg

    from koopfast.control import linearised_map
    from koopfast.learn import ModelConfig, build_model, from_koopman_model, to_koopman_model

    # On a linear model the learned map is linear: both designs give DMDc's gain.
    model = pendulum_model
    lifted = koopfast.design_lqr(model, Q=[40.0, 4.0], R=1.0, design="lifted")
    linear = koopfast.design_lqr(model, Q=[40.0, 4.0], R=1.0)
    np.testing.assert_allclose(linear.gain, lifted.gain, rtol=1e-7, atol=1e-9)
    # On an RLDK: the Jacobian against torch autograd of the corrected one-step map, the gain
    # against scipy's continuous Riccati solver on ((A − I)/dt, B/dt), zero gain on the observables.
    net = build_model(ModelConfig(hidden=[16], n_observables=4, x_eq=[0.2, 0.0]), seed=3)
    with torch.no_grad():
        net.K.copy_(
            torch.eye(6) + 0.01 * torch.randn(6, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        )
        net.B[1, 0] = 0.01
    rldk = to_koopman_model(net, 0.01)
    A, B = linearised_map(rldk, [0.2, 0.0])
    torch_net = from_koopman_model(rldk)
    x = torch.tensor([[0.2, 0.0]], dtype=torch.float64)
    step = lambda s: torch_net.project(torch_net.step(torch_net.lift(s), torch.zeros(1, 1, dtype=torch.float64)))[0]  # noqa: E731
    np.testing.assert_allclose(A, torch.autograd.functional.jacobian(step, x)[:, 0].numpy(), rtol=0, atol=1e-8)
    lqr = koopfast.design_lqr(rldk, Q=[3.0, 1.0], R=0.5, design="linearised")
    S = scipy.linalg.solve_continuous_are((A - np.eye(2)) / 0.01, B / 0.01, np.diag([3.0, 1.0]), 0.5 * np.eye(1))
    np.testing.assert_allclose(lqr.gain[:, :2], (B / 0.01).T @ S / 0.5, rtol=1e-6)
    assert np.all(lqr.gain[:, 2:] == 0) and lqr.info["design"] == "linearised"
    np.testing.assert_allclose(
        np.sort(np.abs(lqr.closed_loop_eigenvalues)), np.sort(np.abs(np.linalg.eigvals(A - B @ lqr.gain[:, :2])))
    )
    back = koopfast.load_controller(rldk.save(tmp_path / "rldk.npz", controller=lqr))
    assert back.info["design"] == "linearised"
    np.testing.assert_allclose(
        np.sort(np.abs(back.closed_loop_eigenvalues)), np.sort(np.abs(lqr.closed_loop_eigenvalues)), rtol=1e-12
    )
    with pytest.raises(InvalidInputError, match="design: expected one of"):
        koopfast.design_lqr(rldk, design="nonlinear")
    with pytest.raises(InvalidInputError, match="Q: expected a scalar, 2 diagonal entries"):
        koopfast.design_lqr(rldk, Q=np.eye(3))
    with pytest.raises(InvalidInputError, match="Q: 6 rows weigh the lifted state"):
        koopfast.design_lqr(rldk, Q=np.eye(6))


def test_a_protocol_separatrix_is_counted_for_any_plant(pendulum_model):
    """The pendulum's separatrix is an option of its protocol: the same plant as a PythonSystem
    with the option gets the counts, and without it none."""
    from koopfast.evaluate import evaluate, fresh_trajectories

    def rhs(x, u):
        return np.stack([x[:, 1], -9.81 / 5.0 * np.sin(x[:, 0]) + u[:, 0]], axis=1)

    box = {"x0_low": -3.0, "x0_high": 3.0, "u_low": -1.0, "u_high": 1.0}  # some starts go over the top
    plain = koopfast.PythonSystem(rhs, 2, 1, name="my_pendulum", protocol=box)
    separatrix = koopfast.systems.PROTOCOLS["pendulum"]["separatrix"]
    marked = koopfast.PythonSystem(rhs, 2, 1, name="my_pendulum", protocol={**box, "separatrix": separatrix})
    test = fresh_trajectories(marked, n_starts=30, n_steps=200, seed=3)
    model = dataclasses.replace(pendulum_model, system=None)  # a model that records no plant
    with_it = evaluate(model, marked, test, horizons_s=(2.0,)).inputs["u=0"]
    without = evaluate(model, plain, test, horizons_s=(2.0,)).inputs["u=0"]
    over = np.any(np.abs(test["truth"]["u=0"][..., 0]) > np.pi, axis=1)
    assert with_it.n_over_the_top == over.sum() > 0 and without.n_over_the_top == 0
    assert with_it.mode("corrected").separatrix_misses is not None
    assert without.mode("corrected").separatrix_misses is None and "rest" not in without.to_dict()["corrected"]
