"""A controller stepped by the caller's own loop (`Controller.session`, `delay_session`): the same
inputs as koopfast's loops, given the states those loops saw; the memory it keeps (rate bounds, a
reference's time, the applied input); and every solver failure counted, warned of or raised."""

import warnings
from dataclasses import replace

import numpy as np
import pytest
from reference import pendulum_f, random_model
from test_control import pendulum_linearisation

import koopfast
from koopfast import InvalidInputError, Pendulum, SolverError, SolverWarning
from koopfast.baselines import fit_dmdc
from koopfast.delays import delay_closed_loop, delay_session
from koopfast.montecarlo import monte_carlo

X0 = np.array([[1.0, 0.0], [-0.8, 0.3], [0.5, -0.5]])
N_STEPS = 200


def _controllers():
    """(name, model, controller) for every kind and predictor, on a linear and a lifted model."""
    linear, lifted = pendulum_linearisation(), random_model(n_observables=5)
    t = np.arange(N_STEPS + 1) * linear.dt
    path = np.stack([0.3 * np.sin(2 * t), 0.6 * np.cos(2 * t)], axis=1)
    bounds = dict(Q=[10.0, 1.0], R=0.1, u_max=0.4, du_max=0.02)
    out = []
    for name, model in (("linear", linear), ("lifted", lifted)):
        out += [
            (f"{name} lqr linearised", model, koopfast.design_lqr(model, Q=[10, 1], R=0.1, u_max=2.0)),
            (f"{name} mpc lifted tracking", model, koopfast.design_mpc(model, horizon=20, reference=path, **bounds)),
            (f"{name} mpc linearised", model, koopfast.design_mpc(model, horizon=10, predictor="linearised", **bounds)),
            (f"{name} mpc corrected", model, koopfast.design_mpc(model, horizon=10, predictor="corrected", **bounds)),
        ]
    lifted_lqr = koopfast.design_lqr(lifted, Q=[10, 1], R=0.1, design="lifted", method="discrete", u_max=2.0)
    out.append(("lifted lqr lifted", lifted, lifted_lqr))
    for predictor in ("exact", "local"):
        mpc = koopfast.design_mpc(linear, horizon=10, predictor=predictor, plant=Pendulum(), **bounds)
        out.append((f"linear mpc {predictor}", linear, mpc))
    return out


CONTROLLERS = _controllers()


@pytest.mark.parametrize("plant", ["built-in", "python"])
@pytest.mark.parametrize("case", CONTROLLERS, ids=[c[0] for c in CONTROLLERS])
def test_the_session_gives_the_inputs_the_loop_applied(case, plant):
    _, model, controller = case
    system = Pendulum() if plant == "built-in" else koopfast.PythonSystem(pendulum_f, 2, 1, name="my_pendulum")
    run = koopfast.closed_loop(model, controller, X0, N_STEPS, system=system, check_system=False)
    assert np.all(np.isfinite(run.inputs))
    # All trajectories at once, and one session per trajectory stepped alone.
    session = controller.session(len(X0))
    together = np.stack([session(run.states[:, k]) for k in range(N_STEPS)], axis=1)
    np.testing.assert_allclose(together, run.inputs, rtol=0, atol=1e-12)
    for i in range(len(X0)):
        alone = controller.session()
        got = np.stack([alone(run.states[i, k]) for k in range(N_STEPS)])
        np.testing.assert_allclose(got, run.inputs[i], rtol=0, atol=1e-12)
    assert session.step == N_STEPS and all(np.all(c == 0) for c in session.failures.values())
    # reset: a fresh start, the same inputs again.
    session.reset()
    np.testing.assert_allclose(session(run.states[:, 0]), run.inputs[:, 0], rtol=0, atol=1e-12)
    assert session.step == 1


def test_the_rate_bound_holds_across_calls_where_the_memoryless_call_forgets():
    model = pendulum_linearisation()
    mpc = koopfast.design_mpc(model, Q=[10.0, 1.0], R=0.1, horizon=20, u_max=2.0, du_max=0.1)
    states = [[0, 0], [1, 0], [1, 0], [-1, 0.5], [-1, 0.5]]
    session = mpc.session()
    inputs = np.array([session(x)[0] for x in states])
    assert np.abs(np.diff(inputs)).max() <= 0.1 + 1e-12 and abs(inputs[0]) <= 0.1 + 1e-12
    memoryless = np.array([mpc(x)[0] for x in states])  # each call a first step: from u_ref = 0
    assert np.abs(np.diff(memoryless)).max() > 0.1 + 1e-6


