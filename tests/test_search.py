"""RLDK with fixed Fourier features beside its learned observables (torch, the Rust engine and the
file agree), and `train_architectures`, which keeps the candidate with the best validation score."""

import json
from dataclasses import replace

import numpy as np
import pytest

from koopfast import FileFormatError, generate_dataset
from koopfast.baselines import fourier_layer
from koopfast.koopman_model import load

torch = pytest.importorskip("torch")

from koopfast.learn import (  # noqa: E402
    Architecture,
    ModelConfig,
    TrainConfig,
    TrainResult,
    build_model,
    from_koopman_model,
    to_koopman_model,
    train_architectures,
    train_model,
)
from koopfast.learn.search import resolve_architectures  # noqa: E402
from koopfast.validation import validation_windows, window_rmse  # noqa: E402


def _fourier_net():
    net = build_model(ModelConfig(hidden=[8], n_observables=3, fourier_features=5, fourier_seed=7, x_eq=[0.3, -0.1]))
    net.set_normalisation([0.1, 0.2], [1.5, 0.7])
    return net


def test_fixed_fourier_features_follow_the_learned_observables():
    net = _fourier_net()
    w, b = fourier_layer(2, 5, 1.0, np.random.default_rng(7))
    np.testing.assert_array_equal(net.fourier_weight.numpy(), w)
    x = np.random.default_rng(0).normal(size=(9, 2))
    x_eq, mean, std = np.array([0.3, -0.1]), np.array([0.1, 0.2]), np.array([1.5, 0.7])
    features = lambda v: np.cos(((v - mean) / std) @ w.T + b)  # noqa: E731
    psi = lambda v: net.psi(torch.from_numpy((v - mean) / std)).detach().numpy()  # noqa: E731
    want = np.hstack([x - x_eq, psi(x) - psi(x_eq[None]), features(x) - features(x_eq[None])])
    got = net.lift(torch.from_numpy(x)).detach().numpy()
    assert net.n_lifted == 10
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
    assert torch.all(net.lift(torch.tensor([[0.3, -0.1]], dtype=torch.float64)) == 0)
    # The Rust engine lifts the same, to rounding.
    np.testing.assert_allclose(to_koopman_model(net, 0.01).lift(x), want, rtol=0, atol=1e-13)


def test_fixed_features_survive_the_file_and_the_torch_form(tmp_path):
    net = _fourier_net()
    model = to_koopman_model(net, 0.01)
    path = model.save(tmp_path / "m.npz")
    back = load(path)
    x = np.random.default_rng(1).normal(size=(6, 2))
    assert back.fixed_activation == "cos" and len(back.fixed) == 1
    np.testing.assert_array_equal(back.lift(x), model.lift(x))
    again = from_koopman_model(back)
    assert again.config.fourier_features == 5
    assert torch.equal(again.lift(torch.from_numpy(x)), net.lift(torch.from_numpy(x)))
    # A file whose fixed layer does not fit its model is refused.
    with np.load(path) as z:
        arrays = dict(z)
    meta = json.loads(str(arrays["meta"][()]))
    arrays["fixed.0.weight"] = arrays["fixed.0.weight"][:4]
    meta["layers"]["fixed"][0]["shape"] = [4, 2]
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(FileFormatError, match="inconsistent model file"):
        load(tmp_path / "bad.npz")


@pytest.mark.parametrize(
    "settings, message",
    [
        ({"fourier_features": 4, "members": 2}, "fourier_features: fixed features go with one network"),
        ({"fourier_features": -1}, "fourier_features: expected >= 0"),
        ({"fourier_features": 4, "fourier_length_scale": 0.0}, "fourier_length_scale: expected > 0"),
        ({"fourier_features": 4, "kind": "autoencoder"}, "fourier_features: fixed features are an RLDK option"),
    ],
)
def test_bad_fixed_feature_settings_name_themselves(settings, message):
    with pytest.raises(ValueError, match=message):
        build_model(ModelConfig(**settings))


@pytest.fixture(scope="module")
def data():
    return generate_dataset(n_trajectories=120, n_steps=60, seed=4).split(seed=0)


SMALL = [
    Architecture("tiny", model={"hidden": [8], "n_observables": 2}),
    Architecture("pair", model={"hidden": [8], "n_observables": 2}, members=2),
    Architecture("fixed", model={"hidden": [8], "n_observables": 2, "fourier_features": 20}, train={"ridge": 1e-8}),
]


