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
