"""Batched RK4 simulation: parity with independent references, convergence order, invariants,
determinism, noise, and every bad-input case."""

import numpy as np
import pytest
from reference import REFERENCE_F, pendulum_f, rk4
from scipy.integrate import solve_ivp

import koopfast
from koopfast import (
    CartPole,
    DcMotor,
    DivergenceError,
    Duffing,
    InvalidInputError,
    NonFiniteWarning,
    Pendulum,
    VanDerPol,
)

SYSTEMS = [Pendulum(), Pendulum(g=9.0, length=1.3, damping=0.2), VanDerPol(mu=1.5), Duffing(), CartPole(), DcMotor()]


def random_inputs(system, batch, n_steps, seed=0, scale=1.0):
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(-2, 2, (batch, system.n_states)) * scale
    u = rng.uniform(-1, 1, (batch, n_steps, system.n_inputs))
    return x0, u


@pytest.mark.parametrize("system", SYSTEMS, ids=repr)
def test_matches_numpy_rk4(system):
    x0, u = random_inputs(system, 37, 300, scale=0.5 if system.name in ("cart_pole", "dc_motor") else 1.0)
    got = koopfast.simulate(system, x0, u, 0.01)
    ref_f = REFERENCE_F[system.name]
    expected = rk4(lambda x, v: ref_f(x, v, **system.parameters()), x0, u, 0.01)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
    assert got.dtype == np.float64 and got.flags.c_contiguous


def test_matches_solve_ivp_at_rk4_truncation_level():
    """Per zero-order-hold interval, a tight solve_ivp is the exact flow; RK4's local error is O(dt^5)."""
    system, dt = Pendulum(), 0.01
    x0, u = random_inputs(system, 4, 50, seed=3)
    got = koopfast.simulate(system, x0, u, dt)
    for b in range(4):
        x = x0[b].copy()
        for k in range(50):
            uk = u[b, k]
            sol = solve_ivp(lambda t, y, uk=uk: pendulum_f(y, uk), (0, dt), x, method="DOP853", rtol=1e-13, atol=1e-13)
            x = sol.y[:, -1]
        # 50 steps of local error ~ dt^5 * |f''''| ~ 1e-10 * O(1): the global error is ~1e-9 or below.
        np.testing.assert_allclose(got[b, -1], x, rtol=0, atol=2e-9)


def test_rk4_is_fourth_order():
    system, t_end = Pendulum(), 2.0
    x0 = np.array([[1.5, 0.3]])
    exact = solve_ivp(
        lambda t, y: pendulum_f(y, np.zeros(1)), (0, t_end), x0[0], method="DOP853", rtol=1e-13, atol=1e-13
    ).y[:, -1]
    errors = []
    for dt in (0.1, 0.05, 0.025):
        n = round(t_end / dt)
        x = koopfast.simulate(system, x0, np.zeros((1, n, 1)), dt)
        errors.append(np.max(np.abs(x[0, -1] - exact)))
    ratios = [errors[i] / errors[i + 1] for i in range(2)]
    assert all(14 < r < 18 for r in ratios), (errors, ratios)


def test_undamped_pendulum_conserves_energy():
    system = Pendulum()
    x0 = np.array([[1.0, 0.0], [2.0, 1.0], [-0.5, 0.8]])
    x = koopfast.simulate(system, x0, np.zeros((3, 10_000, 1)), 0.01)  # 100 s
    energy = 0.5 * x[..., 1] ** 2 - (9.81 / 5.0) * np.cos(x[..., 0])
    drift = np.max(np.abs(energy - energy[:, :1]))
    assert drift < 1e-7, drift


@pytest.mark.parametrize(
    "noise", [{}, {"process_noise_var": 1e-3}, {"process_noise_var": 1e-3, "measurement_noise_var": 1e-4}]
)
def test_thread_count_invariance(noise):
    system = Pendulum()
    x0, u = random_inputs(system, 203, 40)
    runs = [koopfast.simulate(system, x0, u, 0.01, seed=11, threads=t, **noise) for t in (1, 2, 3, None)]
    for r in runs[1:]:
        assert np.array_equal(r, runs[0])


