"""Units do not matter (`koopfast.standardise`): every fit works in the training data's standardised
coordinates and gives a model in the user's units, so an affine change of units of the states and
inputs changes the predictions by the change of units alone; and a training that goes non-finite
is diagnosed and recovered from, or the user is told why it was given up."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from koopfast import Dataset, generate_dataset
from koopfast.baselines import fit_dmdc, fit_edmdc, fit_edmdc_features
from koopfast.koopman_model import load
from koopfast.standardise import Standardisation, channel_scale, standardised
from koopfast.validation import validation_windows, window_rmse

# (state scale, state offset, input scale, input offset): scales from 1e-3 to 1e3 with offsets
# like a temperature in kelvin; a channel near 350 beside one five decades smaller.
UNITS = {
    "wide": (np.array([1e-3, 1e3]), np.array([350.0, -20.0]), np.array([50.0]), np.array([300.0])),
    "kelvin": (np.array([1.0, 1e-5]), np.array([350.0, 0.0]), np.array([1e3]), np.array([0.0])),
}


def in_units(data: Dataset, units) -> Dataset:
    """`data` with states x ↦ a + s x and inputs u ↦ a_u + s_u u."""
    s, a, su, au = units
    return Dataset(a + s * data.x, au + su * data.u, data.dt)


def back(x: np.ndarray, units) -> np.ndarray:
    """States in `units` back in the original ones."""
    s, a, _, _ = units
    return (x - a) / s


@pytest.fixture(scope="module")
def pendulum():
    return generate_dataset(n_trajectories=200, n_steps=100, process_noise_var=1e-5, seed=11)


LINEAR_FITS = {
    "dmdc": lambda d: fit_dmdc(d),
    "fourier": lambda d: fit_edmdc_features(d, "fourier", 60, 1.0, seed=1),
    "rbf": lambda d: fit_edmdc_features(d, "rbf", 40, 1.0, seed=1),
    "thinplate": lambda d: fit_edmdc_features(d, "thinplate", 40, seed=1),
    "polynomial": lambda d: fit_edmdc(d, degree=3),
}


@pytest.mark.parametrize("units", UNITS, ids=list(UNITS))
@pytest.mark.parametrize("fit", LINEAR_FITS, ids=list(LINEAR_FITS))
def test_a_change_of_units_changes_a_linear_fits_predictions_by_the_change_alone(pendulum, fit, units):
    change = UNITS[units]
    ours, theirs = LINEAR_FITS[fit](pendulum), LINEAR_FITS[fit](in_units(pendulum, change))
    x, u = pendulum.spread_windows(40)
    _, _, su, au = change
    for correct in (True, False):
        expected = ours.rollout(x[:, 0], u[:, :60], correct=correct)
        got = back(theirs.rollout(change[1] + change[0] * x[:, 0], au + su * u[:, :60], correct=correct), change)
        # 1e-8 of the predictions' magnitude: the change of units costs rounding alone.
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-8 * np.abs(expected).max())


def test_dmdc_in_physical_units_matches_a_plain_least_squares_fit_with_an_intercept(pendulum):
    # Independent reference: np.linalg.lstsq on [x, u, 1] in the user's units.
    data = in_units(pendulum, UNITS["wide"])
    model = fit_dmdc(data)
    x, u, x_next = data.pairs()
    theta = np.linalg.lstsq(np.concatenate([x, u, np.ones((len(x), 1))], axis=1), x_next, rcond=None)[0]
    np.testing.assert_allclose(model.K, theta[:2].T, rtol=1e-7, atol=1e-9 * np.abs(model.K).max())
    one_step = np.concatenate([x[:50], u[:50], np.ones((50, 1))], axis=1) @ theta
    # 1e-8: the reference's [x u 1] is ill-conditioned here (a state of 350 ± 0.001 beside the ones).
    np.testing.assert_allclose(model.rollout(x[:50], u[:50, None])[:, 1], one_step, rtol=1e-8)


def test_the_frame_of_constant_and_near_constant_channels():
    # A constant channel keeps scale 1 and is zero in the frame; a varying one is standardised.
    rng = np.random.default_rng(0)
    values = np.stack([rng.normal(5.0, 2.0, 1000), np.full(1000, 350.0), 350.0 + 1e-13 * rng.normal(size=1000)], 1)
    mean, scale = channel_scale(values)
    assert scale[1] == scale[2] == 1.0 and scale[0] == pytest.approx(2.0, rel=0.1)
    frame = standardised(values, mean, scale)
    assert np.all(frame[:, 1:] == 0.0)
    np.testing.assert_allclose(frame[:, 0].mean(), 0.0, atol=1e-12)
    np.testing.assert_allclose(frame[:, 0].std(), 1.0, rtol=1e-12)


def test_a_constant_input_channel_fits_and_is_ignored(pendulum):
    # A second input held at 7 throughout: DMDc cannot tell it from the intercept, and must not fail.
    u = np.concatenate([pendulum.u, np.full(pendulum.u.shape, 7.0)], axis=-1)
    data = Dataset(pendulum.x, u, pendulum.dt)
    for model in (fit_dmdc(data), fit_edmdc_features(data, "fourier", 30, seed=0)):
        assert np.all(np.isfinite(model.K)) and np.all(np.isfinite(model.B))
        single = fit_dmdc(pendulum) if model.kind == "linear" else fit_edmdc_features(pendulum, "fourier", 30, seed=0)
        x, uu = pendulum.spread_windows(10)
        both = np.concatenate([uu, np.full(uu.shape, 7.0)], axis=-1)
        # The same fit to the ridge's share of one more channel (relative to the mean diagonal).
        np.testing.assert_allclose(model.rollout(x[:, 0], both), single.rollout(x[:, 0], uu), atol=1e-6)


def test_the_constant_term_is_saved_loaded_and_holds_the_steady_input(pendulum, tmp_path):
    data = in_units(pendulum, UNITS["wide"])
    model = fit_edmdc_features(data, "fourier", 30, seed=0)
    assert np.abs(model.c).max() > 0
    again = load(model.save(tmp_path / "m.npz"))
    np.testing.assert_array_equal(again.c, model.c)
    x, u = data.spread_windows(5)
    np.testing.assert_array_equal(again.rollout(x[:, 0], u), model.rollout(x[:, 0], u))
    # The steady input holds its state under the corrected one-step map.
    x_hold = data.x_flat.mean(axis=0)
    u_hold = model.steady_input(x_hold)
    step = model.rollout(x_hold[None], u_hold[None, None])[0, 1]
    residual = model.rollout(x_hold[None], np.zeros((1, 1, 1)))[0, 1] - x_hold
    # Least squares with one input for two states: the held residual is the part B cannot reach.
    b = model.B[:2, 0]
    expected = residual - b * (b @ residual) / (b @ b)
    np.testing.assert_allclose(step - x_hold, expected, atol=1e-9 * np.abs(x_hold).max())


def test_the_frame_maps_states_inputs_and_its_anchors():
    rng = np.random.default_rng(3)
    x = np.stack([350.0 + 2.0 * rng.standard_normal((40, 11)), rng.standard_normal((40, 11))], axis=-1)
    data = Dataset(x, 7.0 + 3.0 * rng.standard_normal((40, 10, 1)), 0.1)
    frame = Standardisation.of(data)
    mean = data.x_flat.mean(axis=0)
    # Fits are anchored at the data's mean; the user's model where the data spans zero, else the mean.
    np.testing.assert_allclose(frame.x_eq, [0.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(frame.anchor, [mean[0], 0.0])
    np.testing.assert_allclose(frame.states(mean[None] + data.x_flat.std(axis=0)), [[1.0, 1.0]], rtol=1e-12)
    np.testing.assert_allclose(frame.inputs(frame.u_mean + frame.u_scale), [1.0], rtol=1e-12)
    given = Standardisation.of(data, [351.0, 0.5])
    np.testing.assert_array_equal(given.anchor, [351.0, 0.5])
    np.testing.assert_array_equal(given.fit_anchor, [351.0, 0.5])


torch = pytest.importorskip("torch")

from koopfast.errors import TrainingDivergedError, TrainingWarning  # noqa: E402
from koopfast.learn import ModelConfig, TrainConfig, to_koopman_model, train_default, train_model  # noqa: E402
from koopfast.learn import trainer as trainer_module  # noqa: E402


def _train_config(**overrides) -> TrainConfig:
    # No rollout fit and no spectral bound on the refit: without a time budget their L-BFGS runs on
    # the dictionary's RLDK would take most of the time.
    base = dict(
        horizon=20,
        batch_size=64,
        batches_per_epoch=8,
        max_epochs=4,
        time_budget_s=None,
        progress=False,
        rollout_fit_iterations=0,
        spectral_radius=None,
    )
    return TrainConfig(**{**base, **overrides})


def _net_config() -> ModelConfig:
    return ModelConfig(n_states=2, n_inputs=1, hidden=[16, 16], n_observables=4)


def _held_out_score(model, split) -> float:
    windows = validation_windows(split.test, 40, 20, 20)
    return window_rmse(model, *windows, 1, scale=split.train.x_flat.std(axis=0))


@pytest.fixture(scope="module")
def rldk_in_units(pendulum):
    """RLDK trained on the pendulum in its own units and in each of `UNITS`: (model, result, split)."""
    out = {}
    for name, change in [("original", None), *UNITS.items()]:
        data = pendulum if change is None else in_units(pendulum, change)
        split = data.split(seed=0)
        with warnings.catch_warnings():
            warnings.simplefilter("error", TrainingWarning)  # no batch may go non-finite
            net, result = train_model(_net_config(), split.train, split.validation, _train_config())
        out[name] = (to_koopman_model(net, data.dt, data=split.train), result, split)
    return out


@pytest.mark.parametrize("units", UNITS, ids=list(UNITS))
def test_rldk_trains_alike_in_any_units(rldk_in_units, units):
    model, result, split = rldk_in_units[units]
    reference_model, reference, reference_split = rldk_in_units["original"]
    assert result.recoveries == [] and "non-finite" not in result.stop_reason
    assert len(result.history) == len(reference.history) == 4
    # The held-out score, states scaled by the training data's σ (so unitless), within 2 %.
    ours, theirs = _held_out_score(model, split), _held_out_score(reference_model, reference_split)
    assert np.isfinite(ours) and ours == pytest.approx(theirs, rel=0.02)
    # The model speaks the user's units: its rollouts are the reference's, changed by the units.
    change = UNITS[units]
    x, u = reference_split.test.spread_windows(10)
    expected = reference_model.rollout(x[:, 0], u[:, :20])
    got = back(model.rollout(change[1] + change[0] * x[:, 0], change[3] + change[2] * u[:, :20]), change)
    assert np.sqrt(np.mean((got - expected) ** 2)) < 0.05 * np.sqrt(np.mean(expected**2))


def test_the_default_keeps_the_same_kind_of_candidate_in_any_units(pendulum):
    config = _train_config(max_epochs=2, batches_per_epoch=3)
    kept = []
    for change in (None, UNITS["wide"]):
        data = pendulum if change is None else in_units(pendulum, change)
        split = data.split(seed=0)
        with warnings.catch_warnings():
            warnings.simplefilter("error", TrainingWarning)
            model, result = train_default(split.train, split.validation, config)
        assert not any("not_made" in r["settings"] for r in result.candidates)
        kept.append(result.kept)
    assert kept[0] == kept[1]


def test_a_non_finite_batch_is_diagnosed_and_recovered_from(pendulum, monkeypatch):
    # The weights of the first layer are made NaN after the first epoch: the next batch's loss is
    # non-finite, the training names the tensor, goes back to the best weights with a larger ridge
    # and a smaller step, and ends with a finite model.
    split = pendulum.split(seed=0)

    def poison(net, result):
        if len(result.history) == 1:
            with torch.no_grad():
                next(net.parameters()).fill_(float("nan"))

    with pytest.warns(TrainingWarning, match="non-finite: the weights .* are non-finite") as caught:
        net, result = train_model(_net_config(), split.train, split.validation, _train_config(), on_epoch=poison)
    assert len(result.recoveries) == 1 and len(caught) == 1
    recovery = result.recoveries[0]
    assert recovery["epoch"] == 1 and recovery["batch"] == 0
    assert recovery["ridge"] == max(_train_config().ridge * trainer_module.RECOVERY_RIDGE, 1e-6)
    assert recovery["lr_scale"] == trainer_module.RECOVERY_LR
    assert len(result.history) == 4 and result.history[1]["lr"] < result.history[0]["lr"]
    model = to_koopman_model(net, pendulum.dt)
    assert np.isfinite(_held_out_score(model, split))


def test_a_training_that_keeps_going_non_finite_is_given_up_with_a_warning_in_the_default(pendulum, monkeypatch):
    split = pendulum.split(seed=0)
    monkeypatch.setattr(trainer_module.Trainer, "_loss", lambda self, *a, **k: torch.tensor(float("nan")))
    with pytest.warns(TrainingWarning):
        with pytest.raises(TrainingDivergedError, match="non-finite 4 times"):
            train_model(_net_config(), split.train, split.validation, _train_config())
    with pytest.warns(TrainingWarning) as caught:
        model, result = train_default(split.train, split.validation, _train_config(max_epochs=2))
    given_up = [str(w.message) for w in caught if "was given up" in str(w.message)]
    assert len(given_up) == 2 and given_up[0].startswith("train_default: RLDK was given up")
    networks = [r for r in result.candidates if r["name"].startswith("RLDK")]
    assert networks and all("non-finite" in r["settings"]["not_made"] for r in networks)
    assert result.kept in ("DMDc", "EDMDc (tuned Fourier features)") and model.kind in ("linear", "edmdc")


def test_progress_shows_the_budgets_seconds_and_the_defaults_candidates(pendulum, capsys):
    # A time-budgeted training's bar counts the budget's seconds, a total set once (the epochs end
    # this run long before the budget); the default says which candidate it is on and what it kept.
    split = pendulum.split(seed=0)
    train_model(_net_config(), split.train, split.validation, _train_config(time_budget_s=1000.0, progress=True))
    err = capsys.readouterr().err
    assert "/1000 s" in err and "epoch" not in err.split("/1000 s")[0].rsplit("\r", 1)[-1]
    model, result = train_default(split.train, split.validation, _train_config(max_epochs=1, progress=True))
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("train_default: ")]
    assert lines[0].startswith("train_default: DMDc fitted") and "dictionary tuned" in lines[1]
    assert [line.split(",")[0] for line in lines[2:4]] == [
        "train_default: training RLDK",
        "train_default: training RLDK ensemble",
    ]
    assert lines[-1].startswith(f"train_default: kept {result.kept} (validation scores: DMDc ")
