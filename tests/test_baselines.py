"""Least-squares baselines: EDMDc on monomials, on a given dictionary (the pendulum's exact one) and
on random Fourier features and Gaussian RBFs (Rust-engine models)."""

import itertools

import numpy as np
import pytest
from reference import pair_normal_equations

import koopfast
from koopfast import InvalidInputError, generate_dataset
from koopfast.baselines import (
    fit_dmdc,
    fit_edmdc,
    fit_edmdc_features,
    normal_equations,
    pendulum_dictionary,
    tune_edmdc_features,
    validation_error,
)
from koopfast.control import design_lqr
from koopfast.evaluate import evaluate, fresh_trajectories
from koopfast.koopman_model import load


@pytest.fixture(scope="module")
def clean_pendulum():
    return generate_dataset(koopfast.Pendulum(), n_trajectories=300, process_noise_var=0.0, seed=3)


def test_exact_dictionary_reproduces_the_noise_free_pendulum(clean_pendulum):
    # The RK4 step is linear in [θ, θ̇, pendulum_dictionary, u] up to O(dt³) terms (measured
    # one-step rms ~4e-7 on the paper's data); 10 s from fresh starts stays within 1e-3 of the truth.
    system = koopfast.Pendulum()
    model = fit_edmdc(clean_pendulum, dictionary=pendulum_dictionary, ridge=0.0)
    x, u = clean_pendulum.x[:, :-1].reshape(-1, 2), clean_pendulum.u.reshape(-1, 1, 1)
    one_step = model.rollout(x, u)[:, 1] - clean_pendulum.x[:, 1:].reshape(-1, 2)
    assert np.sqrt(np.mean(one_step**2)) < 1e-6
    test = fresh_trajectories(system, n_starts=20, n_steps=1000, seed=5)
    result = evaluate(model, system, test)
    for label in ("u=0", "u~U(-1,1)"):
        assert result.rmse(label) < 1e-3


def test_dictionary_observables_vanish_at_the_equilibrium(clean_pendulum):
    x_eq = np.array([np.pi, 0.0])
    model = fit_edmdc(clean_pendulum, dictionary=pendulum_dictionary, x_eq=x_eq)
    assert model.n_lifted == 6
    np.testing.assert_array_equal(model.lift(x_eq[None]), np.zeros((1, 6)))


def test_polynomial_edmdc_matches_a_plain_numpy_fit(clean_pendulum):
    # Independent reference: hand-built monomials of the standardised state (zero at x_eq = 0), a
    # column of ones for the intercept, np.linalg.lstsq.
    degree, data = 3, clean_pendulum
    model = fit_edmdc(data, degree=degree, ridge=0.0)
    flat = data.x.reshape(-1, 2)
    mean, scale = flat.mean(axis=0), flat.std(axis=0)
    powers = [p for p in itertools.product(range(degree + 1), repeat=2) if 2 <= sum(p) <= degree]

    def monomials(x):
        xt = (x - mean) / scale
        return np.concatenate([(xt[..., :1] ** a) * (xt[..., 1:] ** b) for a, b in powers], axis=-1)

    def lift(x):
        return np.concatenate([x, monomials(x) - monomials(np.zeros(2))], axis=-1)

    states = data.x[:, :-1].reshape(-1, 2)
    np.testing.assert_allclose(model.lift(states), lift(states), rtol=1e-12, atol=1e-12)  # products against pow
    ones = np.ones((len(states), 1))
    w = np.concatenate([lift(states), data.u.reshape(-1, 1), ones], axis=1)
    theta = np.linalg.lstsq(w, lift(data.x[:, 1:].reshape(-1, 2)), rcond=None)[0]
    x0, u = data.x[:5, 0], data.u[:5, :50]
    expected = [x0]
    for k in range(u.shape[1]):
        regressors = np.concatenate([lift(expected[-1]), u[:, k], np.ones((5, 1))], axis=1)
        expected.append((regressors @ theta)[:, :2])
    np.testing.assert_allclose(model.rollout(x0, u), np.stack(expected, axis=1), atol=1e-8)


def _reference_features(model, features):
    """The dictionary of a fitted "edmdc" model, written out in plain numpy from its definition."""
    w, b = model.encoder[0]

    def psi(x):
        xt = (x - model.norm_mean) / model.norm_std
        if features == "fourier":
            return np.cos(xt @ w.T + b)
        r2 = ((xt[..., None, :] - w) ** 2).sum(-1)
        if features == "thinplate":
            return np.where(r2 > 0, 0.5 * r2 * np.log(np.where(r2 > 0, r2, 1.0)), 0.0)
        return np.exp(-r2 / (2 * b**2))

    return psi


