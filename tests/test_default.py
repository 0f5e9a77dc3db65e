"""The default model (`koopfast.learn.train_default`): DMDc, EDMDc on a tuned Fourier dictionary,
RLDK on it and the network ensemble, scored alike, the best that passes the control checks kept;
and `control_checks`."""

from __future__ import annotations

import itertools
import math
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import koopfast  # noqa: E402
from koopfast import ControlCheckWarning, generate_dataset  # noqa: E402
from koopfast.baselines import fit_dmdc  # noqa: E402
from koopfast.evaluate import evaluate, fresh_trajectories  # noqa: E402
from koopfast.learn import ModelConfig, TrainConfig, control_checks, train_default  # noqa: E402
from koopfast.learn import default as default_module  # noqa: E402
from koopfast.learn.budget import SCORING_S, TUNING_SHARE  # noqa: E402
from koopfast.validation import validation_windows, window_rmse  # noqa: E402

NAMES = ["DMDc", "EDMDc (tuned Fourier features)", "RLDK", "RLDK ensemble"]


def _config(**overrides) -> TrainConfig:
    base = dict(horizon=20, batch_size=64, batches_per_epoch=3, max_epochs=2, time_budget_s=None, progress=False)
    return TrainConfig(**{**base, **overrides})


@pytest.fixture(scope="module")
def data():
    # Little process noise: the short validation windows then see the models' own errors (on the
    # paper's noise level and this little data they rank DMDc first, docs/training.md).
    return generate_dataset(n_trajectories=300, n_steps=100, process_noise_var=1e-5, seed=5).split(seed=0)


@pytest.fixture(scope="module")
def default(data):
    return train_default(data.train, data.validation, _config())


def test_every_candidate_is_scored_alike_and_the_best_is_kept(data, default):
    model, result = default
    rows = result.candidates
    assert [r["name"] for r in rows] == NAMES
    assert model.info["default"]["kept"] == result.kept
    # The scores are the validation windows' RMSE with the training data's σ, recomputed here.
    cfg = _config()
    windows = validation_windows(data.validation, cfg.validation_trajectories, result.horizon, cfg.validation_horizon)
    scale = data.train.x_flat.std(axis=0)
    kept = next(r for r in rows if r["name"] == result.kept)
    assert kept["validation_score"] == pytest.approx(window_rmse(model, *windows, 1, scale=scale), rel=1e-9)
    # The lifted score: pure lifted rollouts over the training horizon, windows one after another.
    h = result.horizon
    lifted_windows = validation_windows(data.validation, cfg.validation_trajectories, h, h, stride=h)
    assert lifted_windows[1].shape[1] == h
    lifted = window_rmse(model, *lifted_windows, 1, scale=scale, correct=False)
    assert kept["lifted_score"] == pytest.approx(lifted, rel=1e-9)
    passing = [i for i, r in enumerate(rows) if r["checks"]["passed"]]
    assert passing and rows[default_module.choose(rows, passing)] is kept
    dmdc = next(r for r in rows if r["name"] == "DMDc")
    assert dmdc["validation_score"] == pytest.approx(window_rmse(fit_dmdc(data.train), *windows, 1, scale=scale))
    # Every candidate made comes back with its model, the kept one being the model returned.
    models = result.candidate_models
    assert result.candidate_models[result.kept] is model
    assert set(models) == {r["name"] for r in rows if np.isfinite(r["validation_score"])}
    for r in rows:
        if r["name"] in models:
            score = window_rmse(models[r["name"]], *windows, 1, scale=scale)
            assert r["validation_score"] == pytest.approx(score, rel=1e-9)
    # The dictionary is the pick of the whole tuning grid (every size, length scale and ridge, and
    # the settings its widening tried past the grid's edge, one size and length scale a step), and
    # the RLDK was built on it.
    edmdc = next(r for r in rows if r["name"].startswith("EDMDc"))["settings"]
    grid = model.info["default"]["dictionary_grid"]
    settings = lambda r: (r["n_features"], r["length_scale"], r["ridge"])  # noqa: E731
    product = set(
        itertools.product(
            default_module.TUNING_FEATURES, default_module.TUNING_LENGTH_SCALES, default_module.TUNING_RIDGES
        )
    )
    assert product <= set(map(settings, grid))
    widened = [r for r in grid if settings(r) not in product]
    path = edmdc["search_path"]
    assert len(path) <= default_module.WIDENINGS
    assert {(p["widened"], p["to"]) for p in path} == {
        (k, r[k])
        for r in widened
        for k in ("n_features", "length_scale", "ridge")
        if r[k] not in {s[k] for s in _grid_rows()}
    }
    assert settings(edmdc) == settings(default_module.simplest_of_tie(grid))
    rldk = next(r for r in rows if r["name"] == "RLDK")["settings"]["model_config"]
    assert rldk["fourier_features"] == edmdc["n_features"] and rldk["n_observables"] == 4
    ensemble = next(r for r in rows if r["name"] == "RLDK ensemble")["settings"]
    assert ensemble["members"] == 2 and ensemble["model_config"]["fourier_features"] == 0


