"""Training side (torch): the least-squares layer, models, the training loop, model files."""

import copy
import json

import numpy as np
import pytest
import torch

import koopfast
from koopfast import FileFormatError, generate_dataset
from koopfast.baselines import fit_dmdc
from koopfast.evaluate import evaluate, fresh_trajectories
from koopfast.lstsq import fit_koopman
from koopfast.model import load
from koopfast.models import ModelConfig, build_model, from_koopman_model, to_koopman_model
from koopfast.train import TrainConfig, TrainingDivergedError, refit, train


def test_lstsq_layer_passes_gradcheck():
    g = torch.Generator().manual_seed(0)
    z = torch.randn(40, 4, dtype=torch.float64, generator=g, requires_grad=True)
    u = torch.randn(40, 1, dtype=torch.float64, generator=g, requires_grad=True)
    z_next = torch.randn(40, 4, dtype=torch.float64, generator=g, requires_grad=True)

    def fn(z, u, z_next):
        fit = fit_koopman(z, u, z_next, ridge=1e-3)
        return fit.K, fit.B

    assert torch.autograd.gradcheck(fn, (z, u, z_next), eps=1e-6, atol=1e-7)


def test_lstsq_recovers_a_linear_system_exactly():
    rng = np.random.default_rng(1)
    K = rng.normal(size=(5, 5)) * 0.3
    B = rng.normal(size=(5, 2))
    z = rng.normal(size=(500, 5))
    u = rng.normal(size=(500, 2))
    fit = fit_koopman(torch.tensor(z), torch.tensor(u), torch.tensor(z @ K.T + u @ B.T), ridge=0.0, with_condition=True)
    np.testing.assert_allclose(fit.K.numpy(), K, atol=1e-11)
    np.testing.assert_allclose(fit.B.numpy(), B, atol=1e-11)
    assert 1 <= fit.condition < 100


def test_lstsq_float64_even_for_float32_inputs():
    z = torch.randn(100, 3)
    fit = fit_koopman(z, torch.randn(100, 1), z)
    assert fit.K.dtype == torch.float64
    np.testing.assert_allclose(fit.K.numpy(), np.eye(3), atol=1e-6)


@pytest.mark.parametrize("kind", ["rldk", "autoencoder"])
def test_equilibrium_lifts_to_zero(kind):
    net = build_model(ModelConfig(kind=kind, hidden=[8], n_observables=4, x_eq=[0.3, -0.1]))
    net.set_normalisation([0.1, 0.2], [1.5, 0.7])
    z = net.lift(torch.tensor([[0.3, -0.1]], dtype=torch.float64))
    assert torch.all(z == 0)


def test_paper_preset():
    net = build_model(ModelConfig.paper())
    assert sum(p.numel() for p in net.parameters()) == 326 and net.n_lifted == 4


@pytest.fixture(scope="module")
def small_data():
    ds = generate_dataset(n_trajectories=500, n_steps=100, seed=4)
    return ds.split(seed=0)


@pytest.fixture(scope="module")
def trained(small_data):
    net = build_model(ModelConfig(hidden=[32, 32], n_observables=8))
    cfg = TrainConfig(horizon=20, batch_size=128, batches_per_epoch=10, max_epochs=12, time_budget_s=None, progress=False, seed=3)
    result = train(net, small_data.train, small_data.validation, cfg)
    return net, result, cfg


def test_training_beats_dmdc_on_held_out_data(small_data, trained):
    net, result, _ = trained
    assert result.best_epoch >= 0 and np.isfinite(result.condition_number)
    model = to_koopman_model(net, small_data.train.dt)
    dmdc = fit_dmdc(small_data.train)
    test = fresh_trajectories(koopfast.Pendulum(), n_starts=40, n_steps=200, seed=9)
    ours, base = evaluate(model, koopfast.Pendulum(), test, horizons_s=(2.0,)), evaluate(dmdc, koopfast.Pendulum(), test, horizons_s=(2.0,))
    for label in ("u=0", "u~U(-1,1)"):
        a = ours["inputs"][label]["corrected"]["bounded"]["2s"]["pooled"]
        b = base["inputs"][label]["corrected"]["bounded"]["2s"]["pooled"]
        assert a < 0.5 * b, (label, a, b)
    assert ours["one_step"]["theta_dot"] < base["one_step"]["theta_dot"]


