"""koopfast.gym against the environments it wraps: the plant's step against the environment's own
step (and Pendulum-v1's against its equations in numpy), episodes, identities and errors. Skipped
without the `gym` extra."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import koopfast

gymnasium = pytest.importorskip("gymnasium")
import koopfast.gym as kgym  # noqa: E402
from koopfast import InvalidInputError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def pendulum_v1_step(x, u, dt=0.05, g=10.0, m=1.0, length=1.0):
    """Pendulum-v1's step written out: semi-implicit Euler, torque clipped to ±2, rate to ±8."""
    th, thdot = x[:, 0], x[:, 1]
    torque = np.clip(u[:, 0], -2.0, 2.0)
    thdot = np.clip(thdot + (3 * g / (2 * length) * np.sin(th) + 3.0 / (m * length**2) * torque) * dt, -8, 8)
    return np.stack([th + thdot * dt, thdot], axis=1)


def test_a_classic_control_plant_steps_as_its_equations():
    plant = kgym.plant("Pendulum-v1")
    assert (plant.n_states, plant.n_inputs, plant.env_dt) == (2, 1, 0.05)
    assert plant.state_names == ["theta", "theta_dot"] and plant.input_names == ["torque"]
    assert plant.metadata["env_id"] == "Pendulum-v1" and plant.metadata["version"] == 1
    assert plant.metadata["kwargs"] == {} and plant.metadata["gymnasium"] == gymnasium.__version__
    np.testing.assert_array_equal(plant.u_max, [2.0])
    rng = np.random.default_rng(0)
    x, u = rng.uniform([-3, -7], [3, 7], (50, 2)), rng.uniform(-3, 3, (50, 1))
    # The environment keeps its state in float32; its own step agrees with the float64 equations to that.
    np.testing.assert_allclose(plant.advance(x, u, 0.05), pendulum_v1_step(x, u), rtol=1e-5, atol=1e-5)
    # Its exact linearisation at upright: ∂/∂(θ, θ̇) of the step above.
    lin = koopfast.plant_linearisation(plant, 0.05)
    dt, a = 0.05, 15.0
    np.testing.assert_allclose(lin.K, [[1 + a * dt**2, dt], [a * dt, 1.0]], atol=2e-3)
    np.testing.assert_allclose(lin.B, [[3 * dt**2], [3 * dt]], atol=2e-3)
    with pytest.raises(InvalidInputError, match=r"dt: Pendulum-v1 advances by its own step of 0.05 s, got 0.01"):
        plant.advance(x, u, 0.01)


def test_pendulum_episodes_are_the_environment_s_own():
    env = gymnasium.make("Pendulum-v1")
    data = kgym.collect(env, 4, seed=3)
    assert len(data) == 4 and np.all(data.lengths == 200)  # truncated by the environment's time limit
    assert data.system.name == "Pendulum-v1" and data.dt == 0.05
    for i in range(4):
        x, u = data.trajectory(i)
        obs, _ = env.reset(seed=3 + i)
        np.testing.assert_allclose([np.cos(x[0, 0]), np.sin(x[0, 0]), x[0, 1]], obs, rtol=1e-6)
        assert np.all(np.abs(u) <= 2.0) and np.std(u) > 0.5  # uniform on the action box
        np.testing.assert_allclose(x[1:], pendulum_v1_step(x[:-1], u), rtol=1e-5, atol=1e-5)
    again = kgym.collect("Pendulum-v1", 4, seed=3)
    np.testing.assert_array_equal(again.x_flat, data.x_flat)
    np.testing.assert_array_equal(again.u_flat, data.u_flat)
    # A policy with no noise: its inputs exactly (clipped to the box); max_steps cuts the episode.
    calm = kgym.collect(env, 2, policy=lambda x: [-5.0 * x[0]], noise=0.0, max_steps=7)
    assert np.all(calm.lengths == 7)
    x, u = calm.trajectory(0)
    np.testing.assert_allclose(u[:, 0], np.clip(-5.0 * x[:-1, 0], -2, 2), rtol=1e-12)
    starts = kgym.reset_states(env, 3, seed=3)
    np.testing.assert_array_equal(starts, data.x_flat[data.window_starts(np.arange(3))[0]])
    # The environment's reset options set the start box.
    near = {"x_init": 0.5, "y_init": 1.0}
    starts = kgym.reset_states(env, 200, seed=0, reset_options=near)
    assert np.all(np.abs(starts) <= [0.5, 1.0]) and np.abs(starts[:, 0]).max() > 0.45
    first = kgym.collect(env, 5, max_steps=3, seed=0, reset_options=near)
    np.testing.assert_array_equal(first.x_flat[first.window_starts(np.arange(5))[0]], starts[:5])