def _grid_rows() -> list[dict]:
    """The tuning grid's settings, as rows."""
    grid = itertools.product(
        default_module.TUNING_FEATURES, default_module.TUNING_LENGTH_SCALES, default_module.TUNING_RIDGES
    )
    return [{"n_features": f, "length_scale": ell, "ridge": r} for f, ell, r in grid]


def _synthetic_evaluate(best_scale: float, best_ridge: float, seen: list):
    """A tuning's `evaluate` whose score is lowest at `best_scale` and `best_ridge` and falls with
    the features; each call is recorded in `seen`."""

    def score(size, scale, ridge):
        return np.log2(scale / best_scale) ** 2 + 100.0 / size + (0.0 if ridge == best_ridge else 0.01)

    def evaluate(size, scale, ridges):
        seen.append((size, scale, tuple(ridges)))
        return [
            {"n_features": size, "length_scale": scale, "ridge": r, "validation_rmse": score(size, scale, r)}
            for r in ridges
        ]

    return evaluate, score


def test_the_dictionary_search_widens_past_its_grids_edge():
    seen: list = []
    evaluate, score = _synthetic_evaluate(0.125, 1e-5, seen)
    grid = [{**r, "validation_rmse": score(r["n_features"], r["length_scale"], r["ridge"])} for r in _grid_rows()]
    path = default_module.widen_search(grid, evaluate, max_features=400)
    # The pick (200 features, ℓ 0.5, ridge 1e-5) sits on three edges: each is stepped past, then ℓ
    # alone, where the fourth step ends the search with the best ℓ (0.125) found.
    assert [(p["widened"], p["to"]) for p in path] == [
        ("length_scale", 0.25),
        ("n_features", 400),
        ("ridge", 1e-2),
        ("length_scale", 0.125),
    ]
    assert seen[1:3] == [(400, 0.5, (1e-8, 1e-5)), (200, 0.5, (1e-2,))] and len(seen) == default_module.WIDENINGS
    pick = default_module.simplest_of_tie(grid)
    assert (pick["n_features"], pick["length_scale"], pick["ridge"]) == (200, 0.125, 1e-5)
    # A pick inside the grid, or the data's feature cap, stops it.
    seen.clear()
    evaluate, score = _synthetic_evaluate(1.0, 1e-8, seen)
    interior = [
        {**r, "validation_rmse": score(r["n_features"], r["length_scale"], r["ridge"]) + 10.0 * (r["n_features"] > 50)}
        for r in _grid_rows()
    ]  # the fewest features win
    assert default_module.widen_search(interior, evaluate, max_features=400) == [] and seen == []
    evaluate, score = _synthetic_evaluate(1.0, 1e-8, seen)
    capped = [{**r, "validation_rmse": score(r["n_features"], r["length_scale"], r["ridge"])} for r in _grid_rows()]
    assert default_module.widen_search(capped, evaluate, max_features=300) == [] and seen == []