def test_the_applied_input_is_where_the_rate_bound_starts():
    model = pendulum_linearisation()
    mpc = koopfast.design_mpc(model, Q=[10.0, 1.0], R=0.1, horizon=20, u_max=2.0, du_max=0.1)
    session = mpc.session()
    first = session([1.0, 0.0])
    session.applied([0.8])  # the actuator gave 0.8, not what was asked
    second = session([1.0, 0.0])
    assert abs(second[0] - 0.8) <= 0.1 + 1e-12 and abs(second[0] - first[0]) > 0.1
    with pytest.raises(InvalidInputError, match=r"u: expected \(1, 1\)"):
        session.applied([0.1, 0.2])
    with pytest.raises(InvalidInputError, match="u holds a non-finite value"):
        session.applied([np.nan])


def test_a_batch_session_steps_the_trajectories_it_is_given():
    model = pendulum_linearisation()
    mpc = koopfast.design_mpc(model, Q=[10.0, 1.0], R=0.1, horizon=20, u_max=2.0, du_max=0.1)
    session, alone = mpc.session(3), [mpc.session() for _ in range(3)]
    x = np.array([[1.0, 0.0], [0.5, 0.2], [-1.0, 0.0]])
    np.testing.assert_array_equal(session(x), np.stack([a(x[i]) for i, a in enumerate(alone)]))
    # Trajectory 1 ended: only 2 and 0 step on, each with its own memory.
    np.testing.assert_array_equal(session(x[[2, 0]], [2, 0]), np.stack([alone[2](x[2]), alone[0](x[0])]))
    for bad, match in (((x[:2], None), "trajectories"), ((x[:1], [5]), "trajectories"), ((x[:, :1], None), "x:")):
        with pytest.raises(InvalidInputError, match=match):
            session(*bad)
    with pytest.raises(InvalidInputError, match="x holds a non-finite value"):
        session(np.full((3, 2), np.nan))
    with pytest.raises(InvalidInputError, match="on_failure"):
        mpc.session(on_failure="loud")


def _failing_mpc(**changes):
    model = pendulum_linearisation()
    mpc = koopfast.design_mpc(model, Q=[10.0, 1.0], R=0.1, horizon=20, u_max=0.4, du_max=0.05)
    return model, replace(mpc, **changes)


def test_a_qp_at_its_iteration_limit_is_counted_warned_and_holds_the_last_input():
    model, mpc = _failing_mpc(max_iterations=1)  # the bound is active on many steps from here
    session = mpc.session()
    with pytest.warns(SolverWarning, match="solve failed in 1 of 1 trajectories: 0 \\(1 steps\\)"):
        u = session([1.0, 0.0])
    assert session.failures["iteration_limit"].tolist() == [1] and u[0] == mpc.targets(model).u_ref[0]
    with pytest.raises(SolverError, match="solve failed"):
        mpc.session(on_failure="raise")([1.0, 0.0])
    quiet = mpc.session(on_failure="ignore")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        quiet([1.0, 0.0])
    assert quiet.failures["iteration_limit"].tolist() == [1]
    # The loops count them per trajectory and warn, or raise, after the run.
    with pytest.warns(SolverWarning, match="solve failed"):
        run = koopfast.closed_loop(model, mpc, X0, 50, system=Pendulum(), check_system=False)
    assert np.all(run.solver_failures > 0) and run.solver_failures.shape == (3,)
    with pytest.raises(SolverError):
        koopfast.closed_loop(model, mpc, X0, 50, system=Pendulum(), check_system=False, on_failure="raise")
    mine = koopfast.PythonSystem(pendulum_f, 2, 1, name="my_pendulum")
    with pytest.warns(SolverWarning):
        python = koopfast.closed_loop(model, mpc, X0, 50, system=mine, check_system=False)
    np.testing.assert_array_equal(python.solver_failures, run.solver_failures)
    with pytest.warns(SolverWarning):
        on_model = koopfast.closed_loop(model, mpc, X0, 50)
    assert np.all(on_model.solver_failures > 0)
    with pytest.warns(SolverWarning):
        mc = monte_carlo(model, mpc, Pendulum(), 50, x0=X0)
    np.testing.assert_array_equal(mc.solver_failures, run.solver_failures)
    assert mc.solver_failed_fraction == 1.0
    # A solved MPC counts none.
    _, solved = _failing_mpc()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        clean = koopfast.closed_loop(model, solved, X0, 50, system=Pendulum(), check_system=False)
    assert np.all(clean.solver_failures == 0)


