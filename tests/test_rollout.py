"""The Rust rollout engine: parity with a numpy loop written from the model-file format and with
torch float64, every kind and activation, block-layout and thread invariance, divergence, bad input."""

import numpy as np
import pytest
from reference import koopman_rollout, random_model

import koopfast
from koopfast import DivergenceError, InvalidInputError, NonFiniteWarning
from koopfast._core import NativeModel

ACTIVATIONS = ["tanh", "selu", "relu", "elu", "identity"]


def inputs(batch, n_steps, seed=1, n=2, m=1):
    rng = np.random.default_rng(seed)
    return rng.uniform(-2, 2, (batch, n)), rng.uniform(-1, 1, (batch, n_steps, m))


@pytest.mark.parametrize("kind", ["rldk", "autoencoder", "linear"])
@pytest.mark.parametrize("activation", ACTIVATIONS)
@pytest.mark.parametrize("correct", [True, False])
def test_matches_the_numpy_loop(kind, activation, correct):
    model = random_model(kind, activation)
    for batch in (1, 5, 40):  # one by one, and in blocks of 32 with a ragged tail
        x0, u = inputs(batch, 60)
        pred = model.predict(x0, u, correct=correct, lifted=True)
        x, z = pred.states, pred.lifted
        np.testing.assert_array_equal(model.rollout(x0, u, correct=correct), x)
        x_ref, z_ref = koopman_rollout(model, x0, u, correct)
        np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(z, z_ref, rtol=0, atol=1e-12)
        assert x.shape == (batch, 61, 2) and z.shape == (batch, 61, model.n_lifted)
        assert x.flags.c_contiguous and x.dtype == np.float64


@pytest.mark.parametrize("kind", ["rldk", "autoencoder"])
def test_matches_torch_float64(kind):
    torch = pytest.importorskip("torch")
    from koopfast.learn import from_koopman_model

    model = random_model(kind, "selu", hidden=(6,) * 8, n_observables=2)
    net = from_koopman_model(model)
    x0, u = inputs(33, 200)
    for correct in (True, False):
        with torch.no_grad():
            ref = net.rollout(torch.from_numpy(x0), torch.from_numpy(u), correct=correct).numpy()
        np.testing.assert_allclose(model.rollout(x0, u, correct=correct), ref, rtol=0, atol=1e-12)


def test_results_do_not_depend_on_threads_or_block_layout():
    model = random_model("rldk", "tanh", hidden=(64, 64), n_observables=30)
    x0, u = inputs(100, 80)
    one = model.rollout(x0, u, threads=1)
    np.testing.assert_array_equal(one, model.rollout(x0, u, threads=2))
    np.testing.assert_array_equal(one, model.rollout(x0, u))
    # A trajectory gives the same bits alone (one-by-one path) and inside a block of 32.
    for i in (0, 31, 99):
        np.testing.assert_array_equal(model.rollout(x0[i : i + 1], u[i : i + 1])[0], one[i])


def test_a_diverging_trajectory_is_stopped_and_reported():
    model = random_model("linear")
    model.K = np.array([[1e3, 0.0], [0.0, 0.5]])
    x0, u = inputs(40, 200)
    x0[7] = [1e-30, 0.3]  # grows from 1e-30: still finite for longer than the others
    with pytest.warns(NonFiniteWarning, match="40 of 40"):
        pred = model.predict(x0, u, correct=False)
    x, diverged = pred.states, pred.diverged
    np.testing.assert_array_equal(koopfast.diverged_steps(x), diverged)
    assert np.all(diverged > 0)
    assert diverged[7] > diverged[0]
    for i in (0, 7):
        k = diverged[i]
        assert np.all(np.isfinite(x[i, :k])) and np.all(np.isnan(x[i, k:]))
    stable = random_model("linear")
    x0[3] = 0.0
    with pytest.raises(DivergenceError):
        model.rollout(x0, u, on_diverge="raise")
    assert np.all(np.isfinite(stable.rollout(x0, u, on_diverge="raise")))


def test_zero_steps_and_empty_batches():
    model = random_model()
    x0, u = inputs(3, 0)
    np.testing.assert_array_equal(model.rollout(x0, u)[:, 0], x0)
    assert model.rollout(np.zeros((0, 2)), np.zeros((0, 10, 1))).shape == (0, 11, 2)


@pytest.mark.parametrize(
    "x0, u, match",
    [
        (np.zeros((2, 3)), np.zeros((2, 5, 1)), "x0: expected shape"),
        (np.zeros((2, 2)), np.zeros((3, 5, 1)), "u: expected shape"),
        (np.zeros((2, 2)), np.zeros((2, 5, 2)), "u: expected shape"),
        (np.array([[0.0, np.nan]]), np.zeros((1, 5, 1)), "x0 holds a non-finite value"),
        (np.zeros((1, 2)), np.full((1, 5, 1), np.inf), "u holds a non-finite value"),
        (np.zeros(2), np.zeros((1, 5, 1)), "x0: expected shape"),
        (np.array([["a", "b"]]), np.zeros((1, 5, 1)), "x0: expected real numbers"),
    ],
)
def test_bad_rollout_inputs_are_named(x0, u, match):
    with pytest.raises(InvalidInputError, match=match):
        random_model().rollout(x0, u)


def test_bad_models_are_refused_by_the_engine():
    good = random_model()
    args = dict(
        kind="rldk",
        k=good.K,
        b=good.B,
        x_eq=[0.0, 0.0],
        norm_mean=[0.0, 0.0],
        norm_std=[1.0, 1.0],
        activation="tanh",
        encoder=[good.encoder],
        decoder=[],
    )
    NativeModel(**args)
    cases = [
        ({"kind": "mlp"}, "kind: expected"),
        ({"activation": "gelu"}, "activation: expected one of"),
        ({"k": np.ascontiguousarray(good.K[:3, :3])}, "B: expected shape \\(n_lifted=3"),
        ({"b": np.zeros((7, 2, 1))}, "B: expected shape"),
        ({"norm_std": [1.0, 0.0]}, "norm_std: must be > 0"),
        ({"x_eq": [0.0, np.nan]}, "x_eq holds a non-finite value"),
        ({"encoder": [good.encoder[:1]]}, "encoder output"),
        ({"encoder": [good.encoder, good.encoder]}, "encoder output"),  # two members: twice the observables
        ({"encoder": []}, "encoder: needs at least one member"),
        ({"encoder": [[good.encoder[0], good.encoder[0]]]}, "encoder: layer 0 has 16 outputs but layer 1 has 2 inputs"),
        (
            {"encoder": [[(np.full((16, 2), np.nan), np.zeros(16))] + good.encoder[1:]]},
            "encoder holds a non-finite value",
        ),
        ({"kind": "autoencoder"}, "decoder: needs at least one layer"),
        ({"kind": "autoencoder", "encoder": [good.encoder, good.encoder]}, "an autoencoder has one encoder network"),
    ]
    for change, match in cases:
        with pytest.raises(InvalidInputError, match=match):
            NativeModel(**{**args, **change})


def test_the_engine_agrees_with_the_saved_file(tmp_path):
    model = random_model("autoencoder", "elu")
    back = koopfast.load(model.save(tmp_path / "m.npz"))
    x0, u = inputs(9, 30)
    np.testing.assert_array_equal(back.rollout(x0, u), model.rollout(x0, u))