def test_a_widening_step_the_budget_cannot_hold_is_skipped_not_the_search():
    seen: list = []
    asked: list = []
    evaluate, score = _synthetic_evaluate(0.125, 1e-5, seen)
    grid = [{**r, "validation_rmse": score(r["n_features"], r["length_scale"], r["ridge"])} for r in _grid_rows()]

    def may_widen(at):  # as if the bound of 400 features would not fit the tuning's share
        asked.append(at["n_features"])
        return at["n_features"] <= 200

    path = default_module.widen_search(grid, evaluate, max_features=400, may_widen=may_widen)
    # The features' step is asked for and skipped each time; the length scale and ridge steps go on.
    assert [(p["widened"], p["to"]) for p in path] == [
        ("length_scale", 0.25),
        ("ridge", 1e-2),
        ("length_scale", 0.125),
        ("length_scale", 0.0625),
    ]
    assert {size for size, _, _ in seen} == {200} and 400 in asked
    # Where no step is allowed, nothing is fitted and the search ends.
    seen.clear()
    assert default_module.widen_search(grid, evaluate, max_features=400, may_widen=lambda at: False) == []
    assert seen == []


def _rows(*scores):
    return [{"validation_score": v, "lifted_score": lifted} for v, lifted in scores]


def test_a_tie_on_the_validation_score_goes_to_a_clearly_better_lifted_score():
    tie = default_module.SCORE_TIE
    # The lowest validation score wins where the lifted scores differ by less than the tie.
    assert default_module.choose(_rows((1.0, 1.0), (1.0 + tie / 2, 1.0 - tie / 4)), [0, 1]) == 0
    # Within the tie of the best score, a lifted score lower by more than the tie wins, the
    # lowest such one of several.
    rows = _rows((1.0, 1.0), (1.01, 0.8), (1.015, 0.7), (1.03, 0.1))
    assert default_module.choose(rows, [0, 1, 2, 3]) == 2
    assert default_module.choose(rows, [0, 1]) == 1
    # Outside the tie a validation score is worse however good its lifted score.
    assert default_module.choose(rows, [0, 3]) == 0
    # A diverging lifted rollout never wins a tie.
    assert default_module.choose(_rows((1.0, math.inf), (1.01, 1.0)), [0, 1]) == 1
    assert default_module.choose(_rows((1.0, 1.0), (1.01, math.inf)), [0, 1]) == 0


def test_the_default_is_not_worse_than_dmdc_on_held_out_data(data, default):
    model, _ = default
    test = fresh_trajectories(koopfast.Pendulum(), n_starts=40, n_steps=200, seed=9)
    ours = evaluate(model, koopfast.Pendulum(), test, horizons_s=(2.0,))
    base = evaluate(fit_dmdc(data.train), koopfast.Pendulum(), test, horizons_s=(2.0,))
    for label in ("u=0", "u~U(-1,1)"):
        a, b = ours.rmse(label, horizon_s=2.0), base.rmse(label, horizon_s=2.0)
        assert a < b, (label, a, b)


def test_the_model_file_records_the_candidates(default, tmp_path):
    model, result = default
    again = koopfast.load(model.save(tmp_path / "default.npz"))
    record = again.info["default"]
    assert record["kept"] == result.kept
    assert [r["name"] for r in record["candidates"]] == NAMES


def test_a_candidate_failing_the_checks_is_not_kept(data, monkeypatch):
    def checks(model, _data):
        failed = model.kind == "rldk"  # the RLDK fails, whatever its score
        return {"stabilisable": True, "lifted_bounded": not failed, "passed": not failed, "reason": "stubbed"}

    monkeypatch.setattr(default_module, "control_checks", checks)
    _, result = train_default(data.train, data.validation, _config(max_epochs=1))
    assert not result.kept.startswith("RLDK")
    rows = {r["name"]: r for r in result.candidates}
    assert rows[result.kept]["validation_score"] == min(
        r["validation_score"] for r in result.candidates if not r["name"].startswith("RLDK")
    )