def test_training_is_reproducible(small_data):
    def run(budget):
        net = build_model(ModelConfig(hidden=[16], n_observables=4))
        cfg = TrainConfig(horizon=5, batch_size=32, batches_per_epoch=3, max_epochs=2, time_budget_s=budget, progress=False, seed=11, threads=1)
        train(net, small_data.train, small_data.validation, cfg)
        return net.state_dict()

    a, b = run(None), run(None)
    assert all(torch.equal(a[k], b[k]) for k in a)
    # A time budget that max_epochs ends first leaves the schedule, and so the weights, untouched.
    c = run(1000.0)
    assert all(torch.equal(a[k], c[k]) for k in a)


def test_refit_equals_one_big_least_squares(small_data, trained):
    net = trained[0]
    refit(net, small_data.train, ridge=0.0, chunk=77)
    x, u = torch.tensor(small_data.train.x), torch.tensor(small_data.train.u)
    with torch.no_grad():
        z = net.lift(x.reshape(-1, 2)).reshape(x.shape[0], x.shape[1], -1)
        fit = fit_koopman(z[:, :-1].reshape(-1, z.shape[-1]), u.reshape(-1, 1), z[:, 1:].reshape(-1, z.shape[-1]), ridge=0.0)
    np.testing.assert_allclose(net.K.numpy(), fit.K.numpy(), atol=1e-8)


def test_interrupt_keeps_the_best_model_and_checkpoint(small_data, tmp_path):
    net = build_model(ModelConfig(hidden=[16], n_observables=4))
    calls = []

    def interrupt(model, result):
        calls.append(result.best_validation_rmse)
        if len(calls) == 3:
            raise KeyboardInterrupt

    ckpt = tmp_path / "best.npz"
    cfg = TrainConfig(horizon=5, batch_size=32, batches_per_epoch=3, max_epochs=50, time_budget_s=None, progress=False, checkpoint=str(ckpt))
    result = train(net, small_data.train, small_data.validation, cfg, on_epoch=interrupt)
    assert result.stop_reason.startswith("interrupted") and len(result.history) == 3
    saved = load(ckpt)
    assert saved.info["checkpoint"]["epoch"] == result.best_epoch
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best.npz", "best.npz.state"]


def _resume_config(ckpt, **overrides):
    return TrainConfig(**{"horizon": 5, "batch_size": 32, "batches_per_epoch": 3, "max_epochs": 5, "time_budget_s": None,
                          "progress": False, "seed": 5, "threads": 1, "checkpoint": str(ckpt), **overrides})


def test_resuming_after_an_interrupt_gives_the_uninterrupted_result(small_data, tmp_path):
    mcfg = ModelConfig(hidden=[16], n_observables=4)
    whole = build_model(mcfg)
    full = train(whole, small_data.train, small_data.validation, _resume_config(tmp_path / "a.npz"))

    def interrupt(model, result):
        if len(result.history) == 2:
            raise KeyboardInterrupt

    part = build_model(mcfg)
    stopped = train(part, small_data.train, small_data.validation, _resume_config(tmp_path / "b.npz"), on_epoch=interrupt)
    assert stopped.stop_reason.startswith("interrupted") and len(stopped.history) == 2
    resumed_net = build_model(mcfg, seed=123)  # different initial weights: all must come from the state file
    resumed = train(resumed_net, small_data.train, small_data.validation, _resume_config(tmp_path / "b.npz"), resume=str(tmp_path / "b.npz.state"))
    a, b = whole.state_dict(), resumed_net.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [h["loss"] for h in resumed.history] == [h["loss"] for h in full.history]
    assert resumed.best_epoch == full.best_epoch and resumed.stop_reason == full.stop_reason


