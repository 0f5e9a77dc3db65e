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


def _train(data, model_config=None, **overrides):
    net = build_model(model_config or ModelConfig(hidden=[16], n_observables=4))
    result = train(net, data.train, data.validation, _config(**overrides))
    return net, result


def test_a_kept_rollout_fit_lowers_the_loss_and_the_validation_score_and_is_what_the_model_rolls_out(noise_free):
    # In float64: the fit lowers the score by 0.4 %, which float32 weights from another CPU's kernels could undo.
    net, result = _train(noise_free, rollout_fit_iterations=10, rollout_fit_windows=300, dtype="float64")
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
    plain, _ = _train(noise_free, rollout_fit_iterations=0)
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
        ({"rollout_fit_iterations": -1}, "rollout_fit_iterations: expected 'auto' or an integer >= 0"),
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


def _scripted_scores(monkeypatch, scores):
    """The validation scores the probe and the fit see, in the order they ask for them."""
    scores = iter(scores)
    monkeypatch.setattr(rollout_fit_module, "window_rmse", lambda *args: next(scores))


def test_auto_runs_the_fit_where_its_probe_lowers_the_validation_score(noise_free, monkeypatch):
    _scripted_scores(monkeypatch, [1.0, 0.97, 1.0, 0.8])  # the probe: -3 %; the fit: -20 %
    _, result = _train(noise_free, rollout_fit_windows=100)
    out = result.rollout_fit
    assert out["probe"]["validation_before"] == 1.0 and out["probe"]["validation_after"] == 0.97
    assert out["ran"] and out["kept"] and out["iterations"] == rollout_fit_module.AUTO_ITERATIONS
    assert out["windows"] == 100 and out["steps"] == 15


def test_auto_leaves_the_model_as_without_the_fit_where_its_probe_gains_too_little(noise_free, monkeypatch):
    plain, _ = _train(noise_free, rollout_fit_iterations=0)
    _scripted_scores(monkeypatch, [1.0, 0.99])  # -1 %, short of PROBE_GAIN
    net, result = _train(noise_free, rollout_fit_windows=100)
    out = result.rollout_fit
    assert out["probe"]["validation_after"] == 0.99 and out["ran"] is False and out["iterations"] == 0
    for key, value in plain.state_dict().items():  # K and B among them
        assert torch.equal(value, net.state_dict()[key]), key


def test_auto_probes_half_way_through_a_time_budget_and_keeps_the_budget(noise_free, monkeypatch):
    from test_training import SimulatedClock

    from koopfast.learn import trainer as trainer_module

    clock = SimulatedClock(0.002)
    monkeypatch.setattr("koopfast.learn.clock.now", clock)
    probed_at, probe = [], trainer_module.probe_rollout_fit
    monkeypatch.setattr(trainer_module, "probe_rollout_fit", lambda *a: probed_at.append(clock.now) or probe(*a))
    _scripted_scores(monkeypatch, [1.0, 0.5, 1.0, 0.8])
    budget = 4.0
    _, result = _train(noise_free, max_epochs=10**6, time_budget_s=budget, rollout_fit_windows=100)
    epochs_after = [h for h in result.history if h["time_s"] > probed_at[0]]
    assert len(probed_at) == 1 and 0.4 * budget <= probed_at[0] <= 0.7 * budget and epochs_after
    assert result.rollout_fit["ran"] and result.stop_reason.startswith("time budget")
    assert result.wall_time_s <= 1.05 * budget


def test_auto_probes_an_ensemble_on_its_first_member(noise_free, monkeypatch):
    from koopfast.learn import trainer as trainer_module

    events, probe = [], trainer_module.probe_rollout_fit
    monkeypatch.setattr(trainer_module, "probe_rollout_fit", lambda *a: events.append("probe") or probe(*a))
    _scripted_scores(monkeypatch, [1.0, 0.5, 1.0, 0.8])
    _, result = train_ensemble(
        ModelConfig(hidden=[16], n_observables=4),
        noise_free.train,
        noise_free.validation,
        _config(max_epochs=2, rollout_fit_windows=100),
        members=2,
        on_epoch=lambda model, _: events.append(id(model)),
    )
    first, second = events[0], events[-1]
    assert events == [first, first, "probe", second, second] and first != second
    assert result.rollout_fit["ran"] and result.rollout_fit["kept"]


def test_auto_has_no_rollout_fit_for_the_autoencoder(noise_free):
    _, result = _train(noise_free, ModelConfig(kind="autoencoder", hidden=[16], n_observables=4), objective="lusch")
    assert result.rollout_fit == {}


def test_auto_takes_the_ensembles_rollout_fit_time_from_every_member_alike(noise_free, monkeypatch):
    from test_training import SimulatedClock

    from koopfast.learn import ensemble as ensemble_module
    from koopfast.learn import trainer as trainer_module

    monkeypatch.setattr("koopfast.learn.clock.now", SimulatedClock(0.002))
    _scripted_scores(monkeypatch, [1.0, 0.5, 1.0, 0.8])
    # The fit's expected seconds: 2 s for the merged pair (a quarter of the budget), 1 s a member.
    monkeypatch.setattr(trainer_module, "rollout_fit_seconds", lambda *args: 1.0)
    monkeypatch.setattr(ensemble_module, "rollout_fit_seconds", lambda *args: 2.0)
    budget = 8.0
    _, result = train_ensemble(
        ModelConfig(hidden=[16], n_observables=4),
        noise_free.train,
        noise_free.validation,
        _config(max_epochs=10**6, time_budget_s=budget, rollout_fit_windows=100),
        members=2,
    )
    epochs = [sum(1 for h in result.history if h.get("member") == i) for i in (0, 1)]
    assert result.rollout_fit["ran"] and "probe" in result.rollout_fit
    assert min(epochs) >= 0.7 * max(epochs), epochs
    assert result.wall_time_s <= 1.05 * budget


def test_a_rollout_fit_that_pushes_rho_past_the_spectral_radius_bound_is_not_kept(noise_free, monkeypatch):
    import importlib
    import warnings

    from koopfast.errors import SpectralRadiusWarning

    refit_module = importlib.import_module("koopfast.learn.refit")  # the package exports `refit`, the function

    plain, _ = _train(noise_free, rollout_fit_iterations=0)

    def explosive_rows(model, fit):  # state rows of a "fit" that doubles the state every step
        n, p = model.n_read_by_correction, model.n_lifted
        rows = torch.cat([model.K[:n], model.B[:n]], dim=1).clone()
        rows[:, :n] = 2.0 * torch.eye(n, dtype=rows.dtype)
        rows[:, n:p] = 0.0  # reading no observable, no observable rows can bring that growth within the bound
        fit.outcome = {"ran": True, "kept": True}
        return rows

    monkeypatch.setattr(refit_module, "fit_state_rows", explosive_rows)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SpectralRadiusWarning)
        net, result = _train(noise_free, rollout_fit_iterations=5, rollout_fit_windows=100)
    out = result.rollout_fit
    assert out["kept"] is False and out["spectral_radius"] > 1.5 and out["reason"].startswith("rho(K)")
    assert torch.equal(net.K, plain.K) and torch.equal(net.B, plain.B)  # the least-squares refit's
