"""The validation score's windows and RMSE (`koopfast.validation`), against plain numpy."""

import numpy as np
import pytest

from koopfast import Dataset
from koopfast.baselines import fit_dmdc, validation_error
from koopfast.validation import validation_windows, window_rmse


def _data(n_traj=3, n_steps=20, seed=0):
    rng = np.random.default_rng(seed)
    return Dataset(rng.normal(size=(n_traj, n_steps + 1, 2)), rng.normal(size=(n_traj, n_steps, 1)), 0.1)


def test_windows_start_at_every_fifth_state_of_each_trajectory():
    data = _data()
    x, u = validation_windows(data, count=3, steps=10)
    assert x.shape == (9, 11, 2) and u.shape == (9, 10, 1)  # starts 0, 5, 10 of 3 trajectories
    for i, (start, traj) in enumerate((s, t) for s in (0, 5, 10) for t in range(3)):
        np.testing.assert_array_equal(x[i], data.x[traj, start : start + 11])
        np.testing.assert_array_equal(u[i], data.u[traj, start : start + 10])
    for steps in (None, 20, 50):  # whole trajectories
        whole = validation_windows(data, count=2, steps=steps)
        np.testing.assert_array_equal(whole[0], data.x[[0, 2]])  # the first and the last: spread


def test_windows_sample_every_run_of_data_joined_in_order():
    # 30 trajectories of a first run (random forcing, say), then 10 of a second: the score's 8
    # trajectories come from both, evenly spaced through the set, not the first 8.
    rng = np.random.default_rng(0)
    x = [np.full((21, 1), 0.0)] * 30 + [np.full((41, 1), 1.0)] * 10
    u = [rng.normal(size=(20, 1)) for _ in range(30)] + [rng.normal(size=(40, 1)) for _ in range(10)]
    data = Dataset.from_trajectories(x, u, 0.1)
    chosen = np.unique(np.linspace(0, 39, 8).round().astype(int))
    wx, wu = validation_windows(data, count=8, steps=None)
    assert wx.shape == (8, 21, 1)  # cut to the shortest chosen
    np.testing.assert_array_equal(wx[:, 0, 0], (chosen >= 30).astype(float))
    np.testing.assert_array_equal(wu, np.stack([u[i][:20] for i in chosen]))
    # Every trajectory where the set holds no more than asked.
    assert validation_windows(data, count=40, steps=None)[0].shape == (40, 21, 1)


def test_the_score_is_the_rmse_of_the_rollouts_after_their_first_state():
    data = _data(seed=1)
    model = fit_dmdc(data)
    x, u = validation_windows(data, count=3, steps=4)
    pred = [x[:, 0]]
    for k in range(4):  # DMDc: x⁺ = K x + B u + c
        pred.append(pred[-1] @ model.K.T + u[:, k] @ model.B.T + model.c)
    err = (np.stack(pred[1:], axis=1) - x[:, 1:]) / model.norm_std
    assert window_rmse(model, x, u) == pytest.approx(np.sqrt(np.mean(err**2)), rel=1e-12)
    assert validation_error(model, data, count=3, steps=4) == window_rmse(model, x, u)
    model.K = model.K * 1e200  # a rollout that overflows never wins
    assert window_rmse(model, x, u) == np.inf


def _regimes(n_long=3, n_short=60, seed=0):
    """Long episodes (40 steps) of x⁺ = 0.9 x + u and short ones (15) of x⁺ = 0.5 x + u, joined in order."""
    rng = np.random.default_rng(seed)
    xs, us = [], []
    for a, count, steps in ((0.9, n_long, 40), (0.5, n_short, 15)):
        for _ in range(count):
            u = rng.normal(size=(steps, 1))
            x = [rng.normal(size=1)]
            for k in range(steps):
                x.append(a * x[-1] + u[k])
            xs.append(np.array(x))
            us.append(u)
    return Dataset.from_trajectories(xs, us, 0.1)


def test_ragged_episodes_give_windows_within_their_own_lengths():
    data = _regimes(n_long=1, n_short=2)
    x, u = validation_windows(data, count=10, horizon=30, steps=5)
    # Starts 0..35 of the 40-step episode (8), 0, 5 and 10 of each 15-step one (3 each): by start.
    assert x.shape == (14, 6, 1) and u.shape == (14, 5, 1)
    expected = sorted((k, i) for i, n in enumerate(data.lengths) for k in range(0, int(n) - 5 + 1, 5))
    for w, (k, i) in enumerate(expected):
        np.testing.assert_array_equal(x[w], data.trajectory(i)[0][k : k + 6])
        np.testing.assert_array_equal(u[w], data.trajectory(i)[1][k : k + 5])
    # Episodes shorter than a window are not scored; a window never outgrows the longest episode.
    short = Dataset.from_trajectories([np.zeros((4, 1)), np.zeros((9, 1))], [np.zeros((3, 1)), np.zeros((8, 1))], 0.1)
    assert validation_windows(short, count=5, steps=5)[0].shape == (1, 6, 1)
    assert validation_windows(short, count=5, steps=50)[0].shape == (1, 9, 1)


def test_the_score_ranks_models_as_every_held_out_window_does():
    # Many short episodes of one regime beside a few long ones of another: a model of the long
    # ones only must not win the score, as it loses on the held-out states.
    data = _regimes()
    models = {}
    for a in (0.9, 0.5):
        model = fit_dmdc(data)
        model.K, model.B, model.c = np.array([[a]]), np.array([[1.0]]), np.zeros(1)
        models[a] = model
    scale = np.ones(1)

    def every_window(model) -> float:  # plain numpy: every 10-step window of every episode
        errors = []
        for i in range(len(data)):
            x, u = data.trajectory(i)
            for k in range(0, len(u) - 10 + 1, 5):
                z = x[k]
                for j in range(10):
                    z = model.K @ z + model.B @ u[k + j] + model.c
                    errors.append(z - x[k + j + 1])
        return float(np.sqrt(np.mean(np.square(errors))))

    windows = validation_windows(data, count=400, horizon=20, steps=10)
    for model in models.values():
        assert window_rmse(model, *windows, scale=scale) == pytest.approx(every_window(model), rel=1e-12)
    assert window_rmse(models[0.5], *windows, scale=scale) < window_rmse(models[0.9], *windows, scale=scale)