def test_seed_determines_noise_and_trajectories_are_independent_of_batch_position():
    system = Pendulum()
    x0, u = random_inputs(system, 70, 30)
    a = koopfast.simulate(system, x0, u, 0.01, process_noise_var=1e-3, seed=5)
    b = koopfast.simulate(system, x0, u, 0.01, process_noise_var=1e-3, seed=5)
    c = koopfast.simulate(system, x0, u, 0.01, process_noise_var=1e-3, seed=6)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    # Trajectory i's noise is keyed by (seed, i): the first 40 of a batch are unchanged by dropping the rest.
    head = koopfast.simulate(system, x0[:40], u[:40], 0.01, process_noise_var=1e-3, seed=5)
    assert np.array_equal(head, a[:40])


def test_process_noise_enters_every_step_with_the_given_variance():
    system, dt, var = Pendulum(), 0.01, 1e-3
    x0, u = random_inputs(system, 4000, 5, seed=1)
    noisy = koopfast.simulate(system, x0, u, dt, process_noise_var=var, seed=2)
    # One-step residuals against a noise-free step from the noisy state are the injected noise.
    clean_step = rk4(lambda x, v: pendulum_f(x, v), noisy[:, :-1].reshape(-1, 2), u.reshape(-1, 1, 1), dt)[:, 1]
    residual = noisy[:, 1:].reshape(-1, 2) - clean_step
    assert np.allclose(residual.mean(axis=0), 0, atol=3 * np.sqrt(var / residual.shape[0]) * 2)
    np.testing.assert_allclose(residual.var(axis=0), var, rtol=0.05)
    assert abs(np.corrcoef(residual.T)[0, 1]) < 0.03


def test_measurement_noise_is_not_fed_back():
    system = Pendulum()
    x0, u = random_inputs(system, 3000, 20, seed=4)
    clean = koopfast.simulate(system, x0, u, 0.01)
    measured = koopfast.simulate(system, x0, u, 0.01, measurement_noise_var=[1e-4, 4e-4], seed=9)
    err = measured - clean
    np.testing.assert_allclose(err.reshape(-1, 2).var(axis=0), [1e-4, 4e-4], rtol=0.05)
    # Independent across steps: no accumulation, unlike process noise.
    assert abs(err[:, -1].var(axis=0)[0] - err[:, 1].var(axis=0)[0]) < 2e-5


def test_array_layouts_and_dtypes_are_accepted():
    system = Pendulum()
    x0, u = random_inputs(system, 9, 12)
    expected = koopfast.simulate(system, x0, u, 0.01)
    np.testing.assert_array_equal(
        koopfast.simulate(system, np.asfortranarray(x0), np.asfortranarray(u), 0.01), expected
    )
    wide = np.zeros((9, 24, 2))
    wide[:, ::2, :1] = u
    np.testing.assert_array_equal(koopfast.simulate(system, x0, wide[:, ::2, :1], 0.01), expected)
    f32 = koopfast.simulate(system, x0.astype(np.float32), u.astype(np.float32), 0.01)
    ref32 = koopfast.simulate(
        system, x0.astype(np.float32).astype(np.float64), u.astype(np.float32).astype(np.float64), 0.01
    )
    np.testing.assert_array_equal(f32, ref32)
    np.testing.assert_array_equal(koopfast.simulate(system, x0.tolist(), u.tolist(), 0.01), expected)
    np.testing.assert_array_equal(
        koopfast.simulate(system, x0.astype(int), np.zeros((9, 3, 1), int), 1),
        koopfast.simulate(system, x0.astype(int).astype(float), np.zeros((9, 3, 1)), 1.0),
    )


def test_batch_zero_one_and_zero_steps():
    system = Pendulum()
    assert koopfast.simulate(system, np.zeros((0, 2)), np.zeros((0, 10, 1)), 0.01).shape == (0, 11, 2)
    one = koopfast.simulate(system, [[0.3, 0.1]], np.zeros((1, 10, 1)), 0.01)
    assert one.shape == (1, 11, 2)
    none = koopfast.simulate(system, [[0.3, 0.1]], np.zeros((1, 0, 1)), 0.01)
    np.testing.assert_array_equal(none, [[[0.3, 0.1]]])