def test_where_no_candidate_passes_the_best_score_is_kept_and_warned_of(data, monkeypatch):
    def checks(_model, _data):
        return {"stabilisable": False, "lifted_bounded": True, "passed": False, "reason": "stubbed"}

    monkeypatch.setattr(default_module, "control_checks", checks)
    with pytest.warns(ControlCheckWarning, match="no candidate passes the control checks"):
        _, result = train_default(data.train, data.validation, _config(max_epochs=1))
    assert result.kept == min(result.candidates, key=lambda r: r["validation_score"])["name"]


def _stub_stages(monkeypatch, tune_s: float, first_network_s: float) -> list:
    """A simulated clock on which the tuning takes `tune_s` and the first network `first_network_s`
    (then gives up); returns what each network was given."""
    now = [0.0]
    monkeypatch.setattr("koopfast.learn.clock.now", lambda: now[0])
    real_tune = default_module.tune_dictionary

    def slow_tune(*args, **kwargs):
        now[0] += tune_s
        return real_tune(*args, **kwargs)

    seen = []

    def train_members(members, model_config, train_set, validation_set, cfg, on_epoch):
        seen.append((cfg.time_budget_s, cfg.ridge, cfg.spectral_radius, members))
        now[0] += first_network_s if len(seen) == 1 else 0.0
        raise koopfast.TrainingDivergedError("stubbed")

    monkeypatch.setattr(default_module, "tune_dictionary", slow_tune)
    monkeypatch.setattr(default_module, "train_members", train_members)
    return seen


def test_the_networks_shares_are_set_by_the_budget_not_by_what_the_tuning_leaves(data, monkeypatch):
    given = {}
    # A CPU twice as slow: the tuning takes 7 s instead of 3.5 s; the first network uses 8 s of its share.
    for tune_s in (3.5, 7.0):
        seen = _stub_stages(monkeypatch, tune_s, 8.0)
        with pytest.warns(koopfast.TrainingWarning, match="was given up"):
            train_default(data.train, data.validation, _config(time_budget_s=30.0))
        given[tune_s] = seen
    share = ((1 - TUNING_SHARE) * 30.0 - SCORING_S) / 2
    for seen in given.values():
        assert seen[0][0] == pytest.approx(share) and seen[0][1:] == (1e-8, "auto", 1)
        # The ensemble gets its own share, not what the first left, with the training's own ridge.
        assert seen[1][0] == pytest.approx(share) and seen[1][1:] == (TrainConfig().ridge, "auto", 2)
    # A tuning that overran its share leaves the first network half of what is left (30 − 15 − 3 s);
    # the second, with more left than its share, gets its share.
    seen = _stub_stages(monkeypatch, 15.0, 0.0)
    with pytest.warns(koopfast.TrainingWarning, match="was given up"):
        train_default(data.train, data.validation, _config(time_budget_s=30.0))
    assert seen[0][0] == pytest.approx(6.0) and seen[1][0] == pytest.approx(share)


def test_a_network_too_short_for_its_refit_hands_its_share_to_the_next(data, monkeypatch):
    seen = _stub_stages(monkeypatch, 3.5, 0.0)
    # RLDK on the dictionary needs more than its share for its refit; the ensemble needs nothing.
    monkeypatch.setattr(default_module, "network_fit_seconds", lambda _d, _c, members: 100.0 if members == 1 else 0.0)
    with pytest.warns(koopfast.TrainingWarning, match="was given up"):
        _, result = train_default(data.train, data.validation, _config(time_budget_s=30.0))
    share = ((1 - TUNING_SHARE) * 30.0 - SCORING_S) / 2
    assert len(seen) == 1 and seen[0][0] == pytest.approx(2 * share) and seen[0][3] == 2
    rldk = next(r for r in result.candidates if r["name"] == "RLDK")
    assert rldk["settings"]["not_made"].startswith(f"not trained: {share:.1f} s")


