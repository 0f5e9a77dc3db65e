"""The final fit of an RLDK's state rows on multi-step corrected rollouts (`rollout_fit_iterations`)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")  # the training tests need the `train` extra

from koopfast import generate_dataset
from koopfast.learn import ModelConfig, TrainConfig, build_model, to_koopman_model, train, train_ensemble
from koopfast.learn import rollout_fit as rollout_fit_module
from koopfast.learn.rollout_fit import RolloutFit, fit_state_rows
from koopfast.learn.windows import WindowSampler
from koopfast.validation import window_rmse


@pytest.fixture(scope="module")
def noise_free():
    """Noise-free pendulum trajectories, where a rollout fit can only help a one-step fit."""
    ds = generate_dataset(n_trajectories=200, n_steps=60, seed=5, process_noise_var=0.0)
    return ds.split(seed=0)


def _config(**overrides) -> TrainConfig:
    base = dict(
        horizon=15,
        batch_size=64,
        batches_per_epoch=4,
        max_epochs=2,
        time_budget_s=None,
        progress=False,
        seed=2,
        threads=1,
    )
    return TrainConfig(**{**base, **overrides})


def _train(data, **overrides):
    net = build_model(ModelConfig(hidden=[16], n_observables=4))
    result = train(net, data.train, data.validation, _config(**overrides))
    return net, result


def test_a_kept_rollout_fit_lowers_the_loss_and_the_validation_score_and_is_what_the_model_rolls_out(noise_free):
    net, result = _train(noise_free, rollout_fit_iterations=10, rollout_fit_windows=300)
    out = result.rollout_fit
    assert out["kept"] and out["iterations"] == 10 and out["windows"] == 300 and out["steps"] == 15
    assert out["loss_after"] < out["loss_before"] and out["validation_after"] < out["validation_before"]
    # The model's state rows are the fitted ones: its validation score is the one recorded.
    model = to_koopman_model(net, noise_free.train.dt)
    trainer_windows = _validation_windows(noise_free)
    assert window_rmse(model, *trainer_windows, 1) == pytest.approx(out["validation_after"], rel=1e-12)


def _validation_windows(data):
    from koopfast.validation import validation_windows

    cfg = _config()
    return validation_windows(data.validation, cfg.validation_trajectories, 15, cfg.validation_horizon)


def test_a_rollout_fit_that_does_not_lower_the_validation_score_leaves_the_least_squares_model(noise_free, monkeypatch):
    plain, _ = _train(noise_free)
    scores = iter([1.0, 2.0])  # the validation score before and after the fit: worse after
    monkeypatch.setattr(rollout_fit_module, "window_rmse", lambda *args: next(scores))
    net, result = _train(noise_free, rollout_fit_iterations=5, rollout_fit_windows=100)
    assert result.rollout_fit["kept"] is False and result.rollout_fit["validation_after"] == 2.0
    # Its own window draws leave the training batches as they were: the same network and refit.
    for key, value in plain.state_dict().items():
        assert torch.equal(value, net.state_dict()[key]), key


def test_the_rollout_fit_starts_no_call_its_time_limit_has_no_room_for(noise_free):
    net, _ = _train(noise_free)
    sampler = WindowSampler(noise_free.train, 10, torch.device("cpu"), torch.float64)
    fit = RolloutFit.sample(sampler, 100, np.random.default_rng(0), _validation_windows(noise_free), 50, 0.01)
    fit.time_limit_s = 0.0
    assert fit_state_rows(net, fit) is None
    out = fit.outcome
    assert out["iterations"] == 0 and not out["kept"] and out["windows"] == 100 and out["steps"] == 10
    assert out["loss_after"] == out["loss_before"] and out["validation_after"] == out["validation_before"]


def test_a_merged_ensemble_gets_the_rollout_fit(noise_free):
    net, result = train_ensemble(
        ModelConfig(hidden=[16], n_observables=4),
        noise_free.train,
        noise_free.validation,
        _config(max_epochs=1, rollout_fit_iterations=5, rollout_fit_windows=200),
        members=2,
    )
    out = result.rollout_fit
    assert out["iterations"] == 5 and out["windows"] == 200
    if out["kept"]:
        assert out["validation_after"] < out["validation_before"]
        assert result.best_validation_rmse == pytest.approx(out["validation_after"], rel=1e-12)


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"rollout_fit_iterations": -1}, "rollout_fit_iterations: expected an integer >= 0"),
        ({"rollout_fit_iterations": 5, "rollout_fit_windows": 0}, "rollout_fit_windows: expected an integer >= 1"),
        ({"rollout_fit_iterations": 5, "operator": "trained"}, "rollout_fit_iterations: the rollout fit follows"),
    ],
)
def test_bad_rollout_fit_settings_name_the_argument(noise_free, overrides, message):
    with pytest.raises(ValueError, match=message):
        _train(noise_free, **overrides)


def test_the_autoencoder_has_no_rollout_fit(noise_free):
    net = build_model(ModelConfig(kind="autoencoder", hidden=[16], n_observables=4))
    with pytest.raises(ValueError, match="rollout_fit_iterations: the rollout fit refits the state rows"):
        train(net, noise_free.train, noise_free.validation, _config(rollout_fit_iterations=5))