def _config(**settings):
    defaults = {"horizon": 5, "batch_size": 32, "batches_per_epoch": 2, "max_epochs": 2, "time_budget_s": None}
    return TrainConfig(**{**defaults, "progress": False, "threads": 1, "validation_trajectories": 30, **settings})


def test_the_search_keeps_the_candidate_with_the_best_validation_score(data):
    seen = {}
    net, result = train_architectures(
        ModelConfig(), data.train, data.validation, _config(), SMALL, on_candidate=lambda *c: seen.update({c[0]: c})
    )
    tried = {row["name"]: row for row in result.architectures}
    assert list(seen) == list(tried) and seen[result.architecture][1] is net
    assert list(tried) == ["tiny", "pair", "fixed"]
    # Each score is the validation RMSE of that candidate trained on its own, recomputed here.
    windows = validation_windows(data.validation, 30, 5)
    for a in SMALL:
        alone, _ = train_model(
            ModelConfig(**a.model), data.train, data.validation, _config(**a.train), members=a.members
        )
        score = window_rmse(to_koopman_model(alone, data.train.dt), *windows)
        assert tried[a.name]["validation_score"] == pytest.approx(score, rel=1e-12), a.name
        assert tried[a.name]["members"] == a.members and tried[a.name]["model"] == a.model
    best = min(tried, key=lambda name: tried[name]["validation_score"])
    assert result.architecture == best
    assert net.n_lifted == {"tiny": 4, "pair": 6, "fixed": 24}[best]


def test_the_local_search_splits_what_is_left_of_the_budget(data, monkeypatch):
    budgets, clock = [], [0.0]

    def fake_train(architecture, base, train_set, validation_set, config, on_epoch=None):
        budgets.append(config.time_budget_s)
        clock[0] += 10.0  # each candidate takes 10 s of the simulated clock
        return build_model(replace(base, **architecture.model)), TrainResult(horizon=5)

    monkeypatch.setattr("koopfast.learn.clock.now", lambda: clock[0])
    monkeypatch.setattr("koopfast.learn.search._train_one", fake_train)
    train_architectures(ModelConfig(), data.train, data.validation, _config(time_budget_s=60.0), SMALL)
    assert budgets == pytest.approx([20.0, 25.0, 40.0])  # 60/3, (60 - 10)/2, (60 - 20)/1


def test_bad_candidate_lists_are_refused(data):
    with pytest.raises(Exception, match="architectures: expected 'auto'"):
        resolve_architectures("best")
    with pytest.raises(Exception, match="architectures: expected names among"):
        resolve_architectures(["single", "huge"])
    with pytest.raises(Exception, match="distinct names"):
        resolve_architectures(["single", "single"])
    with pytest.raises(Exception, match="runner: expected one of"):
        train_architectures(ModelConfig(), data.train, data.validation, _config(), ["single"], runner="slurm")
    with pytest.raises(Exception, match="model_config: the candidates are RLDK models"):
        train_architectures(ModelConfig(kind="autoencoder"), data.train, data.validation, _config(), ["single"])
    assert [a.name for a in resolve_architectures("auto")] == ["ensemble", "single", "paper", "fourier"]


def test_koopfast_train_records_what_it_tried(tmp_path, capsys):
    from koopfast.cli import main

    path, out = tmp_path / "d.npz", tmp_path / "m.npz"
    assert main(["generate", "--out", str(path), "--n-trajectories", "40", "--n-steps", "60"]) == 0
    argv = ["train", "--data", str(path), "--out", str(out), "--max-epochs", "1", "--batch-size", "32"]
    assert main([*argv, "--horizon", "5", "--architectures", "single", "paper"]) == 0
    printed = capsys.readouterr().out
    model = load(out)
    assert [row["name"] for row in model.info["architectures"]] == ["single", "paper"]
    chosen = model.info["architecture"]
    assert f"'{chosen}', chosen by the validation score" in printed
    assert model.n_lifted == {"single": 18, "paper": 4}[chosen]
    history = json.loads(out.with_suffix(".history.json").read_text())
    assert history["architecture"] == chosen


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_ray_trials_choose_as_the_local_search(data, local_ray):
    local = train_architectures(ModelConfig(), data.train, data.validation, _config(), SMALL[:2])[1]
    on_ray = train_architectures(ModelConfig(), data.train, data.validation, _config(), SMALL[:2], runner="ray")[1]
    assert on_ray.architecture == local.architecture
    for a, b in zip(local.architectures, on_ray.architectures):
        assert a["validation_score"] == pytest.approx(b["validation_score"], rel=1e-12)
