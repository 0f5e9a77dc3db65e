"""Model predictive control on learned models: against the discrete LQR where the two must agree
(no bounds, the Riccati terminal weight), bounds held in closed loop, the file round trip, thread
invariance, and bad settings named."""

import numpy as np
import pytest
from test_control import pendulum_linearisation

import koopfast
from koopfast import InvalidInputError, Pendulum
from koopfast.mpc import design_mpc


@pytest.fixture(scope="module")
def linear():
    return pendulum_linearisation()


@pytest.mark.parametrize("predictor", ["lifted", "linearised", "corrected"])
@pytest.mark.parametrize("horizon", [1, 20])
def test_without_bounds_the_first_input_is_the_discrete_lqr_input(linear, predictor, horizon):
    lqr = koopfast.design_lqr(linear, Q=[10.0, 1.0], R=0.1, method="discrete", design="linearised")
    mpc = design_mpc(linear, Q=[10.0, 1.0], R=0.1, horizon=horizon, predictor=predictor)
    np.testing.assert_allclose(mpc.terminal, lqr.riccati, rtol=1e-12)
    x = np.random.default_rng(0).uniform(-0.5, 0.5, (6, 2))
    np.testing.assert_allclose(mpc(x), lqr(x), rtol=1e-8, atol=1e-10)


def test_bounds_hold_in_the_closed_loop_on_the_plant(linear):
    mpc = design_mpc(linear, Q=[10.0, 1.0], R=0.1, horizon=20, u_max=0.4, du_max=0.02)
    x0 = np.array([[1.0, 0.0], [-0.8, 0.3], [0.5, -0.5]])
    run = koopfast.closed_loop(linear, mpc, x0, 1500, system=Pendulum(), check_system=False)
    assert np.all(np.abs(run.inputs) <= 0.4)
    assert np.all(np.abs(np.diff(run.inputs, axis=1)) <= 0.02 + 1e-12)
    assert np.abs(run.inputs[:, 0] - mpc.targets(linear).u_ref).max() <= 0.02 + 1e-12  # from u_ref
    assert np.abs(run.states[:, -1]).max() < 0.05


def test_a_soft_state_bound_is_kept_where_an_lqr_runs_past_it(linear):
    x0 = np.array([[-0.3, 0.0]])  # swings towards θ = 0 with θ̇ > 0
    mpc = design_mpc(linear, Q=[10.0, 1.0], R=0.1, horizon=40, u_max=0.4, x_max=[np.inf, 0.2])
    lqr = koopfast.design_lqr(linear, Q=[10.0, 1.0], R=0.1, method="discrete", u_max=0.4)
    bounded = koopfast.closed_loop(linear, mpc, x0, 500, system=Pendulum(), check_system=False)
    free = koopfast.closed_loop(linear, lqr, x0, 500, system=Pendulum(), check_system=False)
    assert free.states[..., 1].max() > 0.3
    assert bounded.states[..., 1].max() < 0.2 * 1.05


def test_it_tracks_a_reference_trajectory(linear):
    t = np.arange(801) * linear.dt
    reference = np.stack([0.2 * np.sin(t), 0.2 * np.cos(t)], axis=1)
    mpc = design_mpc(linear, Q=[100.0, 1.0], R=0.01, horizon=30, reference=reference, u_max=2.0)
    run = koopfast.closed_loop(linear, mpc, reference[:1], 800, system=Pendulum(), check_system=False)
    error = np.sqrt(np.mean((run.states[0, 1:, 0] - reference[1:, 0]) ** 2))
    assert error < 0.1 * 0.2, error  # a tenth of the amplitude; u = 0 would miss it by about all of it