def test_bad_or_incompatible_training_states_are_refused(small_data, tmp_path):
    from koopfast.train import CheckpointError

    mcfg = ModelConfig(hidden=[16], n_observables=4)
    cfg = _resume_config(tmp_path / "c.npz", max_epochs=1)
    train(build_model(mcfg), small_data.train, small_data.validation, cfg)
    state = tmp_path / "c.npz.state"
    raw = state.read_bytes()
    cases = {
        "missing": (tmp_path / "none.state", cfg, mcfg, "not found"),
        "truncated": (raw[: len(raw) // 2], cfg, mcfg, "unreadable or corrupt"),
        "garbage": (b"not a checkpoint at all", cfg, mcfg, "unreadable or corrupt"),
        "model file": ((tmp_path / "c.npz").read_bytes(), cfg, mcfg, "unreadable or corrupt|not a koopfast training-state"),
        "other settings": (raw, _resume_config(tmp_path / "c.npz", max_epochs=1, horizon=7), mcfg, "horizon"),
        "other model": (raw, cfg, ModelConfig(hidden=[8], n_observables=4), "saved for model"),
    }
    for name, (content, c, m, match) in cases.items():
        path = content if isinstance(content, type(tmp_path)) else tmp_path / f"{name}.state"
        if not isinstance(content, type(tmp_path)):
            path.write_bytes(content)
        with pytest.raises(CheckpointError, match=match):
            train(build_model(m), small_data.train, small_data.validation, c, resume=str(path))


def test_non_finite_loss_stops_with_a_clear_error(small_data, monkeypatch):
    import koopfast.train as train_module

    calls = {"n": 0}
    real_fit = train_module.fit_koopman

    def fit_that_breaks(*args, **kwargs):
        calls["n"] += 1
        fit = real_fit(*args, **kwargs)
        return fit._replace(K=fit.K * float("nan")) if calls["n"] == 9 else fit

    monkeypatch.setattr(train_module, "fit_koopman", fit_that_breaks)
    net = build_model(ModelConfig(hidden=[16], n_observables=4))
    cfg = TrainConfig(horizon=5, batch_size=32, batches_per_epoch=5, max_epochs=10, time_budget_s=None, progress=False, stability_weight=0.0)
    with pytest.raises(TrainingDivergedError, match="non-finite at epoch 1; the model holds the best weights \\(epoch 0\\)"):
        train(net, small_data.train, small_data.validation, cfg)
    assert all(torch.all(torch.isfinite(p)) for p in net.parameters())


def test_lstsq_propagates_non_finite_data():
    z = torch.ones(10, 2, dtype=torch.float64)
    z[3, 1] = float("nan")
    fit = fit_koopman(z, torch.ones(10, 1, dtype=torch.float64), z)
    assert torch.all(torch.isnan(fit.K)) and torch.all(torch.isnan(fit.B))


def test_bad_training_arguments(small_data):
    net = build_model(ModelConfig(hidden=[8], n_observables=2))
    with pytest.raises(ValueError, match="horizon"):
        train(net, small_data.train, small_data.validation, TrainConfig(horizon=1000, progress=False))
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA"):
            train(net, small_data.train, small_data.validation, TrainConfig(device="cuda", progress=False))
    with pytest.raises(ValueError, match="keep: expected 'best' or 'last'"):
        train(net, small_data.train, small_data.validation, TrainConfig(keep="worst", progress=False))
    with pytest.raises(ValueError, match="dtype: expected 'float64' or 'float32'"):
        train(net, small_data.train, small_data.validation, TrainConfig(dtype="float16", progress=False))


def test_float32_training_returns_a_float64_model(small_data):
    dtypes = []
    net = build_model(ModelConfig(hidden=[16], n_observables=4))
    cfg = TrainConfig(horizon=5, batch_size=32, batches_per_epoch=3, max_epochs=3, time_budget_s=None, progress=False, dtype="float32")
    result = train(net, small_data.train, small_data.validation, cfg, on_epoch=lambda m, r: dtypes.append(m.psi[0].weight.dtype))
    assert dtypes == [torch.float32] * 3 and np.isfinite(result.condition_number)
    assert all(t.dtype == torch.float64 for t in [*net.parameters(), *net.buffers()])
    K = net.K.clone()
    refit(net, small_data.train, ridge=cfg.ridge)
    assert torch.equal(K, net.K)  # the final refit already ran in float64 on these weights


def test_a_time_budget_anneals_the_learning_rate(small_data):
    net = build_model(ModelConfig(hidden=[16], n_observables=4))
    cfg = TrainConfig(horizon=5, batch_size=32, batches_per_epoch=3, max_epochs=10**6, time_budget_s=1.0, progress=False, lr_final_fraction=0.01)
    result = train(net, small_data.train, small_data.validation, cfg)
    lrs = [h["lr"] for h in result.history]
    assert result.stop_reason.startswith("time budget") and lrs == sorted(lrs, reverse=True)
    assert lrs[-1] < 0.05 * cfg.lr  # the epoch budget alone would have left it at ~cfg.lr


def test_keep_last_ends_with_the_last_weights(small_data):
    seen = []
    net = build_model(ModelConfig(hidden=[16], n_observables=4))
    cfg = TrainConfig(horizon=5, batch_size=32, batches_per_epoch=3, max_epochs=4, time_budget_s=None, progress=False, keep="last")
    train(net, small_data.train, small_data.validation, cfg, on_epoch=lambda m, r: seen.append(copy.deepcopy(m.psi.state_dict())))
    assert all(torch.equal(v, seen[-1][k]) for k, v in net.psi.state_dict().items())


@pytest.mark.parametrize("kind", ["rldk", "autoencoder"])
def test_model_file_round_trip_is_bit_exact(kind, small_data, tmp_path):
    net = build_model(ModelConfig(kind=kind, hidden=[12, 12], n_observables=5, activation="selu"))
    net.set_normalisation([0.1, -0.2], [1.3, 0.8])
    with torch.no_grad():
        net.K.copy_(torch.eye(net.n_lifted, dtype=torch.float64) + 1e-3 * torch.randn(net.n_lifted, net.n_lifted, dtype=torch.float64))
        net.B.normal_()
    model = to_koopman_model(net, 0.01, {"note": "test"})
    path = model.save(tmp_path / "m.npz")
    back = load(path)
    for name in ("K", "B", "x_eq", "norm_mean", "norm_std"):
        assert np.array_equal(getattr(back, name), getattr(model, name))
    assert all(np.array_equal(w1, w2) and np.array_equal(b1, b2) for (w1, b1), (w2, b2) in zip(back.encoder + back.decoder, model.encoder + model.decoder))
    assert back.info["note"] == "test" and back.kind == kind
    x0 = small_data.test.x[:7, 0]
    u = small_data.test.u[:7, :50]
    np.testing.assert_array_equal(back.rollout(x0, u), model.rollout(x0, u))
    # The numpy forward pass (written from the documented format) matches torch float64.
    with torch.no_grad():
        ref = from_koopman_model(back).rollout(torch.tensor(x0), torch.tensor(u)).numpy()
        lifted_ref = net.lift(torch.tensor(x0)).numpy()
    np.testing.assert_allclose(back.rollout(x0, u), ref, atol=1e-12)
    np.testing.assert_allclose(back.lift(x0), lifted_ref, atol=1e-13)


def _resave(src, dst, meta_change=None, **arrays_change):
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"][()]))
    if meta_change:
        meta.update(meta_change)
    arrays["meta"] = np.array(json.dumps(meta))
    arrays.update(arrays_change)
    np.savez(dst, **arrays)


def test_bad_model_files_are_refused_clearly(tmp_path, small_data):
    net = build_model(ModelConfig(hidden=[8], n_observables=3))
    good = to_koopman_model(net, 0.01).save(tmp_path / "good.npz")
    raw = good.read_bytes()
    with pytest.raises(FileNotFoundError, match="model file not found"):
        load(tmp_path / "nope.npz")
    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 3])
    with pytest.raises(FileFormatError, match="unreadable or corrupt"):
        load(tmp_path / "trunc.npz")
    flipped = bytearray(raw)
    flipped[len(raw) // 2] ^= 0xFF
    (tmp_path / "flip.npz").write_bytes(bytes(flipped))
    with pytest.raises(FileFormatError):
        load(tmp_path / "flip.npz")
    with pytest.raises(FileFormatError, match="not a koopfast model"):
        load(small_data.test.save(tmp_path / "dataset.npz"))
    _resave(good, tmp_path / "v2.npz", {"format_version": 2})
    with pytest.raises(FileFormatError, match="model format version 2"):
        load(tmp_path / "v2.npz")
    _resave(good, tmp_path / "shape.npz", K=np.zeros((3, 3)))
    with pytest.raises(FileFormatError, match="inconsistent model file.*K has shape"):
        load(tmp_path / "shape.npz")
    _resave(good, tmp_path / "act.npz", {"activation": "swish"})
    with pytest.raises(FileFormatError, match="inconsistent model file.*activation"):
        load(tmp_path / "act.npz")
    _resave(good, tmp_path / "layer.npz", **{"encoder.1.weight": np.zeros((3, 5))})
    with pytest.raises(FileFormatError, match="inconsistent model file"):
        load(tmp_path / "layer.npz")


def test_evaluation_report_has_every_number(small_data):
    dmdc = fit_dmdc(small_data.train)
    test = fresh_trajectories(koopfast.Pendulum(), n_starts=30, n_steps=300, seed=1)
    res = evaluate(dmdc, koopfast.Pendulum(), test, horizons_s=(1.0, 3.0))
    for label in ("u=0", "u~U(-1,1)"):
        entry = res["inputs"][label]
        assert entry["n_bounded"] + entry["n_over_the_top"] == 30
        for mode in ("corrected", "lifted"):
            assert set(entry[mode]) == {"bounded", "over_the_top", "all"}
            assert set(entry[mode]["bounded"]["3s"]) == {"pooled", "theta", "theta_dot"}
            assert entry[mode]["bounded"]["1s"]["pooled"] <= entry[mode]["bounded"]["3s"]["pooled"] + 1e-12
    # For DMDc (Φ = x) correction changes nothing.
    e = res["inputs"]["u=0"]
    assert e["corrected"]["all"]["3s"] == e["lifted"]["all"]["3s"]
    assert 1e-6 < res["one_step"]["theta_dot"] < 0.05


SIGINT_CHILD = """
import sys
from koopfast import generate_dataset
from koopfast.models import ModelConfig, build_model
from koopfast.train import TrainConfig, train
split = generate_dataset(n_trajectories=200, n_steps=60, seed=4).split(seed=0)
cfg = TrainConfig(horizon=5, batch_size=32, batches_per_epoch=3, max_epochs=100000, time_budget_s=None, progress=False,
                  seed=5, threads=1, checkpoint=sys.argv[1])
result = train(build_model(ModelConfig(hidden=[16], n_observables=4)), split.train, split.validation, cfg,
               on_epoch=lambda m, r: print("epoch", len(r.history), flush=True))
print("stopped:", result.stop_reason, flush=True)
"""


def test_a_real_sigint_keeps_the_best_model_and_a_resumable_state(small_data, tmp_path):
    import signal
    import subprocess
    import sys

    from koopfast.train import CheckpointError  # noqa: F401  (a bad state would raise it below)

    ckpt = tmp_path / "best.npz"
    proc = subprocess.Popen([sys.executable, "-c", SIGINT_CHILD, str(ckpt)], stdout=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:
            if line.strip() == "epoch 3":
                proc.send_signal(signal.SIGINT)
                break
        out = proc.stdout.read()
        assert proc.wait(timeout=60) == 0
    finally:
        proc.kill()
        proc.stdout.close()
    assert "stopped: interrupted (Ctrl-C)" in out
    saved = load(ckpt)
    assert saved.kind == "rldk" and saved.info["checkpoint"]["epoch"] >= 0
    state = torch.load(str(ckpt) + ".state", weights_only=True)
    assert state["epoch"] >= 2