def test_a_model_file_records_the_environment_and_runs_on_it(tmp_path):
    from koopfast.baselines import fit_dmdc

    plant = kgym.plant("Pendulum-v1")
    model = koopfast.load(fit_dmdc(kgym.collect(plant.env, 20, seed=0)).save(tmp_path / "pendulum.npz"))
    assert model.system["name"] == "Pendulum-v1" and model.system["metadata"]["env_id"] == "Pendulum-v1"
    lqr = koopfast.design_lqr(koopfast.plant_linearisation(plant, 0.05), Q=[10.0, 1.0], u_max=plant.u_max)
    run = koopfast.closed_loop(model, lqr, [[0.2, 0.0]], 60, system=plant)
    assert np.isfinite(run.settling_time[0]) and np.abs(run.inputs).max() <= 2.0


def test_environments_that_cannot_be_plants_get_named_errors():
    with pytest.raises(InvalidInputError, match=r"env: CartPole-v1 has a Discrete action space"):
        kgym.plant("CartPole-v1")
    with pytest.raises(InvalidInputError, match=r"env: cannot make 'NoSuchEnv-v0'"):
        kgym.plant("NoSuchEnv-v0")
    with pytest.raises(InvalidInputError, match=r"env: expected a gymnasium environment or its id, got int"):
        kgym.collect(3, 2)

    class Hidden(gymnasium.Env):
        """A continuous-action environment that keeps its state to itself."""

        action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,))
        observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (2,))
        dt = 0.1

        def reset(self, *, seed=None, options=None):
            return np.zeros(2, dtype=np.float32), {}

    with pytest.raises(InvalidInputError, match=r"env: the state of Hidden cannot be set"):
        kgym.plant(Hidden())
    for kwargs, match in (
        ({"n_trajectories": 0}, "n_trajectories: expected an integer >= 1, got 0"),
        ({"n_trajectories": 2, "noise": -1.0}, "noise: expected None or a finite number >= 0, got -1.0"),
        ({"n_trajectories": 2, "max_steps": 0}, "max_steps: expected None or an integer >= 1, got 0"),
        ({"n_trajectories": 2, "policy": 3}, "policy: expected None or a callable x -> u, got int"),
    ):
        with pytest.raises(InvalidInputError, match=match):
            kgym.collect("Pendulum-v1", **kwargs)


def test_a_mujoco_plant_steps_as_the_simulator():
    pytest.importorskip("mujoco")
    env = gymnasium.make("InvertedPendulum-v5")
    plant = kgym.plant(env)
    assert plant.state_names == ["slider", "hinge", "slider_dot", "hinge_dot"] and plant.input_names == ["slide"]
    assert plant.metadata["mujoco"] and plant.env_dt == 0.04
    np.testing.assert_array_equal(plant.u_max, [3.0])
    data = kgym.collect(env, 30, seed=0)
    lengths = data.lengths
    assert lengths.min() >= 1 and len(set(lengths.tolist())) > 1  # ragged: each ends when the pole falls
    for i in range(len(data)):
        x, u = data.trajectory(i)
        # The environment ends an episode at the first state with |hinge| > 0.2 (or its time limit).
        assert np.all(np.abs(x[:-1, 1]) <= 0.2) and abs(x[-1, 1]) > 0.2
        # The plant's step from each recorded state gives the next (MuJoCo's warm start aside).
        np.testing.assert_allclose(plant.advance(x[:-1], u, 0.04), x[1:], atol=1e-6)
    # The plant steps its own copy: the environment's state is untouched by it.
    env.reset(seed=5)
    before = env.unwrapped.data.qpos.copy()
    plant.advance(np.ones((2, 4)) * 0.1, np.zeros((2, 1)), 0.04)
    np.testing.assert_array_equal(env.unwrapped.data.qpos, before)


def test_import_koopfast_does_not_import_gymnasium():
    code = "import sys, koopfast; print('gymnasium' in sys.modules, 'mujoco' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False False"


@pytest.mark.slow
@pytest.mark.parametrize("script", ["gym_inverted_pendulum.py", "gym_pendulum.py"])
def test_the_gym_examples_run(script):
    pytest.importorskip("torch")
    if script == "gym_inverted_pendulum.py":
        pytest.importorskip("mujoco")
    command = [sys.executable, str(ROOT / "examples" / script), "--quick"]
    run = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    # The examples print what the default rollout fit's probe decided.
    assert "rollout fit: {'probe': {'validation_before'" in run.stdout
    assert "| RLDK |" in run.stdout and "| exact linearisation |" in run.stdout and "| DMDc |" in run.stdout