def test_the_controller_round_trips_through_the_model_file_and_threads(linear, tmp_path):
    mpc = design_mpc(linear, Q=[10.0, 1.0], horizon=15, u_max=0.5, x_min=[-1.0, -np.inf], x_max=[1.0, np.inf])
    back = koopfast.load_controller(linear.save(tmp_path / "m.npz", controller=mpc))
    assert type(back).__name__ == "MPCController" and back.horizon == 15
    x0 = np.random.default_rng(1).uniform(-1, 1, (40, 2))  # more than one block of lanes
    one = koopfast.closed_loop(linear, back, x0, 200, system=Pendulum(), check_system=False, threads=1)
    two = koopfast.closed_loop(linear, mpc, x0, 200, system=Pendulum(), check_system=False, threads=2)
    np.testing.assert_array_equal(one.states, two.states)
    np.testing.assert_array_equal(back(x0[:3]), mpc(x0[:3]))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"horizon": 0}, "horizon"),
        ({"u_max": 1.0, "u_min": 2.0}, r"u_min: u_min\[0\] = 2 exceeds u_max\[0\] = 1"),
        ({"u_max": -1.0}, "u_max: expected values >= 0"),
        ({"u_min": np.nan}, "u_min: expected a scalar or 1 values"),
        ({"reference": np.zeros((5, 3))}, "reference: expected a state"),
        ({"predictor": "nonlinear"}, "predictor: expected one of"),
        ({"x_min": [1.0, 0.0], "x_max": [0.0, 1.0]}, "x_min: must not exceed x_max"),
        ({"du_max": -1.0}, r"du_max: expected 1 values >= 0, got \[-1.0\]"),
        ({"predictor": "exact"}, "plant: the .* predictors need plant="),
        ({"predictor": "local"}, "plant: the .* predictors need plant="),
        ({"plant": Pendulum()}, "plant: the .* predictors need plant="),
        ({"predictor": "exact", "plant": koopfast.CartPole()}, "plant: has 4 states"),
        ({"reference": np.zeros((5, 2)), "u_ref": np.zeros((4, 1))}, "u_ref: expected"),
    ],
)
def test_bad_settings_are_named(linear, kwargs, message):
    with pytest.raises(InvalidInputError, match=message):
        design_mpc(linear, **kwargs)


@pytest.mark.parametrize(
    ("u_min", "u_max", "low", "high"),
    [(-2.0, -1.0, -2.0, -1.0), (0.1, 0.5, 0.1, 0.5), (0.0, None, 0.0, np.inf), (None, 0.3, -0.3, 0.3)],
)
def test_any_input_range_clips_a_one_step_mpc_as_its_scalar_qp_does(linear, u_min, u_max, low, high, tmp_path):
    # Horizon 1 and one input: the QP is a convex quadratic in u alone, so its solution is the
    # unconstrained one (the discrete LQR input, test_without_bounds_…) clipped to the range,
    # here one that excludes zero, a one-sided one and a magnitude bound; so after a file round trip.
    lqr = koopfast.design_lqr(linear, Q=[10.0, 1.0], R=0.1, method="discrete", design="linearised")
    mpc = design_mpc(linear, Q=[10.0, 1.0], R=0.1, horizon=1, u_min=u_min, u_max=u_max)
    x = np.random.default_rng(2).uniform(-0.5, 0.5, (40, 2))
    expected = np.clip(lqr(x), low, high)
    assert np.any(expected != lqr(x))  # the range binds at some states
    np.testing.assert_allclose(mpc(x), expected, rtol=1e-8, atol=1e-10)
    back = koopfast.load_controller(linear.save(tmp_path / "m.npz", controller=mpc))
    np.testing.assert_allclose(back(x), expected, rtol=1e-8, atol=1e-10)


def test_on_a_python_plant_it_runs_as_on_the_rust_plant(linear):
    """The law keeps each trajectory's memory between the Python plant's steps: its warm start,
    its last input (the rate bound) and the reference's time."""
    from reference import pendulum_f

    mine = koopfast.PythonSystem(pendulum_f, 2, 1, name="my_pendulum")
    t = np.arange(301) * linear.dt
    reference = np.stack([0.3 * np.sin(2 * t), 0.6 * np.cos(2 * t)], axis=1)
    mpc = design_mpc(linear, Q=[100.0, 1.0], R=0.01, horizon=25, reference=reference, u_max=1.0, du_max=0.05)
    x0 = np.array([[0.0, 0.0], [0.2, -0.1]])
    rust = koopfast.closed_loop(linear, mpc, x0, 300, system=Pendulum(), check_system=False)
    python = koopfast.closed_loop(linear, mpc, x0, 300, system=mine, check_system=False)
    np.testing.assert_allclose(python.inputs, rust.inputs, rtol=0, atol=1e-7)
    np.testing.assert_allclose(python.states, rust.states, rtol=0, atol=1e-7)
    assert np.abs(np.diff(python.inputs, axis=1)).max() <= 0.05 + 1e-12