def test_on_a_clock_at_half_speed_the_default_keeps_its_shares_and_its_kind(data, monkeypatch):
    # Every stage seems to take twice as long; the budget is long enough that no stage is cut, so
    # what may differ is only what the shares depend on.
    runs = {}
    for speed in (1.0, 0.5):
        start = time.perf_counter()
        monkeypatch.setattr("koopfast.learn.clock.now", lambda s=speed, t0=start: t0 + (time.perf_counter() - t0) / s)
        model, result = train_default(data.train, data.validation, _config(time_budget_s=600.0))
        rows = {r["name"]: r for r in result.candidates}
        shares = [rows[name]["settings"]["train_config"]["time_budget_s"] for name in ("RLDK", "RLDK ensemble")]
        picked = rows["EDMDc (tuned Fourier features)"]["settings"]
        runs[speed] = (shares, model.kind, result.kept, picked["n_features"], picked["length_scale"], picked["ridge"])
    assert runs[0.5] == runs[1.0]
    assert runs[1.0][0] == [pytest.approx(((1 - TUNING_SHARE) * 600.0 - SCORING_S) / 2)] * 2


def test_control_checks_catch_a_growing_lifted_rollout_and_an_unstabilisable_model(data):
    dmdc = fit_dmdc(data.train)
    assert control_checks(dmdc, data.validation)["passed"]
    growing = fit_dmdc(data.train)
    growing.K = growing.K * 1.2  # every mode grows by 20 % a step
    checks = control_checks(growing, data.validation)
    assert not checks["lifted_bounded"] and "leave the data's range" in checks["reason"]
    stuck = fit_dmdc(data.train)
    stuck.K, stuck.B = np.diag([1.05, 0.9]), np.zeros_like(stuck.B)  # a growing mode no input reaches
    checks = control_checks(stuck, data.validation)
    assert not checks["stabilisable"] and not checks["passed"] and "not stabilisable" in checks["reason"]


def _inverted_pendulum(x, u):
    """θ̈ = 4 sin θ + u, upright at θ = 0: open-loop unstable."""
    return np.stack([x[:, 1], 4.0 * np.sin(x[:, 0]) + u[:, 0]], axis=1)


def test_control_checks_close_the_loop_on_a_model_of_an_unstable_plant():
    # Episodes under a stabilising feedback u = −8θ − 3θ̇ plus held noise: every good model of the
    # plant grows under the replayed inputs, so the check closes its rollouts by its own LQR.
    plant = koopfast.PythonSystem(_inverted_pendulum, 2, 1, name="inverted")
    rng = np.random.default_rng(0)
    xs, us = [rng.uniform(-0.3, 0.3, (300, 2))], []
    noise = np.repeat(rng.normal(0.0, 1.0, (300, 50, 1)), 5, axis=1)
    for k in range(250):
        uk = noise[:, k] - xs[-1] @ np.array([[8.0, 3.0]]).T
        us.append(uk)
        xs.append(koopfast.simulate(plant, xs[-1], uk[:, None], 0.02)[:, 1])
    measured = np.stack(xs, 1) + rng.normal(0.0, 1e-3, (300, 251, 2))
    data = koopfast.Dataset(measured, np.stack(us, 1), 0.02).split(seed=0)
    assert default_module.open_loop_growth(data.validation) > 1.02
    model = fit_dmdc(data.train)
    x, u = data.validation.spread_windows(50)
    replayed = model.rollout(x[:, 0], u, correct=False, on_diverge="ignore")
    assert np.nanmax(np.abs(replayed)) > 10 * np.abs(data.validation.x_flat).max()  # what the open-loop check saw
    checks = control_checks(model, data.validation)
    assert checks["passed"] and checks["lifted_check"].startswith("under its LQR")
    # A model whose closed loop still leaves the data's range fails: B scaled down 100-fold, its
    # LQR (designed on it, R = I) barely acts on the true growth it keeps.
    weak = fit_dmdc(data.train)
    weak.B = weak.B * 1e-2
    weak.K = weak.K @ np.diag([1.3, 1.0])
    checks = control_checks(weak, data.validation)
    assert not checks["lifted_bounded"] and "under its LQR" in checks["reason"]


