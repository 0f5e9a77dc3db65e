"""Delay-embedded outputs: the embedding against its definition, the loop on measured outputs
against `closed_loop` where they must agree (no delay, y = x), and an output-bounded MPC on the
DC motor of Korda & Mezić."""

import numpy as np
import pytest
from test_control import pendulum_linearisation

import koopfast
from koopfast import InvalidInputError
from koopfast.baselines import fit_edmdc_features
from koopfast.delays import delay_closed_loop, delay_dataset, embed


def test_the_embedding_stacks_outputs_and_inputs_newest_first():
    y = np.arange(6.0)[:, None] * 10  # y_k = 10 k
    u = np.arange(5.0)[:, None]  # u_k = k
    zeta, v = embed(y, u, 2)
    # ζ_k = [y_k, u_{k-1}, y_{k-1}, u_{k-2}, y_{k-2}] for k = 2 … 5, acted on by u_2 … u_4
    want = [[10 * k, k - 1, 10 * (k - 1), k - 2, 10 * (k - 2)] for k in range(2, 6)]
    np.testing.assert_array_equal(zeta, want)
    np.testing.assert_array_equal(v[:, 0], [2, 3, 4])
    data = delay_dataset([y, y[:4]], [u, u[:3]], 0.1, delays=2, output_names=["h"], input_names=["f"])
    assert data.state_names == ["h", "f[k-1]", "h[k-1]", "f[k-2]", "h[k-2]"]
    assert list(data.lengths) == [3, 1]
    with pytest.raises(InvalidInputError, match="too few for 2 delays"):
        delay_dataset([y[:3]], [u[:2]], 0.1, delays=2)


def test_without_delays_and_with_the_whole_state_measured_it_is_the_closed_loop():
    linear = pendulum_linearisation()
    t = np.arange(301) * linear.dt
    reference = np.stack([0.3 * np.sin(2 * t), 0.6 * np.cos(2 * t)], axis=1)
    mpc = koopfast.design_mpc(linear, Q=[100.0, 1.0], R=0.01, horizon=25, reference=reference, u_max=1.0, du_max=0.05)
    x0 = np.array([[0.0, 0.0], [0.2, -0.1]])
    plant = koopfast.Pendulum()
    want = koopfast.closed_loop(linear, mpc, x0, 300, system=plant, check_system=False)
    got = delay_closed_loop(linear, mpc, plant, x0, 300, np.eye(2), delays=0)
    np.testing.assert_allclose(got.inputs, want.inputs, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.states, want.states, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(got.embedded, got.outputs)


def test_an_output_bounded_mpc_on_the_motor_keeps_its_bound():
    """Korda & Mezić's motor measured through its speed, lifted with one delay and 100 thin-plate
    splines (their setting on less data): the MPC keeps |y| <= 0.4 within 1 % while it
    tracks 0.5 cos, which asks for more."""
    plant = koopfast.DcMotor()
    rng = np.random.default_rng(0)
    x0, u = rng.uniform(-1, 1, (100, 2)), rng.uniform(-1, 1, (100, 500, 1))
    x = koopfast.simulate(plant, x0, u, 0.01)
    data = delay_dataset(x[..., 1:], u, 0.01, delays=1)
    model = fit_edmdc_features(data, "thinplate", n_features=100)
    k = np.arange(401)
    reference = np.stack([0.5 * np.cos(2 * np.pi * k / 300)] * 3, axis=1)
    bound = dict(x_min=[-0.4, -np.inf, -np.inf], x_max=[0.4, np.inf, np.inf])
    mpc = koopfast.design_mpc(
        model, Q=[1.0, 0.0, 0.0], R=0.01, horizon=50, u_max=1.0, reference=reference, u_ref=0.0,
        terminal=np.diag([1.0, 0.0, 0.0]), **bound,
    )  # fmt: skip
    run = delay_closed_loop(model, mpc, plant, [[-0.1, 0.1]], 300, [[0.0, 1.0]], delays=1)
    y = run.outputs[0, :, 0]
    assert np.abs(y).max() <= 0.4 * 1.01, np.abs(y).max()
    assert np.abs(run.inputs).max() <= 1.0
    inside = np.abs(reference[1:301, 0]) < 0.35  # where the reference is within the bound, it is tracked
    assert np.sqrt(np.mean((y[1:][inside] - reference[1:301, 0][inside]) ** 2)) < 0.1
    with pytest.raises(InvalidInputError, match="model: a model on ζ"):
        delay_closed_loop(model, mpc, plant, [[0.0, 0.0]], 5, [[0.0, 1.0]], delays=2)