def test_an_infeasible_qp_is_counted_and_the_held_input_stays_within_the_bounds():
    _, mpc = _failing_mpc()
    session = mpc.session()
    session([0.1, 0.0])
    session.applied([2.0])  # outside |u| <= 0.4: with |du| <= 0.05 no input is feasible
    with pytest.warns(SolverWarning):
        u = session([0.1, 0.0])
    assert session.failures["infeasible"].tolist() == [1] and u[0] == 0.4  # 2.0 held, within the bound
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        session([0.1, 0.0])  # from 0.4 it is feasible again: no new failure, no warning
    assert sum(c.sum() for c in session.failures.values()) == 1


def test_a_non_finite_prediction_is_counted():
    _, mpc = _failing_mpc()
    session = mpc.session()
    with pytest.warns(SolverWarning):
        u = session([1e308, 1e308])  # finite, but its prediction overflows
    assert session.failures["non_finite"].tolist() == [1] and np.all(np.isfinite(u))


def test_a_hessian_that_cannot_be_factorised_is_counted():
    # The local predictor at the pendulum's rest state with a step of 1000 s: the nominal states stay
    # at rest (f(0, 0) = 0), but the Jacobians' powers over 40 steps overflow the Hessian.
    model = koopfast.KoopmanModel(
        "linear", 2, 1, 1000.0, np.eye(2), np.ones((2, 1)), np.zeros(2), np.zeros(2), np.ones(2)
    )
    mpc = koopfast.design_mpc(
        model, R=1.0, horizon=40, predictor="local", plant=Pendulum(), terminal=np.eye(2), u_ref=0.0
    )
    session = mpc.session()
    with pytest.warns(SolverWarning):
        u = session([0.0, 0.0])
    assert session.failures["factorisation"].tolist() == [1] and u.tolist() == [0.0]


def test_the_delay_session_gives_the_inputs_of_the_delay_loop():
    plant = koopfast.DcMotor()
    rng = np.random.default_rng(0)
    x0, u = rng.uniform(-1, 1, (40, 2)), rng.uniform(-1, 1, (40, 200, 1))
    data = koopfast.delay_dataset(koopfast.simulate(plant, x0, u, 0.01)[..., 1:], u, 0.01, delays=2)
    model = fit_dmdc(data)
    Q = [1.0] + [0.0] * (model.n_states - 1)
    mpc = koopfast.design_mpc(model, Q=Q, R=0.01, horizon=20, u_max=1.0, du_max=0.2, reference=[0.3] * model.n_states)
    starts = np.array([[-0.1, 0.1], [0.2, 0.0]])
    run = delay_closed_loop(model, mpc, plant, starts, 100, [[0.0, 1.0]], delays=2, u_past=0.1)
    session = delay_session(model, mpc, 1, delays=2, u_past=0.1, batch=2)
    # The loop's plant states before its first controlled step: two steps of u_past.
    x = starts.copy()
    for _ in range(2):
        np.testing.assert_array_equal(session(x[:, 1:]), [[0.1], [0.1]])
        x = koopfast.simulate(plant, x, np.full((2, 1, 1), 0.1), 0.01)[:, 1]
    np.testing.assert_allclose(x, run.states[:, 0], rtol=0, atol=1e-14)
    got = np.stack([session(run.outputs[:, k]) for k in range(100)], axis=1)
    np.testing.assert_allclose(got, run.inputs, rtol=0, atol=1e-12)
    np.testing.assert_allclose(session.embedded, run.embedded[:, -2], rtol=0, atol=1e-12)
    assert np.all(run.solver_failures == 0)
    one = delay_session(model, mpc, 1, delays=2)
    with pytest.raises(InvalidInputError, match="y: expected finite outputs"):
        one([0.1, 0.2])
    with pytest.raises(InvalidInputError, match="model: a model on ζ"):
        delay_session(model, mpc, 1, delays=1)