def test_a_given_network_is_the_rldk_candidate(data):
    config = ModelConfig(hidden=[8], n_observables=2)
    _, result = train_default(data.train, data.validation, _config(max_epochs=1), model_config=config)
    assert [r["name"] for r in result.candidates] == NAMES[:3]  # the given network alone
    rldk = next(r for r in result.candidates if r["name"] == "RLDK")
    assert rldk["settings"]["model_config"]["hidden"] == [8]
    with pytest.raises(koopfast.InvalidInputError, match="model_config: expected an RLDK of 2 states"):
        train_default(data.train, data.validation, _config(), model_config=ModelConfig(n_states=3))


def test_the_dictionarys_bound_moves_only_its_observable_rows(data):
    from koopfast.baselines import dictionary_model, normal_equations, solve_normal_equations
    from koopfast.learn.default import bound_observable_rows

    model = dictionary_model(data.train, "fourier", 50, 0.5, 0, None)
    moments = normal_equations(model, data.train, 1)
    solve_normal_equations(model, moments, 1e-8)
    K, B, c = model.K.copy(), model.B.copy(), model.c.copy()
    assert np.abs(np.linalg.eigvals(K)).max() > 1.0  # the plain fit grows: something to bound
    radii = bound_observable_rows(model, moments, 1e-8)
    assert radii["bound"] == 0.999 and radii["after"] <= 0.999 + 1e-9 < radii["before"]
    np.testing.assert_array_equal(model.K[:2], K[:2])
    np.testing.assert_array_equal(model.B[:2], B[:2])
    np.testing.assert_array_equal(model.c[:2], c[:2])
    x, u = data.validation.spread_windows(20)
    model_free = dictionary_model(data.train, "fourier", 50, 0.5, 0, None)
    model_free.K, model_free.B, model_free.c = K, B, c
    # Corrected rollouts read the state rows alone: the same bits.
    np.testing.assert_array_equal(model.rollout(x[:, 0], u), model_free.rollout(x[:, 0], u))


def test_a_dictionary_tuned_on_a_sample_is_picked_again_among_finalists_fitted_on_every_pair(data, monkeypatch):
    from koopfast.baselines import fit_edmdc_features, validation_error
    from koopfast.learn.default import simplest_of_tie, tune_dictionary

    # A sample of 60 of the 240 training trajectories, and a grid small enough to test quickly,
    # on which the finalists reorder the sample's ranking.
    monkeypatch.setattr(default_module, "TUNING_PAIRS", 6000)
    monkeypatch.setattr(default_module, "TUNING_FEATURES", (20, 40))
    monkeypatch.setattr(default_module, "TUNING_LENGTH_SCALES", (0.5, 1.0))
    cfg = _config()
    settings = tune_dictionary(data.train, data.validation, cfg, None).settings
    assert settings["tuned_on_trajectories"] == 60 < len(data.train)
    # The finalists: the sample's pick and the next best size and length scale, each with every ridge.
    key = lambda r: (r["n_features"], r["length_scale"], r["ridge"])  # noqa: E731
    sample_pick = simplest_of_tie(settings["grid"])
    sizes = [(sample_pick["n_features"], sample_pick["length_scale"])]
    for row in sorted(settings["grid"], key=lambda r: r["validation_rmse"]):
        if (row["n_features"], row["length_scale"]) not in sizes:
            sizes.append((row["n_features"], row["length_scale"]))
    finalists = settings["finalists"]
    assert sorted(map(key, finalists)) == sorted(
        (*size, ridge) for size in sizes[: default_module.FINALISTS] for ridge in default_module.TUNING_RIDGES
    )
    # Each scored as fitted on every training pair (refitted here), and picked again among them.
    for row in finalists:
        refit = fit_edmdc_features(data.train, "fourier", row["n_features"], row["length_scale"], row["ridge"], 0)
        score = validation_error(refit, data.validation, steps=cfg.validation_horizon)
        assert row["validation_rmse"] == pytest.approx(score, rel=1e-9)
    assert key(settings) == key(simplest_of_tie(finalists)) != key(sample_pick)