@pytest.mark.parametrize("features", ["fourier", "rbf", "thinplate"])
def test_random_dictionaries_match_a_plain_numpy_edmdc(clean_pendulum, features, tmp_path):
    model = fit_edmdc_features(clean_pendulum, features, n_features=30, length_scale=1.3, seed=5)
    assert model.kind == "edmdc" and model.n_lifted == 32
    # Independent reference: the numpy EDMDc of the same dictionary, and np.linalg.lstsq.
    psi = _reference_features(model, features)
    reference = fit_edmdc(clean_pendulum, dictionary=psi, ridge=1e-8)
    x = np.random.default_rng(1).uniform(-2, 2, (64, 2))
    np.testing.assert_allclose(model.native().lift(x, 1), reference.lift(x), atol=1e-13)
    np.testing.assert_allclose(model.lift(x), reference.lift(x), atol=1e-13)
    u = np.random.default_rng(2).uniform(-1, 1, (64, 100, 1))
    for correct in (True, False):
        np.testing.assert_allclose(
            model.rollout(x, u, correct=correct, on_diverge="ignore"),
            reference.rollout(x, u, correct=correct),
            rtol=1e-7,
            atol=1e-8,
        )
    # Without a ridge, [K B] is the least-squares solution: np.linalg.lstsq on the lifted pairs
    # (the condition number of [Φ(x) u] is ~1e5–2e6 here, so 1e-7 is ample).
    plain = fit_edmdc_features(clean_pendulum, features, n_features=30, length_scale=1.3, seed=5, ridge=0.0)
    # The intercept c is the coefficient of a column of ones.
    xs, us, xn = clean_pendulum.pairs()
    ones = np.ones((len(xs), 1))
    theta = np.linalg.lstsq(np.concatenate([plain.lift(xs), us, ones], axis=1), plain.lift(xn), rcond=None)[0]
    one_step = lambda th: np.concatenate([plain.lift(x), u[:, 0], np.ones((len(x), 1))], axis=1) @ th  # noqa: E731
    fitted = np.vstack([plain.K.T, plain.B.T, plain.c[None]])
    np.testing.assert_allclose(one_step(fitted)[:, :2], one_step(theta)[:, :2], atol=1e-7)
    # Files keep the dictionary; the reloaded model predicts the same, bit for bit.
    again = load(model.save(tmp_path / "m.npz"))
    assert again.kind == "edmdc" and again.activation == model.activation
    np.testing.assert_array_equal(again.rollout(x, u), model.rollout(x, u))


def test_normal_equations_over_ragged_trajectories_match_the_plain_pair_products(clean_pendulum):
    # `normal_equations` never copies the pairs; a plain numpy product over `pairs()` is the
    # reference, on trajectories of 1 to 200 steps spread over several chunks.
    rng = np.random.default_rng(4)
    lengths = rng.integers(1, 201, 300)
    lengths[:3] = (1, 2, 1)
    x = [x[: k + 1] for x, k in zip(clean_pendulum.x, lengths)]
    data = koopfast.Dataset(x, [u[:k] for u, k in zip(clean_pendulum.u, lengths)], 0.01)
    model = fit_edmdc_features(data, "fourier", n_features=20, seed=2)
    moments = normal_equations(model, data, threads=1)
    for ours, plain in zip(moments, pair_normal_equations(model, data), strict=True):
        np.testing.assert_allclose(ours, plain, rtol=0, atol=1e-12)


def test_a_tuned_dictionary_is_the_best_of_its_grid_and_controls_the_pendulum(clean_pendulum):
    split = clean_pendulum.split(seed=1)
    model, rows = tune_edmdc_features(
        split.train, split.validation, "rbf", n_features=(10, 40), length_scales=(0.5, 2.0), ridges=(1e-8, 1e-3)
    )
    assert len(rows) == 8
    best = min(rows, key=lambda r: r["validation_rmse"])
    assert model.info["validation_rmse"] == best["validation_rmse"]
    # Scored in the training data's standardised frame; in the user's units the same to rounding.
    assert validation_error(model, split.validation) == pytest.approx(best["validation_rmse"], rel=1e-9)
    assert (model.info["n_features"], model.info["length_scale"]) == (best["n_features"], best["length_scale"])
    # Much better than DMDc on the validation data, and its linearised LQR settles the true pendulum.
    assert best["validation_rmse"] < 0.3 * validation_error(fit_dmdc(split.train), split.validation)
    loop = koopfast.closed_loop(
        model, design_lqr(model, Q=[40.0, 4.0], u_max=5.0), np.array([[1.0, 0.0], [-1.5, 1.0]]), 1000,
        system=koopfast.Pendulum(),
    )  # fmt: skip
    assert np.all(loop.settling_time < 5.0)


def test_bad_dictionary_arguments_name_themselves(clean_pendulum):
    for kwargs, name in (
        ({"features": "wavelet"}, "features"),
        ({"n_features": 0}, "n_features"),
        ({"length_scale": -1.0}, "length_scale"),
    ):
        with pytest.raises(InvalidInputError, match=name):
            fit_edmdc_features(clean_pendulum, **kwargs)
    good = fit_edmdc_features(clean_pendulum, "rbf", n_features=4)
    bad = koopfast.KoopmanModel(**{**good.__getstate__(), "activation": "tanh"})
    with pytest.raises(InvalidInputError, match="activation"):
        bad.native()
