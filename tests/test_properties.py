"""Property-based tests (hypothesis) over the public API: random shapes, dtypes, memory orders,
extreme but finite values, NaN/inf anywhere, empty batches, zero-length horizons, huge dt. Every
call returns the numpy reference's answer or raises a documented koopfast exception naming the
argument; nothing panics, crashes or hangs."""

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from reference import koopman_rollout, pendulum_f, random_model, rk4

import koopfast
from koopfast import InvalidInputError, NonFiniteWarning

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
DTYPES = st.sampled_from([np.float64, np.float32, np.int32, np.int64])
MODELS = {
    (kind, act): random_model(kind, act, hidden=(8,), n_observables=3)
    for kind in ("rldk", "autoencoder", "linear")
    for act in ("tanh", "selu", "relu")
}


@st.composite
def arrays(draw, shape, elements=None):
    dtype = draw(DTYPES)
    if elements is None:
        # Floats of the dtype's own width: hypothesis refuses elements the dtype cannot hold exactly.
        kind, bits = np.dtype(dtype).kind, 8 * np.dtype(dtype).itemsize
        elements = st.floats(-3, 3, width=bits) if kind == "f" else st.integers(-3, 3)
    a = draw(hnp.arrays(dtype, shape, elements=elements))
    return np.asfortranarray(a) if draw(st.booleans()) else a


def poison(draw, a):
    """Maybe put a NaN or inf somewhere in a float copy of `a`."""
    a = np.array(a, dtype=np.float64)
    if a.size and draw(st.booleans()):
        a.flat[draw(st.integers(0, a.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        return a, True
    return a, False


def draw_inputs(data, batch, n_steps, call):
    """Random x0/u; if a NaN/inf was planted, check `call` names it and return None."""
    x0 = data.draw(arrays((batch, 2)))
    u = data.draw(arrays((batch, n_steps, 1)))
    x0_f, bad_x0 = poison(data.draw, x0)
    u_f, bad_u = poison(data.draw, u)
    if bad_x0 or bad_u:
        with pytest.raises(InvalidInputError, match="x0 holds|u holds"):
            call(x0_f, u_f)
        return None
    return x0, u, x0_f, u_f


@SETTINGS
@given(st.data(), st.integers(0, 40), st.integers(0, 25))
def test_simulate_matches_numpy_or_names_the_argument(data, batch, n_steps):
    drawn = draw_inputs(data, batch, n_steps, lambda x0, u: koopfast.simulate(koopfast.Pendulum(), x0, u, 0.01))
    if drawn is None:
        return
    x0, u, x0_f, u_f = drawn
    got = koopfast.simulate(koopfast.Pendulum(), x0, u, 0.01, threads=data.draw(st.sampled_from([None, 1, 2])))
    np.testing.assert_allclose(got, rk4(pendulum_f, x0_f, u_f, 0.01), rtol=0, atol=1e-11)


@SETTINGS
@given(st.data())
def test_simulate_refuses_wrong_shapes_by_name(data):
    shape_x0 = data.draw(st.lists(st.integers(0, 4), min_size=0, max_size=3).map(tuple))
    shape_u = data.draw(st.lists(st.integers(0, 4), min_size=0, max_size=4).map(tuple))
    ok = len(shape_x0) == 2 and shape_x0[1] == 2 and len(shape_u) == 3 and shape_u[0] == shape_x0[0] and shape_u[2] == 1
    x0, u = np.zeros(shape_x0), np.zeros(shape_u)
    if ok:
        assert koopfast.simulate(koopfast.Pendulum(), x0, u, 0.01).shape == (shape_x0[0], shape_u[1] + 1, 2)
    else:
        with pytest.raises(InvalidInputError, match="x0|u"):
            koopfast.simulate(koopfast.Pendulum(), x0, u, 0.01)


@SETTINGS
@given(st.floats(1e-300, 1e300), st.floats(-1e300, 1e300), st.integers(1, 30))
def test_huge_dt_and_extreme_states_never_crash(dt, scale, n_steps):
    x0 = np.array([[scale, -scale], [1.0, 0.0]])
    u = np.full((2, n_steps, 1), 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NonFiniteWarning)
        x = koopfast.simulate(
            koopfast.CartPole() if n_steps % 2 else koopfast.Pendulum(),
            np.tile(x0, (1, 2)) if n_steps % 2 else x0,
            u,
            dt,
        )
    for row, d in zip(x, koopfast.diverged_steps(x)):
        if d >= 0:  # finite before the divergence step, NaN from it on
            assert np.all(np.isfinite(row[:d])) and np.all(np.isnan(row[d:]))
        else:
            assert np.all(np.isfinite(row))


@SETTINGS
@given(st.data(), st.sampled_from(sorted(MODELS)), st.integers(0, 40), st.integers(0, 20), st.booleans())
def test_rollout_matches_numpy_or_names_the_argument(data, key, batch, n_steps, correct):
    model = MODELS[key]
    drawn = draw_inputs(data, batch, n_steps, lambda x0, u: model.rollout(x0, u, correct=correct))
    if drawn is None:
        return
    x0, u, x0_f, u_f = drawn
    got = model.rollout(x0, u, correct=correct, threads=data.draw(st.sampled_from([None, 1, 2])))
    np.testing.assert_allclose(got, koopman_rollout(model, x0_f, u_f, correct)[0], rtol=1e-12, atol=1e-12)


@SETTINGS
@given(st.data())
def test_closed_loop_arguments_are_checked_by_name(data):
    model = MODELS[("rldk", "tanh")]
    controller = koopfast.design_lqr(model, Q=np.eye(model.n_lifted), design="lifted")
    gain_shape = data.draw(
        st.sampled_from([(1, model.n_lifted), (1, model.n_lifted - 1), (2, model.n_lifted), (model.n_lifted,)])
    )
    controller.gain = np.ones(gain_shape)
    u_max = data.draw(st.one_of(st.none(), st.floats(-1, 10), st.just(np.nan)))
    x0 = data.draw(arrays((data.draw(st.integers(0, 5)), data.draw(st.sampled_from([1, 2, 3])))))
    ok_gain = gain_shape == (1, model.n_lifted)
    ok_umax = u_max is None or u_max >= 0
    ok_x0 = x0.shape[1] == 2
    try:
        r = koopfast.closed_loop(
            model, controller, x0, 20, system=koopfast.Pendulum(), u_max=u_max, on_diverge="ignore"
        )
    except InvalidInputError as exc:
        assert not (ok_gain and ok_umax and ok_x0), exc
        assert any(name in str(exc) for name in ("gain", "u_max", "x0")), exc
    else:
        assert ok_gain and ok_umax and ok_x0
        assert r.states.shape == (len(x0), 21, 2)
        if u_max is not None:
            assert np.all(np.abs(r.inputs[np.isfinite(r.inputs)]) <= u_max)


@SETTINGS
@given(
    st.one_of(st.none(), st.floats(-2, 5), st.lists(st.floats(-1, 5), min_size=1, max_size=6)),
    st.sampled_from(["continuous", "discrete"]),
)
def test_lqr_weights_are_accepted_or_named(Q, method):
    model = MODELS[("linear", "tanh")]
    try:
        c = koopfast.design_lqr(model, Q=Q, method=method)
    except koopfast.ControlDesignError as exc:
        assert "Q" in str(exc) or "Riccati" in str(exc) or "stabilisable" in str(exc)
    except InvalidInputError as exc:
        assert str(exc).startswith("Q:")
    else:
        assert c.gain.shape == (1, 2) and np.all(np.abs(c.closed_loop_eigenvalues) < 1)