@pytest.mark.parametrize("predictor", ["exact", "local"])
def test_the_plant_predictors_at_the_equilibrium_are_the_plants_discrete_lqr(linear, predictor):
    """The plant's RK4 step linearised at the origin is the exact discretisation `linear` to
    O((ω dt)⁵): without bounds and near the origin the first input is that LQR's."""
    lqr = koopfast.design_lqr(linear, Q=[10.0, 1.0], R=0.1, method="discrete", design="linearised")
    mpc = design_mpc(linear, Q=[10.0, 1.0], R=0.1, horizon=20, predictor=predictor, plant=Pendulum())
    np.testing.assert_allclose(mpc.terminal, lqr.riccati, rtol=1e-6)
    x = np.random.default_rng(0).uniform(-1e-3, 1e-3, (4, 2))
    np.testing.assert_allclose(mpc(x), lqr(x), rtol=1e-5)


def test_the_rust_and_python_jacobians_of_a_plant_share_one_central_difference_rule(linear):
    """The local predictor's Jacobian (Rust) and `plant_linearisation`'s (Python) take the same
    steps on the same RK4 map: without bounds, with the Riccati terminal weight of the Python
    linearisation, the MPC's first input is that LQR's to rounding, not to O(h²)."""
    from koopfast.control import central_steps

    np.testing.assert_array_equal(central_steps(np.array([0.0, -0.5, 3.0])), [1e-6, 1e-6, 3e-6])
    exact = koopfast.plant_linearisation(Pendulum(), linear.dt)
    lqr = koopfast.design_lqr(exact, Q=[10.0, 1.0], R=0.1, method="discrete", design="linearised")
    mpc = design_mpc(linear, Q=[10.0, 1.0], R=0.1, horizon=20, predictor="local", plant=Pendulum())
    np.testing.assert_allclose(mpc.terminal, lqr.riccati, rtol=1e-12)
    x = np.random.default_rng(0).uniform(-1e-4, 1e-4, (4, 2))
    np.testing.assert_allclose(mpc(x), lqr(x), rtol=1e-9, atol=1e-12)


def test_the_corrected_predictor_is_the_time_varying_linearisation_of_the_model():
    """First input of the corrected predictor without bounds against the same LTV least squares
    written in numpy: nominal states from `model.rollout` under the feed-forward inputs, Jacobians
    of one rollout step by central differences, the quadratic cost minimised by `lstsq`."""
    from reference import random_model

    model = random_model("rldk", "tanh", n_observables=3)
    n, N = model.n_states, 8
    t = np.arange(40) * model.dt
    reference = np.stack([0.3 * np.sin(3 * t), 0.9 * np.cos(3 * t)], axis=1) + model.x_eq
    Q, R = np.diag([10.0, 1.0]), np.array([[0.1]])
    mpc = design_mpc(model, Q=Q, R=R, horizon=N, reference=reference, terminal=Q, predictor="corrected")
    x0 = reference[0] + np.array([0.05, -0.1])
    step = lambda x, u: model.rollout(x[None], np.reshape(u, (1, 1, 1)), on_diverge="raise")[0, 1]  # noqa: E731
    u_bar = mpc.feedforward(model, reference)[:N, 0]
    x_bar, A, B = [x0], [], []
    for k in range(N):
        x, u, h = x_bar[-1], u_bar[k], 1e-6
        A.append(np.stack([(step(x + e, u) - step(x - e, u)) / (2 * h) for e in np.eye(n) * h], axis=1))
        B.append((step(x, u + h) - step(x, u - h)) / (2 * h))
        x_bar.append(step(x, u))
    theta = np.zeros((N * n, N))
    for j in range(N):
        block = B[j]
        for k in range(j, N):
            block = block if k == j else A[k] @ block
            theta[k * n : (k + 1) * n, j] = block
    free = np.concatenate(x_bar[1:]) - theta @ u_bar
    rows = np.concatenate(reference[1 : N + 1])
    sq = np.sqrt
    lhs = np.vstack([np.kron(np.eye(N), sq(Q)) @ theta, sq(R[0, 0]) * np.eye(N)])
    rhs = np.concatenate([np.kron(np.eye(N), sq(Q)) @ (rows - free), sq(R[0, 0]) * u_bar])
    want = np.linalg.lstsq(lhs, rhs, rcond=None)[0][0]
    np.testing.assert_allclose(mpc(x0[None])[0, 0], want, rtol=1e-6)