def test_of_a_tie_of_dictionary_scores_the_simplest_setting_is_kept():
    from koopfast.learn.default import simplest_of_tie

    tie = default_module.TUNING_TIE

    def row(n_features, length_scale, ridge, score):
        return {"n_features": n_features, "length_scale": length_scale, "ridge": ridge, "validation_rmse": score}

    best = row(200, 0.5, 1e-8, 1.0)
    # Outside the tie the lowest score is kept, however complex.
    assert simplest_of_tie([best, row(50, 2.0, 1e-5, 1 + 2 * tie)]) is best
    # Inside it: fewest features, then the longest length scale, then the smaller ridge.
    fewer = row(100, 0.5, 1e-8, 1 + tie / 2)
    assert simplest_of_tie([best, fewer]) is fewer
    smoother = row(100, 1.0, 1e-8, 1 + tie / 2)
    assert simplest_of_tie([best, fewer, smoother]) is smoother
    damped = row(100, 1.0, 1e-5, 1 + tie)
    assert simplest_of_tie([best, fewer, damped]) is damped
    assert simplest_of_tie([best, fewer, smoother, damped]) is smoother
    assert simplest_of_tie([best, fewer, damped, smoother]) is smoother


def test_a_network_whose_training_diverges_leaves_the_baselines(data, monkeypatch):
    from koopfast.errors import TrainingDivergedError

    def diverging(*args, **kwargs):
        raise TrainingDivergedError("training gradients became non-finite at epoch 0")

    monkeypatch.setattr(default_module, "train_members", diverging)
    with pytest.warns(koopfast.TrainingWarning, match="was given up, the other candidates stand: training gradients"):
        model, result = train_default(data.train, data.validation, _config())
    rows = {r["name"]: r for r in result.candidates}
    for name in ("RLDK", "RLDK ensemble"):
        assert rows[name]["validation_score"] == np.inf and "non-finite" in rows[name]["checks"]["reason"]
    assert result.kept in ("DMDc", "EDMDc (tuned Fourier features)") and model.kind in ("linear", "edmdc")


def test_a_networks_refit_is_costed_by_its_own_lifted_size():
    dictionary = {"fit_s": 8.0, "n_features": 198}
    ensemble = ModelConfig(n_states=2, n_inputs=1, n_observables=16)
    assert default_module.network_fit_seconds(dictionary, ensemble, 2) == pytest.approx(8.0 * (34 / 200) ** 2)
    on_it = ModelConfig(n_states=2, n_inputs=1, n_observables=4, fourier_features=198)
    assert default_module.network_fit_seconds(dictionary, on_it, 1) == pytest.approx(8.0 * (204 / 200) ** 2)


def test_no_network_is_trained_where_the_budget_left_cannot_hold_its_refit(data, monkeypatch):
    now = [0.0]
    monkeypatch.setattr("koopfast.learn.clock.now", lambda: now[0])
    real_tune = default_module.tune_dictionary

    def slow_tune(*args, **kwargs):
        now[0] += 25.0  # 2 s of a 30 s budget left after the tuning and the scoring's share
        return real_tune(*args, **kwargs)

    def train_members(*args, **kwargs):
        raise AssertionError("trained without the budget for it")

    monkeypatch.setattr(default_module, "tune_dictionary", slow_tune)
    monkeypatch.setattr(default_module, "train_members", train_members)
    model, result = train_default(data.train, data.validation, _config(time_budget_s=30.0))
    rows = {r["name"]: r for r in result.candidates}
    # 2 s left: 1 s each.
    assert rows["RLDK"]["validation_score"] == np.inf and rows["RLDK"]["checks"]["reason"].startswith(
        "not trained: 1.0 s"
    )
    assert rows["RLDK ensemble"]["checks"]["reason"].startswith("not trained: 2.0 s")
    assert not result.kept.startswith("RLDK") and model.kind in ("linear", "edmdc")
