"""Least-squares baselines: EDMDc on monomials and on a given dictionary (the pendulum's exact one)."""

import itertools

import numpy as np
import pytest

import koopfast
from koopfast import generate_dataset
from koopfast.baselines import fit_edmdc, pendulum_dictionary
from koopfast.study.evaluate import evaluate, fresh_trajectories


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
        assert result["inputs"][label]["corrected"]["bounded"]["10s"]["pooled"] < 1e-3


def test_dictionary_observables_vanish_at_the_equilibrium(clean_pendulum):
    x_eq = np.array([np.pi, 0.0])
    model = fit_edmdc(clean_pendulum, dictionary=pendulum_dictionary, x_eq=x_eq)
    assert model.n_lifted == 6
    np.testing.assert_array_equal(model.lift(x_eq[None]), np.zeros((1, 6)))


def test_polynomial_edmdc_matches_a_plain_numpy_fit(clean_pendulum):
    # Independent reference: hand-built monomials of the scaled state, np.linalg.lstsq.
    degree, data = 3, clean_pendulum
    model = fit_edmdc(data, degree=degree, ridge=0.0)
    scale = data.x.reshape(-1, 2).std(axis=0)
    powers = [p for p in itertools.product(range(degree + 1), repeat=2) if 2 <= sum(p) <= degree]

    def lift(x):
        xt = x / scale
        return np.concatenate([x] + [(xt[..., :1] ** a) * (xt[..., 1:] ** b) for a, b in powers], axis=-1)

    w = np.concatenate([lift(data.x[:, :-1].reshape(-1, 2)), data.u.reshape(-1, 1)], axis=1)
    theta = np.linalg.lstsq(w, lift(data.x[:, 1:].reshape(-1, 2)), rcond=None)[0]
    x0, u = data.x[:5, 0], data.u[:5, :50]
    expected = [x0]
    for k in range(u.shape[1]):
        expected.append((np.concatenate([lift(expected[-1]), u[:, k]], axis=1) @ theta)[:, :2])
    np.testing.assert_allclose(model.rollout(x0, u), np.stack(expected, axis=1), atol=1e-8)