def test_divergent_trajectory_is_reported_and_isolated():
    system = Duffing(alpha=1.0, beta=-1.0, delta=0.0)  # softening spring: large starts escape to infinity
    x0 = np.array([[0.1, 0.0], [50.0, 0.0], [-0.2, 0.1]])
    u = np.zeros((3, 400, 1))
    with pytest.warns(NonFiniteWarning, match="trajectories became non-finite: 1"):
        x = koopfast.simulate(system, x0, u, 0.05)
    step = koopfast.diverged_steps(x)
    assert step[0] == -1 and step[2] == -1 and step[1] > 0
    assert np.all(np.isnan(x[1, step[1] :])) and np.all(np.isfinite(x[1, : step[1]]))
    healthy = koopfast.simulate(system, x0[[0, 2]], u[[0, 2]], 0.05)
    np.testing.assert_array_equal(x[[0, 2]], healthy)
    with pytest.raises(DivergenceError, match="trajectories became non-finite"):
        koopfast.simulate(system, x0, u, 0.05, on_diverge="raise")
    x_quiet = koopfast.simulate(system, x0, u, 0.05, on_diverge="ignore")
    np.testing.assert_array_equal(x_quiet, x)


def test_huge_angles_fall_back_to_an_accurate_sine():
    system = Pendulum()
    x0 = np.array([[3e6, 0.0], [-1e300, 0.0]])
    x = koopfast.simulate(system, x0, np.zeros((2, 3, 1)), 0.01)
    expected = rk4(pendulum_f, x0, np.zeros((2, 3, 1)), 0.01)
    np.testing.assert_allclose(x, expected, rtol=1e-14)


BAD_CALLS = [
    (dict(x0=np.zeros(2)), "x0: expected shape \\(batch, n_states=2\\), got \\(2,\\)"),
    (dict(x0=np.zeros((3, 3))), "x0: expected shape \\(batch, n_states=2\\), got \\(3, 3\\)"),
    (dict(u=np.zeros((3, 5))), "u: expected shape \\(batch=3, n_steps, n_inputs=1\\), got \\(3, 5\\)"),
    (dict(u=np.zeros((4, 5, 1))), "u: expected shape \\(batch=3, n_steps, n_inputs=1\\), got \\(4, 5, 1\\)"),
    (dict(u=np.zeros((3, 5, 2))), "u: .*n_inputs=1.*got \\(3, 5, 2\\)"),
    (dict(dt=0.0), "dt: must be finite and > 0, got 0"),
    (dict(dt=-0.01), "dt: must be finite and > 0"),
    (dict(dt=float("nan")), "dt: must be finite and > 0"),
    (dict(dt="0.01"), "dt: expected a number"),
    (dict(x0=np.array([[0, 0], [np.nan, 0], [0, 0]])), "x0 holds a non-finite value \\(NaN\\) at index \\[1, 0\\]"),
    (dict(u=np.full((3, 5, 1), np.inf)), "u holds a non-finite value \\(inf\\) at index \\[0, 0, 0\\]"),
    (dict(x0=np.array([["a", "b"]] * 3)), "x0: expected real numbers"),
    (dict(x0=[[1, 2], [3]]), "x0: could not convert"),
    (dict(process_noise_var=-1e-3), "process_noise_var: variances must be finite and >= 0"),
    (dict(process_noise_var=[1e-3, 1e-3, 1e-3]), "process_noise_var: expected a scalar or 2 variances"),
    (dict(measurement_noise_var=np.nan), "measurement_noise_var: variances must be finite"),
    (dict(measurement_noise_var=np.zeros((2, 2))), "measurement_noise_var: expected a scalar or a 1-d array"),
    (dict(seed=-1), "seed: expected 0 <= seed < 2\\*\\*64"),
    (dict(seed=1.5), "seed: expected an integer"),
    (dict(threads=0), "threads: expected None or an integer >= 1"),
    (dict(on_diverge="explode"), "on_diverge: expected one of"),
]


@pytest.mark.parametrize("override,message", BAD_CALLS, ids=[m[:40] for _, m in BAD_CALLS])
def test_bad_input_gets_a_clear_error(override, message):
    args = dict(system=Pendulum(), x0=np.zeros((3, 2)), u=np.zeros((3, 5, 1)), dt=0.01)
    args.update(override)
    with pytest.raises(InvalidInputError, match=message):
        koopfast.simulate(**args)


def test_invalid_input_error_is_a_value_error_and_divergence_an_arithmetic_error():
    assert issubclass(InvalidInputError, ValueError)
    assert issubclass(DivergenceError, ArithmeticError)


def test_not_a_system():
    with pytest.raises(TypeError, match="system: expected a koopfast system"):
        koopfast.simulate("pendulum", np.zeros((1, 2)), np.zeros((1, 1, 1)), 0.01)