def test_the_time_varying_predictors_round_trip_and_do_not_depend_on_threads(linear, tmp_path):
    from reference import random_model

    model = random_model("rldk", "tanh", n_observables=3)
    t = np.arange(121) * model.dt
    reference = np.stack([0.4 * np.sin(t), 0.4 * np.cos(t)], axis=1) + model.x_eq
    x0 = model.x_eq + np.random.default_rng(2).uniform(-0.2, 0.2, (20, 2))
    for design, plant in ((model, None), (linear, Pendulum())):
        kind = "corrected" if plant is None else "exact"
        mpc = design_mpc(design, Q=[10.0, 1.0], horizon=10, u_max=2.0, predictor=kind, plant=plant, reference=reference)
        back = koopfast.load_controller(design.save(tmp_path / f"{kind}.npz", controller=mpc))
        assert back.predictor == kind and (back.plant is None) == (plant is None)
        one = koopfast.closed_loop(design, back, x0, 120, system=Pendulum(), check_system=False, threads=1)
        two = koopfast.closed_loop(design, mpc, x0, 120, system=Pendulum(), check_system=False, threads=2)
        np.testing.assert_array_equal(one.states, two.states)
        assert np.all(np.abs(one.inputs) <= 2.0)


def test_the_feed_forward_moves_the_map_along_the_reference(linear):
    t = np.arange(50) * linear.dt
    reference = np.stack([0.5 * np.sin(2 * t), np.cos(2 * t)], axis=1)
    u = design_mpc(linear, reference=reference).feedforward(linear, reference)
    B = linear.B[:2]
    want = np.linalg.lstsq(B, (reference[1:] - reference[:-1] @ linear.K.T).T, rcond=None)[0].T
    np.testing.assert_allclose(u[:-1], want, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(
        u[-1], np.linalg.lstsq(B, reference[-1] - linear.K @ reference[-1], rcond=None)[0], atol=1e-9
    )


def test_the_law_is_built_once_per_design_and_again_when_a_setting_changes(linear, tmp_path, monkeypatch):
    # design_mpc's check builds the law; calls, a session, a loop on the model and the C export of
    # the same design and targets reuse it; a changed setting or other targets build it again.
    from koopfast.mpc import MPCController

    builds = []
    build = MPCController.native_law
    monkeypatch.setattr(MPCController, "native_law", lambda self, *a: builds.append(1) or build(self, *a))
    mpc = design_mpc(linear, Q=[10.0, 1.0], R=0.1, horizon=10, u_max=0.5)
    x = np.array([[0.3, 0.0], [-0.2, 0.1]])
    first = mpc(x)
    mpc(x)
    mpc.session(2)(x)
    koopfast.closed_loop(linear, mpc, x, 5)
    koopfast.export_c(mpc, tmp_path / "c")
    assert len(builds) == 1
    koopfast.closed_loop(linear, mpc, x, 5, x_ref=[0.1, 0.0])
    assert len(builds) == 2
    mpc.u_max = np.array([0.1])
    tighter = mpc(x)
    assert len(builds) == 3
    assert np.abs(first).max() > 0.1 and np.abs(tighter).max() <= 0.1 + 1e-12  # the new bound, not the kept law's
