"""Training side (torch): the least-squares layer, models, the training loop, model files."""

import copy
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")  # the training tests need the `train` extra

import koopfast
from koopfast import FileFormatError, generate_dataset
from koopfast.baselines import fit_dmdc
from koopfast.errors import SpectralRadiusWarning, TrainingDivergedError
from koopfast.evaluate import evaluate, fresh_trajectories
from koopfast.koopman_model import load
from koopfast.learn import (
    ModelConfig,
    TrainConfig,
    build_model,
    from_koopman_model,
    lstsq,
    refit,
    stable_radius,
    stack_members,
    to_koopman_model,
    train,
    train_ensemble,
)
from koopfast.learn.budget import MIN_SHARE_S, Budget
from koopfast.learn.lstsq import fit_koopman, fit_stable_rows
from koopfast.learn.networks import KoopmanNet
from koopfast.learn.refit import _warn_if_missed, linear_growth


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


@pytest.mark.parametrize(
    "config",
    [
        ModelConfig(),
        ModelConfig(members=2, x_eq=[0.3, -0.2]),
        ModelConfig(hidden=[8], fourier_features=7),
        ModelConfig(hidden=[]),
    ],
    ids=["default", "two members", "fourier", "no hidden layer"],
)
def test_the_folded_corrected_rollout_is_the_lifted_one(config):
    """`RLDK.rollout` folds ψ's last layer into K's state rows; the lifted-state form
    (`KoopmanNet.rollout`: K z + B u, project, re-lift) is the reference, float64, with gradients."""
    net = build_model(config, seed=1)
    net.set_normalisation([0.1, 0.2], [1.5, 0.7])
    g = torch.Generator().manual_seed(0)
    K = (0.3 * torch.randn(net.n_lifted, net.n_lifted, dtype=torch.float64, generator=g)).requires_grad_()
    B = torch.randn(net.n_lifted, 1, dtype=torch.float64, generator=g)
    x0 = torch.randn(30, 2, dtype=torch.float64, generator=g)
    u = torch.randn(30, 12, 1, dtype=torch.float64, generator=g)
    folded, lifted = net.rollout(x0, u, True, K, B), KoopmanNet.rollout(net, x0, u, True, K, B)
    assert float((folded - lifted).detach().abs().max()) <= 1e-12 * float(lifted.detach().abs().max())
    leaves = [K, *net.parameters()]
    for a, e in zip(torch.autograd.grad(folded.sum(), leaves), torch.autograd.grad(lifted.sum(), leaves)):
        assert float((a - e).abs().max()) <= 1e-10 * max(float(e.abs().max()), 1.0)


def test_a_replaced_psi_rolls_out_in_the_lifted_form():
    """The fold needs ψ to be `mlp`s; a ψ of another shape gets the lifted-state rollout."""

    class Squares(torch.nn.Module):
        def forward(self, x):
            return torch.cat([x**2, x[:, :1] * x[:, 1:]], dim=1)

    net = build_model(ModelConfig(hidden=[8], n_observables=3), seed=0)
    net.psi = Squares()
    K, B = 0.3 * torch.randn(5, 5, dtype=torch.float64), torch.randn(5, 1, dtype=torch.float64)
    x0, u = torch.randn(4, 2, dtype=torch.float64), torch.randn(4, 6, 1, dtype=torch.float64)
    assert torch.equal(net.rollout(x0, u, True, K, B), KoopmanNet.rollout(net, x0, u, True, K, B))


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
    cfg = TrainConfig(
        horizon=20, batch_size=128, batches_per_epoch=10, max_epochs=12, time_budget_s=None, progress=False, seed=3
    )
    result = train(net, small_data.train, small_data.validation, cfg)
    return net, result, cfg


def test_training_beats_dmdc_on_held_out_data(small_data, trained):
    net, result, _ = trained
    assert result.stop_reason == "max_epochs = 12 reached" and len(result.history) == 12
    assert 0 <= result.best_epoch < 12 and np.isfinite(result.condition_number)
    model = to_koopman_model(net, small_data.train.dt)
    dmdc = fit_dmdc(small_data.train)
    test = fresh_trajectories(koopfast.Pendulum(), n_starts=40, n_steps=200, seed=9)
    ours, base = (
        evaluate(model, koopfast.Pendulum(), test, horizons_s=(2.0,)),
        evaluate(dmdc, koopfast.Pendulum(), test, horizons_s=(2.0,)),
    )
    for label in ("u=0", "u~U(-1,1)"):
        a, b = ours.rmse(label, horizon_s=2.0), base.rmse(label, horizon_s=2.0)
        assert a < 0.5 * b, (label, a, b)
    assert ours.one_step.states["theta_dot"] < base.one_step.states["theta_dot"]


def test_training_is_reproducible(small_data):
    def run(budget):
        net = build_model(ModelConfig(hidden=[16], n_observables=4))
        cfg = TrainConfig(
            horizon=5,
            batch_size=32,
            batches_per_epoch=3,
            max_epochs=2,
            time_budget_s=budget,
            progress=False,
            seed=11,
            threads=1,
        )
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
        fit = fit_koopman(
            z[:, :-1].reshape(-1, z.shape[-1]), u.reshape(-1, 1), z[:, 1:].reshape(-1, z.shape[-1]), ridge=0.0
        )
    np.testing.assert_allclose(net.K.numpy(), fit.K.numpy(), atol=1e-8)


def _excess(theta, theta_ls, gram):
    d = theta - theta_ls
    return float(np.trace(d.T @ gram @ d))


def test_stable_rows_clip_a_diagonal_system_to_the_circle():
    # gram = I: the excess loss is the Frobenius distance, whose nearest ρ ≤ 1 matrix to
    # diag(1.1, 0.5, −0.2) is diag(1, 0.5, −0.2) (off-diagonal moves cost at least twice as much).
    K, B = np.diag([1.1, 0.5, -0.2]), np.array([[1.0], [0.3], [0.0]])
    theta = fit_stable_rows(
        torch.eye(4, dtype=torch.float64), torch.tensor(np.hstack([K, B]).T), n_fixed=0, radius=1.0
    ).numpy()
    np.testing.assert_allclose(theta.T[:, :3], np.diag([1.0, 0.5, -0.2]), atol=1e-4)
    np.testing.assert_allclose(theta.T[:, 3:], B, atol=1e-6)
    assert np.abs(np.linalg.eigvals(theta.T[:, :3])).max() <= 1.0


def _unstable_problem(seed: int, p=4, m=1):
    rng = np.random.default_rng(seed)
    W = rng.normal(size=(300, p + m))
    theta_ls = rng.normal(size=(p + m, p)) * 0.5
    theta_ls[:p] += np.eye(p)
    return W.T @ W / 300, theta_ls


@pytest.mark.parametrize("seed", range(10))
def test_stable_rows_always_meet_the_bound(seed):
    # Random fits with ρ(K) of 1.3–2.6; on most, eigenvalues meet on the bound and the Lyapunov route finishes.
    p, n_fixed, radius = 4, 2, 0.95
    gram, theta_ls = _unstable_problem(seed)
    assert np.abs(np.linalg.eigvals(theta_ls.T[:, :p])).max() > 1.2
    theta = fit_stable_rows(torch.tensor(gram), torch.tensor(gram @ theta_ls), n_fixed=n_fixed, radius=radius).numpy()
    unconstrained = torch.linalg.solve(torch.tensor(gram), torch.tensor(gram @ theta_ls)).numpy()
    np.testing.assert_array_equal(theta[:, :n_fixed], unconstrained[:, :n_fixed])
    assert np.abs(np.linalg.eigvals(theta.T[:, :p])).max() <= radius


def test_stable_rows_stop_at_their_time_limit_and_still_meet_the_bound(monkeypatch):
    # Seed 0 needs the Lyapunov route; with no time left only the first eigenvalue-penalty run
    # happens, which ends outside the bound, and the Riccati projection brings it in.
    gram, theta_ls = _unstable_problem(0)
    args = (torch.tensor(gram), torch.tensor(gram @ theta_ls))
    rho = lambda t: np.abs(np.linalg.eigvals(t.numpy().T[:, :4])).max()  # noqa: E731
    full = fit_stable_rows(*args, n_fixed=2, radius=0.95)
    cut = fit_stable_rows(*args, n_fixed=2, radius=0.95, time_limit_s=0.0)
    assert rho(full) <= 0.95 and rho(cut) <= 0.95
    np.testing.assert_array_equal(cut[:, :2].numpy(), full[:, :2].numpy())
    # The limit is read on training's clock: where it runs 1000 s a reading, 10 s end after the first run too.
    assert not torch.equal(full, cut)
    monkeypatch.setattr("koopfast.learn.clock.now", SimulatedClock(1000.0))
    assert torch.equal(fit_stable_rows(*args, n_fixed=2, radius=0.95, time_limit_s=10.0), cut)
    monkeypatch.setattr(lstsq, "_into_the_bound", lambda *_: None)
    assert 0.95 < rho(fit_stable_rows(*args, n_fixed=2, radius=0.95, time_limit_s=0.0)) < rho(torch.tensor(theta_ls))


@pytest.mark.parametrize("members", [1, 2, 3])
def test_the_riccati_projection_meets_the_bound_and_keeps_the_structure(members):
    # From the plain least-squares fit (ρ up to about 2), on random problems shaped as an RLDK
    # ensemble's: the fixed state rows, each member's observable rows reading only x, themselves and u.
    n, k, m, misses = 2, 5, 1, 0
    p = n + members * k
    for seed in range(25):
        rng = np.random.default_rng(seed)
        theta = rng.normal(size=(p + m, p)) * rng.uniform(0.05, 0.5)
        theta[:p] += np.eye(p) * rng.uniform(0.8, 1.1)
        groups = []
        for i in range(members):
            rows, inputs = n + i * k + np.arange(k), np.r_[0:n, n + i * k + np.arange(k), p : p + m]
            theta[np.setdiff1d(np.arange(p + m), inputs)[:, None], rows] = 0.0
            groups.append((torch.tensor(rows), torch.tensor(inputs)))
        radius = float(rng.uniform(0.9, 1.0))
        rho = lambda t: np.abs(np.linalg.eigvals(t[:p].T)).max()  # noqa: E731
        if rho(theta) <= radius:
            continue
        misses += 1
        out = lstsq._into_the_bound(torch.tensor(theta), n, radius, groups).numpy()
        assert rho(out) <= radius
        np.testing.assert_array_equal(out[:, :n], theta[:, :n])  # state rows: a corrected rollout's map
        np.testing.assert_array_equal(out[p:], theta[p:])  # B untouched
        np.testing.assert_array_equal(out == 0, theta == 0)  # no member reads another's observables
    assert misses >= 20


def test_a_mode_the_free_rows_cannot_move_is_left_and_said():
    # The state rows read no observable (K_xψ = 0): K is block triangular and K_xx's 1.05 stays.
    K = np.array([[1.05, 0.0, 0.0, 0.0], [0.0, 0.5, 0.0, 0.0], [0.3, 0.2, 1.2, 0.1], [0.1, 0.0, 0.4, 0.9]])
    theta = torch.tensor(np.vstack([K.T, np.ones((1, 4))]))
    assert lstsq._into_the_bound(theta, 2, 0.999, [(torch.arange(2, 4), torch.arange(5))]) is None
    out = fit_stable_rows(torch.eye(5, dtype=torch.float64), theta, n_fixed=2, radius=0.999)
    assert np.abs(np.linalg.eigvals(out[:4].T.numpy())).max() == pytest.approx(1.05)
    with pytest.warns(SpectralRadiusWarning, match="hold a mode outside the bound that no choice of the observable"):
        _warn_if_missed(1.05, 0.999)


def test_stable_rows_match_a_constrained_scipy_solve():
    from scipy.optimize import minimize

    p, m, n_fixed, radius = 4, 1, 2, 0.95
    gram, theta_ls = _unstable_problem(6)
    theta = fit_stable_rows(torch.tensor(gram), torch.tensor(gram @ theta_ls), n_fixed=n_fixed, radius=radius).numpy()

    def full(v):
        t = theta_ls.copy()
        t[:, n_fixed:] = v.reshape(p + m, p - n_fixed)
        return t

    best = np.inf
    for start in (theta_ls[:, n_fixed:], theta[:, n_fixed:], np.zeros((p + m, p - n_fixed))):
        res = minimize(
            lambda v: _excess(full(v), theta_ls, gram),
            start.ravel(),
            method="SLSQP",
            constraints=[{"type": "ineq", "fun": lambda v: radius - np.abs(np.linalg.eigvals(full(v).T[:, :p])).max()}],
            options={"maxiter": 500, "ftol": 1e-12},
        )
        if np.abs(np.linalg.eigvals(full(res.x).T[:, :p])).max() <= radius + 1e-9:
            best = min(best, res.fun)
    assert np.isfinite(best)
    # Ours is within 1% (plus the 1e-5 aim inside the bound) of the best feasible scipy optimum.
    assert _excess(theta, theta_ls, gram) <= 1.01 * best + 1e-6


def test_stable_rows_leave_an_already_stable_fit_alone():
    gram, rhs = (
        torch.eye(3, dtype=torch.float64),
        torch.tensor([[0.5, 0.1], [0.0, 0.9], [1.0, 0.0]], dtype=torch.float64),
    )
    assert torch.equal(fit_stable_rows(gram, rhs, n_fixed=0, radius=1.0), torch.linalg.solve(gram, rhs))
    with pytest.raises(ValueError, match="n_fixed"):
        fit_stable_rows(gram, rhs, n_fixed=2, radius=1.0)
    with pytest.raises(ValueError, match="radius"):
        fit_stable_rows(gram, rhs, n_fixed=0, radius=0.0)


def test_stable_refit_keeps_corrected_rollouts_and_bounds_lifted_ones(small_data, trained):
    net = copy.deepcopy(trained[0])
    refit(net, small_data.train)
    K0, B0 = net.K.clone(), net.B.clone()
    rho = float(torch.linalg.eigvals(K0).abs().max())
    radius = min(0.999, 0.99 * rho)
    refit(net, small_data.train, radius=radius)
    assert float(torch.linalg.eigvals(net.K).abs().max()) <= radius
    assert torch.equal(net.K[:2], K0[:2]) and torch.equal(net.B[:2], B0[:2])
    test = fresh_trajectories(koopfast.Pendulum(), n_starts=20, n_steps=1000, seed=3)
    x0, u = test["x0"], test["u"]["u=0"]
    before = to_koopman_model(trained[0], small_data.train.dt)
    before.K, before.B = K0.numpy(), B0.numpy()
    after = to_koopman_model(net, small_data.train.dt)
    np.testing.assert_array_equal(after.rollout(x0, u), before.rollout(x0, u))
    lifted = after.rollout(x0, u, correct=False)
    assert np.all(np.isfinite(lifted)) and np.abs(lifted).max() < 10 * np.abs(x0).max()


def normal_equations(z, u, z_next):
    w = np.hstack([z, u])
    return torch.tensor(w.T @ w / len(w)), torch.tensor(w.T @ z_next / len(w))


@pytest.mark.parametrize("saddle", [1.05, 0.9])
def test_linear_growth_is_the_largest_real_eigenvalue_of_the_linear_fit(saddle):
    # A real mode `saddle` beside an oscillating pair of modulus 1.01, in random coordinates; one
    # lifted entry beyond the state (ignored by the linear fit), a little noise.
    rng = np.random.default_rng(5)
    c, s_ = 1.01 * np.cos(0.3), 1.01 * np.sin(0.3)
    T = rng.normal(size=(3, 3))
    A = T @ np.array([[c, -s_, 0], [s_, c, 0], [0, 0, saddle]]) @ np.linalg.inv(T)
    B = rng.normal(size=(3, 1))
    x, u = rng.normal(size=(400, 3)), rng.normal(size=(400, 1))
    x_next = x @ A.T + u @ B.T + 1e-3 * rng.normal(size=(400, 3))
    lift = lambda v: np.hstack([v, np.tanh(v[:, :1])])  # noqa: E731
    gram, rhs = normal_equations(lift(x), u, lift(x_next))
    # Reference: numpy's least squares on [x u] -> x+, its real eigenvalues.
    A_ls = np.linalg.lstsq(np.hstack([x, u]), x_next, rcond=None)[0].T[:, :3]
    eig = np.linalg.eigvals(A_ls)
    expected = eig.real[eig.imag == 0].max()
    assert abs(expected - saddle) < 1e-2
    assert linear_growth(gram, rhs, n_states=3, n_lifted=4) == pytest.approx(expected, abs=1e-10)
    assert stable_radius("auto", expected) == (expected if saddle > 1 else 0.999)


def test_the_auto_bound_is_0999_on_the_pendulum(small_data, trained):
    # The undamped pendulum's linear fit has an oscillating pair just outside the circle, no real
    # growing mode: "auto" refits as 0.999 does.
    auto, bounded = copy.deepcopy(trained[0]), copy.deepcopy(trained[0])
    refit(auto, small_data.train, radius="auto")
    refit(bounded, small_data.train, radius=0.999)
    assert torch.equal(auto.K, bounded.K) and torch.equal(auto.B, bounded.B)


@pytest.fixture(scope="module")
def cartpole_net():
    """A small RLDK briefly trained on the cart-pole near upright (a saddle: 1.037 per step), not refitted.
    In float64: float32 training took other weights under each of torch's CPU kernels, and the
    bounded refit's pure lifted error moved by 15 % with them (0.52–0.61; 0.60 ± 0.01 in float64)."""
    data = generate_dataset(koopfast.CartPole(), n_trajectories=400, seed=0).split(seed=0)
    net = build_model(ModelConfig(n_states=4, n_inputs=1, hidden=[16], n_observables=4))
    cfg = TrainConfig(
        horizon=10,
        batch_size=128,
        batches_per_epoch=5,
        max_epochs=3,
        time_budget_s=None,
        progress=False,
        dtype="float64",
    )
    train(net, data.train, data.validation, cfg, final_refit=False)
    return net, data


def test_the_auto_bound_keeps_an_unstable_plants_growth(cartpole_net):
    net, data = cartpole_net
    bounded, auto = copy.deepcopy(net), copy.deepcopy(net)
    refit(bounded, data.train, radius=0.999)
    refit(auto, data.train, radius="auto")
    rho = lambda n: float(torch.linalg.eigvals(n.K).abs().max())  # noqa: E731
    # DMDc of these data grows by 1.037 per step; the auto bound sits at the linear fit's growth.
    assert rho(bounded) <= 0.999 < 1.02 < rho(auto) < 1.05
    # The corrected map is the same; the pure lifted rollout of the auto bound predicts the fall better.
    x, u = data.validation.spread_windows(len(data.validation))
    err = {}
    for name, n in (("bounded", bounded), ("auto", auto)):
        model = to_koopman_model(n, data.train.dt)
        err[name] = np.sqrt(np.mean(((model.rollout(x[:, 0], u, correct=False) - x) / model.norm_std) ** 2))
    np.testing.assert_array_equal(bounded.K[:4].numpy(), auto.K[:4].numpy())
    assert err["auto"] < 0.9 * err["bounded"], err


def test_ensemble_averages_its_members_one_step_maps(small_data, tmp_path):
    mcfg = ModelConfig(hidden=[16, 16], n_observables=4)
    cfg = TrainConfig(
        horizon=5,
        batch_size=64,
        batches_per_epoch=3,
        max_epochs=2,
        time_budget_s=None,
        progress=False,
        seed=7,
        threads=1,
    )
    merged, result = train_ensemble(mcfg, small_data.train, small_data.validation, cfg, members=2)
    assert merged.config.members == 2 and merged.n_lifted == 2 + 8
    assert [h["member"] for h in result.history] == [0, 0, 1, 1, "merged"]
    assert result.best_validation_rmse == result.history[-1]["validation_rmse"] and np.isfinite(
        result.best_validation_rmse
    )
    assert result.spectral_radius <= 0.999  # cfg.spectral_radius = 'auto' on a conservative plant
    # Each member's observable rows read only x, its own observables and u.
    assert torch.all(merged.K[2:6, 6:] == 0) and torch.all(merged.K[6:, 2:6] == 0)
    # The same members trained alone (same seeds), each refitted on all training pairs.
    members = []
    for i in range(2):
        net = build_model(mcfg, seed=cfg.seed + i)
        train(net, small_data.train, small_data.validation, TrainConfig(**{**cfg.to_dict(), "seed": cfg.seed + i}))
        members.append(net)
    x = torch.tensor(small_data.test.x[:, 0])
    u = torch.tensor(small_data.test.u[:, :1])
    mean_map = sum(net.rollout(x, u)[:, 1] for net in members) / 2
    torch.testing.assert_close(merged.rollout(x, u)[:, 1], mean_map, rtol=0, atol=1e-12)
    # The file holds one block-diagonal MLP; the Rust rollout and a dense torch copy agree with it.
    path = to_koopman_model(merged, small_data.train.dt).save(tmp_path / "ensemble.npz")
    model = load(path)
    assert [w.shape for w, _ in model.encoder] == [(32, 2), (32, 32), (8, 32)]
    long_u = small_data.test.u[:5]
    torch_pred = merged.rollout(torch.tensor(small_data.test.x[:5, 0]), torch.tensor(long_u)).detach().numpy()
    np.testing.assert_allclose(model.rollout(small_data.test.x[:5, 0], long_u), torch_pred, rtol=0, atol=1e-10)
    # Any reader can evaluate the file's dense block-diagonal layers (numpy here); the Rust engine
    # and the torch form evaluate the members one by one.
    assert model.members == 2
    np.testing.assert_allclose(model.lift(x.numpy()), merged.lift(x).detach().numpy(), rtol=0, atol=1e-13)
    again = from_koopman_model(model)
    assert again.config.members == 2
    assert torch.equal(again.lift(x), merged.lift(x))


def test_member_blocks_are_checked_when_a_file_is_read(tmp_path):
    from koopfast.koopman_model import split_blocks

    nets = [build_model(ModelConfig(hidden=[8], n_observables=3), seed=s) for s in (1, 2, 3)]
    model = to_koopman_model(stack_members(nets), dt=0.01)
    parts = split_blocks(model.encoder, 3)
    assert [[w.shape for w, _ in p] for p in parts] == [[(8, 2), (3, 8)]] * 3
    for part, net in zip(parts, nets):
        np.testing.assert_array_equal(part[1][0], net.psi[2].weight.detach().numpy())
    w, b = model.encoder[1]
    w[0, -1] = 0.5  # a weight between member 0 and member 2
    with pytest.raises(ValueError, match="between"):
        split_blocks(model.encoder, 3)
    with pytest.raises(FileFormatError, match="between"):
        load(model.save(tmp_path / "bad.npz"))
    with pytest.raises(ValueError, match="does not split"):
        split_blocks(model.encoder, 5)


def test_members_are_trained_by_train_ensemble_only(small_data):
    with pytest.raises(ValueError, match="members"):
        train(
            build_model(ModelConfig(hidden=[8], n_observables=2, members=2)),
            small_data.train,
            small_data.validation,
            TrainConfig(progress=False),
        )
    with pytest.raises(ValueError, match="model_config"):
        train_ensemble(
            ModelConfig(kind="autoencoder"), small_data.train, small_data.validation, TrainConfig(progress=False)
        )
    with pytest.raises(ValueError, match="members"):
        build_model(ModelConfig(kind="autoencoder", members=2))
    with pytest.raises(ValueError, match="members: expected >= 1"):
        train_ensemble(ModelConfig(), small_data.train, small_data.validation, TrainConfig(progress=False), members=0)
    with pytest.raises(ValueError, match="members: expected >= 1"):
        build_model(ModelConfig(members=0))
    with pytest.raises(ValueError, match="share their architecture"):
        stack_members(
            [
                build_model(ModelConfig(hidden=[8], n_observables=2)),
                build_model(ModelConfig(hidden=[4], n_observables=2)),
            ]
        )
    gram, rhs = torch.eye(4, dtype=torch.float64), torch.eye(4, 3, dtype=torch.float64) * 2
    with pytest.raises(ValueError, match="groups"):
        fit_stable_rows(gram, rhs, n_fixed=1, radius=1.0, groups=[(torch.tensor([1]), torch.arange(4))])


def test_interrupt_keeps_the_best_model_and_checkpoint(small_data, tmp_path):
    net = build_model(ModelConfig(hidden=[16], n_observables=4))
    calls = []

    def interrupt(model, result):
        calls.append(result.best_validation_rmse)
        if len(calls) == 3:
            raise KeyboardInterrupt

    ckpt = tmp_path / "best.npz"
    cfg = TrainConfig(
        horizon=5,
        batch_size=32,
        batches_per_epoch=3,
        max_epochs=50,
        time_budget_s=None,
        progress=False,
        checkpoint=str(ckpt),
    )
    result = train(net, small_data.train, small_data.validation, cfg, on_epoch=interrupt)
    assert result.stop_reason.startswith("interrupted") and len(result.history) == 3
    saved = load(ckpt)
    assert saved.info["checkpoint"]["epoch"] == result.best_epoch
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best.npz", "best.npz.state"]


def _resume_config(ckpt, **overrides):
    return TrainConfig(
        **{
            "horizon": 5,
            "batch_size": 32,
            "batches_per_epoch": 3,
            "max_epochs": 5,
            "time_budget_s": None,
            "progress": False,
            "seed": 5,
            "threads": 1,
            "checkpoint": str(ckpt),
            **overrides,
        }
    )


AE_LUSCH = {"objective": "lusch", "operator": "trained", "horizon_start": 2, "warmup_epochs": 1, "infinity_weight": 0.1}


@pytest.mark.parametrize(
    "mcfg, settings",
    [
        (ModelConfig(hidden=[16], n_observables=4), {}),
        (ModelConfig(kind="autoencoder", hidden=[16], n_observables=4), AE_LUSCH),
    ],
    ids=["rldk", "autoencoder-lusch-trained-operator"],
)
def test_resuming_after_an_interrupt_gives_the_uninterrupted_result(small_data, tmp_path, mcfg, settings):
    def config(ckpt):
        return _resume_config(ckpt, **settings)

    whole = build_model(mcfg)
    full = train(whole, small_data.train, small_data.validation, config(tmp_path / "a.npz"))

    def interrupt(model, result):
        if len(result.history) == 2:
            raise KeyboardInterrupt

    part = build_model(mcfg)
    stopped = train(part, small_data.train, small_data.validation, config(tmp_path / "b.npz"), on_epoch=interrupt)
    assert stopped.stop_reason.startswith("interrupted") and len(stopped.history) == 2
    resumed_net = build_model(mcfg, seed=123)  # different initial weights: all must come from the state file
    resumed = train(
        resumed_net,
        small_data.train,
        small_data.validation,
        config(tmp_path / "b.npz"),
        resume=str(tmp_path / "b.npz.state"),
    )
    a, b = whole.state_dict(), resumed_net.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [h["loss"] for h in resumed.history] == [h["loss"] for h in full.history]
    assert resumed.best_epoch == full.best_epoch and resumed.stop_reason == full.stop_reason


def test_bad_or_incompatible_training_states_are_refused(small_data, tmp_path):
    from koopfast.errors import CheckpointError

    mcfg = ModelConfig(hidden=[16], n_observables=4)
    cfg = _resume_config(tmp_path / "c.npz", max_epochs=1)
    train(build_model(mcfg), small_data.train, small_data.validation, cfg)
    state = tmp_path / "c.npz.state"
    raw = state.read_bytes()
    cases = {
        "missing": (tmp_path / "none.state", cfg, mcfg, "not found"),
        "truncated": (raw[: len(raw) // 2], cfg, mcfg, "unreadable or corrupt"),
        "garbage": (b"not a checkpoint at all", cfg, mcfg, "unreadable or corrupt"),
        "model file": (
            (tmp_path / "c.npz").read_bytes(),
            cfg,
            mcfg,
            "unreadable or corrupt|not a koopfast training-state",
        ),
        "other settings": (raw, _resume_config(tmp_path / "c.npz", max_epochs=1, horizon=7), mcfg, "horizon"),
        "other model": (raw, cfg, ModelConfig(hidden=[8], n_observables=4), "saved for model"),
    }
    for name, (content, c, m, match) in cases.items():
        path = content if isinstance(content, type(tmp_path)) else tmp_path / f"{name}.state"
        if not isinstance(content, type(tmp_path)):
            path.write_bytes(content)
        with pytest.raises(CheckpointError, match=match):
            train(build_model(m), small_data.train, small_data.validation, c, resume=str(path))


# A value other than the default for every field a resumed run must keep. A field added to
# TrainConfig fails the test below until it is classified here or in checkpoint.RUNTIME_FIELDS.
OTHER_SETTINGS = {
    "horizon": 7,
    "batch_size": 16,
    "batches_per_epoch": 2,
    "max_epochs": 9,
    "lr": 1e-3,
    "lr_final_fraction": 0.5,
    "weight_decay": 1e-4,
    "ridge": 1e-6,
    "horizon_decay": 0.9,
    "linearity_weight": 0.5,
    "lifted_weight": 0.5,
    "reconstruction_weight": 0.5,
    "stability_weight": 0.5,
    "spectral_radius": None,
    "rollout_fit_iterations": 3,
    "rollout_fit_windows": 7,
    "validation_trajectories": 10,
    "validation_horizon": 3,
    "refit_trajectories": 10,
    "patience": 3,
    "seed": 6,
    "keep": "best",
    "dtype": "float64",
    "lstsq_windows": 3,
    "objective": "lusch",
    "operator": "trained",
    "prediction_weight": 0.5,
    "infinity_weight": 0.5,
    "corrected_weight": 0.5,
    "warmup_epochs": 2,
    "horizon_start": 2,
}


def test_every_optimisation_setting_must_match_on_resume(small_data, tmp_path):
    """Each field outside the runtime-only set is checked on resume; runtime-only ones may change."""
    from dataclasses import fields

    from koopfast.errors import CheckpointError
    from koopfast.learn.checkpoint import RUNTIME_FIELDS, read_state

    names = {f.name for f in fields(TrainConfig)}
    unclassified = names - RUNTIME_FIELDS - set(OTHER_SETTINGS)
    assert not unclassified, f"classify {sorted(unclassified)}: runtime-only, or must match on resume"
    mcfg = ModelConfig(hidden=[8], n_observables=2)
    cfg = _resume_config(tmp_path / "r.npz", max_epochs=1)
    train(build_model(mcfg), small_data.train, small_data.validation, cfg)
    state, saved = str(tmp_path / "r.npz.state"), cfg.to_dict()
    for name, value in OTHER_SETTINGS.items():
        assert value != saved[name], name
        with pytest.raises(CheckpointError, match=f"{name} \\("):
            read_state(state, mcfg.to_dict(), {**saved, name: value}, "cpu")
    runtime = {"time_budget_s": 30.0, "device": "cpu", "threads": 2, "progress": True, "checkpoint": None}
    assert set(runtime) == RUNTIME_FIELDS
    read_state(state, mcfg.to_dict(), {**saved, **runtime}, "cpu")


def _train_with_broken_fits(small_data, monkeypatch, net, break_k, broken):
    """Trains `net` with the per-batch fits numbered n with `broken(n)` (the 9th: epoch 1) having
    their K changed by `break_k`; returns the result."""
    import koopfast.learn.trainer as train_module

    calls = {"n": 0}
    real_fit = train_module.fit_koopman

    def fit_that_breaks(*args, **kwargs):
        calls["n"] += 1
        fit = real_fit(*args, **kwargs)
        return fit._replace(K=break_k(fit.K)) if broken(calls["n"]) else fit

    monkeypatch.setattr(train_module, "fit_koopman", fit_that_breaks)
    cfg = TrainConfig(
        horizon=5,
        batch_size=32,
        batches_per_epoch=5,
        max_epochs=10,
        time_budget_s=None,
        progress=False,
        stability_weight=0.0,
    )
    return train(net, small_data.train, small_data.validation, cfg)


def _nan(k):
    return k * float("nan")


def _nan_gradient(k):
    # sqrt(0) adds nothing to K but has an infinite derivative: the gradient is NaN.
    return k + torch.sqrt(k.sum() * 0.0)


@pytest.mark.parametrize(
    "break_k, match",
    [
        (_nan, "the loss of batch \\d became non-finite"),
        (_nan_gradient, "the gradient of batch \\d .* in psi.0.weight"),
    ],
    ids=["loss", "gradient"],
)
def test_a_non_finite_batch_is_recovered_from(small_data, monkeypatch, break_k, match):
    # One broken batch (its fit's K): back to the best weights with a larger ridge, warned; the
    # weights were fine, so the step stays.
    with pytest.warns(koopfast.TrainingWarning, match=match + ".* at epoch 1; recovered from the best weights"):
        net = build_model(ModelConfig(hidden=[16], n_observables=4))
        result = _train_with_broken_fits(small_data, monkeypatch, net, break_k, lambda n: n == 9)
    assert [r["epoch"] for r in result.recoveries] == [1]
    assert result.recoveries[0]["ridge"] == 1e-6 and result.recoveries[0]["lr_scale"] == 1.0
    assert len(result.history) == 10 and all(np.isfinite(h["loss"]) for h in result.history)
    assert all(torch.all(torch.isfinite(p)) for p in net.parameters())


@pytest.mark.parametrize("break_k", [_nan, _nan_gradient], ids=["loss", "gradient"])
def test_a_training_that_stays_non_finite_stops_with_a_clear_error(small_data, monkeypatch, break_k):
    net = build_model(ModelConfig(hidden=[16], n_observables=4))
    with pytest.warns(koopfast.TrainingWarning) as caught:
        with pytest.raises(
            TrainingDivergedError,
            match="went non-finite 4 times .*; the model holds the best weights \\(epoch 0\\)",
        ):
            _train_with_broken_fits(small_data, monkeypatch, net, break_k, lambda n: n >= 9)
    assert len(caught) == 3
    assert all(torch.all(torch.isfinite(p)) for p in net.parameters())


def test_lstsq_propagates_non_finite_data():
    z = torch.ones(10, 2, dtype=torch.float64)
    z[3, 1] = float("nan")
    fit = fit_koopman(z, torch.ones(10, 1, dtype=torch.float64), z)
    assert torch.all(torch.isnan(fit.K)) and torch.all(torch.isnan(fit.B))


def test_bad_training_arguments(small_data):
    net = build_model(ModelConfig(hidden=[8], n_observables=2))
    with pytest.raises(ValueError, match=r"horizon: expected None \(from the data\) or an integer >= 1, got 0"):
        train(net, small_data.train, small_data.validation, TrainConfig(horizon=0, progress=False))
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA"):
            train(net, small_data.train, small_data.validation, TrainConfig(device="cuda", progress=False))
    with pytest.raises(ValueError, match="keep: expected 'best' or 'last'"):
        train(net, small_data.train, small_data.validation, TrainConfig(keep="worst", progress=False))
    with pytest.raises(ValueError, match="dtype: expected 'float64' or 'float32'"):
        train(net, small_data.train, small_data.validation, TrainConfig(dtype="float16", progress=False))


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"lr": 0.0}, r"lr: expected a finite number > 0, got 0.0"),
        ({"lr": float("nan")}, r"lr: expected a finite number > 0"),
        ({"batch_size": 0}, r"batch_size: expected an integer >= 1, got 0"),
        ({"batch_size": 64.5}, r"batch_size: expected an integer >= 1, got 64.5"),
        ({"patience": -1}, r"patience: expected an integer >= 1, got -1"),
        ({"max_epochs": True}, r"max_epochs: expected an integer >= 1, got True"),
        ({"ridge": -1e-9}, r"ridge: expected a finite number >= 0"),
        ({"stability_weight": float("inf")}, r"stability_weight: expected a finite number >= 0"),
        ({"lr_final_fraction": 1.5}, r"lr_final_fraction: expected a number in \(0, 1\]"),
        ({"horizon_decay": 0.0}, r"horizon_decay: expected a finite number > 0"),
    ],
)
def test_every_numeric_setting_is_checked_before_training(small_data, settings, message):
    net = build_model(ModelConfig(hidden=[8], n_observables=2))
    with pytest.raises(koopfast.InvalidInputError, match=message):
        train(net, small_data.train, small_data.validation, TrainConfig(progress=False, **settings))
    # A numpy integer is an integer.
    quick = TrainConfig(
        progress=False, batch_size=np.int64(64), batches_per_epoch=1, max_epochs=1, time_budget_s=None, threads=1
    )
    assert len(train(net, small_data.train, small_data.validation, quick).history) == 1


def test_bad_autoencoder_settings_name_themselves(small_data):
    net = build_model(ModelConfig(kind="autoencoder", hidden=[8], n_observables=2))
    for settings, name in (
        ({"objective": "mse"}, "objective"),
        ({"operator": "fixed"}, "operator"),
        ({"horizon_start": 50, "horizon": 10}, "horizon_start"),
        ({"warmup_epochs": -1}, "warmup_epochs"),
    ):
        with pytest.raises(ValueError, match=name):
            train(net, small_data.train, small_data.validation, TrainConfig(progress=False, **settings))


@pytest.mark.parametrize("operator", ["lstsq", "trained"])
def test_the_lusch_objective_trains_an_autoencoder(small_data, operator):
    from koopfast.learn.trainer import Trainer

    mcfg = ModelConfig(kind="autoencoder", hidden=[32, 32], n_observables=8)
    assert ModelConfig(kind="autoencoder").hidden == [128, 128] and ModelConfig().hidden == [64, 64]
    cfg = TrainConfig.autoencoder(
        horizon=10, horizon_start=2, warmup_epochs=1, batch_size=64, batches_per_epoch=20, max_epochs=8,
        time_budget_s=None, progress=False, threads=1, operator=operator, dtype="float64",
    )  # fmt: skip
    assert cfg.objective == "lusch" and TrainConfig.for_kind("autoencoder").objective == "lusch"
    net = build_model(mcfg, seed=1)
    trainer = Trainer(net, small_data.train, small_data.validation, cfg)
    # During the warm-up the loss is the reconstruction error alone (an independent computation),
    # over the current horizon's window (horizon_start = 2 steps, so 3 states).
    xw, uw, valid = trainer._windows()
    assert valid is None  # every trajectory is longer than the horizon
    assert xw.shape[1] == 11
    window = xw[:, :3]
    recon = net.project(net.lift(window.reshape(-1, 2))).reshape(window.shape)
    expected = (((recon - window) / net.norm_std) ** 2).mean()
    assert torch.allclose(trainer._loss(xw, uw), expected, rtol=1e-12)
    # The horizon grows from horizon_start to horizon over the first half of the batches.
    assert trainer._horizon() == 2
    result = trainer.fit()
    assert trainer._horizon() == 10 and result.stop_reason == "max_epochs = 8 reached"
    val = [h["validation_rmse"] for h in result.history]
    assert val[-1] < 0.7 * val[0], val
    if operator == "trained":
        # K, B are the trained parameters, not a least-squares refit.
        assert np.isnan(result.refit_s)
        assert torch.equal(net.K, trainer.operator[0].detach())
        kept = net.K.clone()
        refit(net, small_data.train)
        assert not torch.allclose(net.K, kept, atol=1e-6)
    else:
        assert np.isfinite(result.refit_s)


def _small_trainer(data, **settings):
    """A float64 Trainer of a small RLDK on `data`, batches of 16 windows of 5 steps."""
    from koopfast.learn.trainer import Trainer

    cfg = TrainConfig(
        horizon=5, batch_size=16, dtype="float64", time_budget_s=None, progress=False, threads=1, **settings
    )
    net = build_model(ModelConfig(hidden=[8], n_observables=2))
    return net, Trainer(net, data.train, data.validation, cfg)


def test_the_least_squares_fits_the_first_lstsq_windows_windows(small_data):
    net, trainer = _small_trainer(small_data, lstsq_windows=4, stability_weight=0.0)
    cfg = trainer.config
    xw, uw, valid = trainer._windows()
    z = net.lift(xw[:4].reshape(-1, 2)).reshape(4, 6, -1)
    flat = lambda a: a.reshape(-1, a.shape[-1])  # noqa: E731
    fit = fit_koopman(flat(z[:, :-1]), flat(uw[:4]), flat(z[:, 1:]), ridge=cfg.ridge)
    pred = net.rollout(xw[:, 0], uw, correct=True, K=fit.K, B=fit.B)[:, 1:]
    expected = (((pred - xw[:, 1:]) / net.norm_std) ** 2).mean()
    assert torch.allclose(trainer._loss(xw, uw, valid), expected, rtol=1e-12, atol=0)
    trainer.config.lstsq_windows = None  # a fit on all 16 windows gives another loss
    assert not torch.allclose(trainer._loss(xw, uw, valid), expected, rtol=1e-6, atol=0)


def test_the_validation_score_is_the_rmse_of_short_rollouts_from_every_fifth_state(small_data):
    from koopfast.learn.networks import to_koopman_model

    net, trainer = _small_trainer(small_data, validation_horizon=7, validation_trajectories=6)
    fit, score, _ = trainer._validate()
    model = to_koopman_model(net, small_data.train.dt)
    model.K, model.B = fit.K.numpy(), fit.B.numpy()
    x, u = small_data.validation.spread_windows(6)
    errors = []
    for k in range(0, u.shape[1] - 7 + 1, 5):  # 7-step rollouts from states 0, 5, …, 90
        pred = model.rollout(x[:, k], u[:, k : k + 7])
        errors.append(((pred[:, 1:] - x[:, k + 1 : k + 8]) / model.norm_std) ** 2)
    assert len(errors) == 19
    assert score == pytest.approx(float(np.sqrt(np.mean(errors))), rel=1e-12)
    trainer._engine_form = lambda: None  # the torch path, for models the engine has no form of
    assert trainer._validate()[1] == pytest.approx(score, rel=1e-10)


def test_float32_training_returns_a_float64_model(small_data):
    dtypes = []
    net = build_model(ModelConfig(hidden=[16], n_observables=4))
    cfg = TrainConfig(
        horizon=5, batch_size=32, batches_per_epoch=3, max_epochs=3, time_budget_s=None, progress=False, dtype="float32"
    )
    result = train(
        net, small_data.train, small_data.validation, cfg, on_epoch=lambda m, r: dtypes.append(m.psi[0].weight.dtype)
    )
    assert dtypes == [torch.float32] * 3 and np.isfinite(result.condition_number)
    assert all(t.dtype == torch.float64 for t in [*net.parameters(), *net.buffers()])
    K = net.K.clone()
    refit(net, small_data.train, ridge=cfg.ridge, radius=stable_radius(cfg.spectral_radius))
    assert torch.equal(K, net.K)  # the final refit already ran in float64 on these weights


class SimulatedClock:
    """A clock that advances `step` seconds each time it is read: training's time budget then sees
    a deterministic (and as slow as wanted) machine, whatever else this one is doing."""

    def __init__(self, step: float):
        self.now, self.step = 0.0, step

    def __call__(self) -> float:
        self.now += self.step
        return self.now


def test_a_budget_tells_each_stage_its_time(monkeypatch):
    now = [100.0]
    monkeypatch.setattr("koopfast.learn.clock.now", lambda: now[0])
    budget = Budget(30.0)
    now[0] += 6.0
    assert budget.limited and budget.elapsed() == 6.0 and budget.left() == 24.0 and budget.left(keep=3.0) == 21.0
    assert budget.share(3, keep=3.0) == 7.0 and budget.part(0.4) == 12.0
    assert budget.holds(24.0) and not budget.holds(24.5)
    now[0] += 40.0
    assert budget.left() == -16.0 and budget.share(2) == MIN_SHARE_S  # however late, a run gets its first batch
    budget.start -= 10.0  # a resumed run counts the time trained before
    assert budget.elapsed() == 56.0
    unlimited = Budget(None)
    assert not unlimited.limited and unlimited.elapsed() == 0.0 and unlimited.holds(1e9)
    assert unlimited.left() is None and unlimited.share(2) is None and unlimited.part(0.5) is None


def test_a_time_budget_anneals_the_learning_rate(small_data, monkeypatch):
    monkeypatch.setattr("koopfast.learn.clock.now", SimulatedClock(0.01))
    net = build_model(ModelConfig(hidden=[16], n_observables=4))
    cfg = TrainConfig(
        horizon=5,
        batch_size=32,
        batches_per_epoch=3,
        max_epochs=10**6,
        time_budget_s=1.0,
        progress=False,
        lr_final_fraction=0.01,
    )
    result = train(net, small_data.train, small_data.validation, cfg)
    lrs = [h["lr"] for h in result.history]
    assert result.stop_reason.startswith("time budget") and lrs == sorted(lrs, reverse=True) and len(lrs) >= 4
    assert lrs[-1] < 0.05 * cfg.lr  # the epoch budget alone would have left it at ~cfg.lr
    assert result.wall_time_s <= 1.05 * cfg.time_budget_s


def test_a_time_budget_cuts_the_first_epoch(small_data, monkeypatch):
    # Each batch reads the clock a fixed number of times, so on this clock a 1 s budget fits some
    # tens of batches of an epoch of 200, the epoch's validation and the refit.
    monkeypatch.setattr("koopfast.learn.clock.now", SimulatedClock(0.005))
    net = build_model(ModelConfig(hidden=[16], n_observables=4))
    cfg = TrainConfig(horizon=5, batch_size=32, batches_per_epoch=200, max_epochs=10, time_budget_s=1.0, progress=False)
    result = train(net, small_data.train, small_data.validation, cfg)
    assert result.stop_reason.startswith("time budget")
    assert len(result.history) == 1 and 10 <= result.history[0]["batches"] < 200
    assert result.wall_time_s <= 1.05 * cfg.time_budget_s
    assert np.isfinite(result.spectral_radius)  # the refit ran


def test_a_budget_too_small_for_the_ensemble_says_so(small_data, monkeypatch):
    from koopfast.errors import BudgetWarning

    monkeypatch.setattr("koopfast.learn.clock.now", SimulatedClock(0.5))
    cfg = TrainConfig(horizon=5, batch_size=32, batches_per_epoch=3, max_epochs=3, time_budget_s=2.0, progress=False)
    with pytest.warns(BudgetWarning, match="trained only 1 of 3 ensemble members"):
        model, result = train_ensemble(
            ModelConfig(hidden=[8], n_observables=2), small_data.train, small_data.validation, cfg, members=3
        )
    assert model.config.members == 1 and result.stop_reason.startswith("1 members merged")


def test_a_spectral_radius_bound_is_met_or_reported(small_data, monkeypatch):
    import importlib

    from koopfast.errors import SpectralRadiusWarning

    net = build_model(ModelConfig(hidden=[8], n_observables=2))
    cfg = TrainConfig(
        horizon=5,
        batch_size=32,
        batches_per_epoch=2,
        max_epochs=1,
        time_budget_s=None,
        progress=False,
        spectral_radius=0.1,
    )
    # The state rows stay at their least-squares values (ρ of their own block 0.9 or more), yet the
    # observable rows they read can move every mode: the bound is met.
    reached = train(copy.deepcopy(net), small_data.train, small_data.validation, cfg)
    assert reached.spectral_radius <= 0.1
    # Where no choice of the observable rows meets it, the refit says so and the result reports ρ.
    refit_module = importlib.import_module("koopfast.learn.refit")  # the package exports `refit`, the function
    monkeypatch.setattr(refit_module, "fit_stable_rows", lambda gram, rhs, **_: torch.linalg.solve(gram, rhs))
    with pytest.warns(SpectralRadiusWarning, match=r"rho\(K\) = .* > 0.1"):
        result = train(net, small_data.train, small_data.validation, cfg)
    assert result.spectral_radius > 0.1
    assert stable_radius("auto") == 0.999 and stable_radius(0.9) == 0.9 and stable_radius(None) is None
    assert stable_radius("auto", 0.9995) == 0.999 and stable_radius("auto", 1.03) == 1.03


@pytest.mark.parametrize("keep", ["last", "best"])
def test_interrupt_keeps_the_weights_keep_asks_for(small_data, keep):
    seen = []

    def interrupt(model, result):
        seen.append((copy.deepcopy(model.psi.state_dict()), result.history[-1]["validation_rmse"]))
        if len(seen) == 4:
            raise KeyboardInterrupt

    net = build_model(ModelConfig(hidden=[16], n_observables=4))
    cfg = TrainConfig(
        horizon=5,
        batch_size=32,
        batches_per_epoch=3,
        max_epochs=50,
        time_budget_s=None,
        progress=False,
        keep=keep,
        lr=3e-2,
    )
    result = train(net, small_data.train, small_data.validation, cfg, on_epoch=interrupt)
    assert result.stop_reason == f"interrupted (Ctrl-C); kept the {keep} weights"
    want = seen[-1][0] if keep == "last" else seen[result.best_epoch][0]
    assert all(torch.equal(v, want[k]) for k, v in net.psi.state_dict().items())
    if keep == "best":
        assert result.best_epoch == int(np.argmin([v for _, v in seen]))


def test_keep_last_ends_with_the_last_weights(small_data):
    seen = []
    net = build_model(ModelConfig(hidden=[16], n_observables=4))
    cfg = TrainConfig(
        horizon=5, batch_size=32, batches_per_epoch=3, max_epochs=4, time_budget_s=None, progress=False, keep="last"
    )
    train(
        net,
        small_data.train,
        small_data.validation,
        cfg,
        on_epoch=lambda m, r: seen.append(copy.deepcopy(m.psi.state_dict())),
    )
    assert all(torch.equal(v, seen[-1][k]) for k, v in net.psi.state_dict().items())


@pytest.mark.parametrize("kind", ["rldk", "autoencoder"])
def test_model_file_round_trip_is_bit_exact(kind, small_data, tmp_path):
    net = build_model(ModelConfig(kind=kind, hidden=[12, 12], n_observables=5, activation="selu"))
    net.set_normalisation([0.1, -0.2], [1.3, 0.8])
    with torch.no_grad():
        net.K.copy_(
            torch.eye(net.n_lifted, dtype=torch.float64)
            + 1e-3 * torch.randn(net.n_lifted, net.n_lifted, dtype=torch.float64)
        )
        net.B.normal_()
    model = to_koopman_model(net, 0.01, {"note": "test"})
    path = model.save(tmp_path / "m.npz")
    back = load(path)
    for name in ("K", "B", "x_eq", "norm_mean", "norm_std"):
        assert np.array_equal(getattr(back, name), getattr(model, name))
    assert all(
        np.array_equal(w1, w2) and np.array_equal(b1, b2)
        for (w1, b1), (w2, b2) in zip(back.encoder + back.decoder, model.encoder + model.decoder)
    )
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
    ev = evaluate(dmdc, koopfast.Pendulum(), test, horizons_s=(1.0, 3.0))
    res = json.loads(json.dumps(ev.to_dict()))  # the form the result files hold
    for label in ("u=0", "u~U(-1,1)"):
        entry = res["inputs"][label]
        assert entry["n_bounded"] + entry["n_over_the_top"] == 30
        assert (ev.inputs[label].n_bounded, ev.inputs[label].n_over_the_top) == (
            entry["n_bounded"],
            entry["n_over_the_top"],
        )
        for mode in ("corrected", "lifted"):
            assert set(entry[mode]) == {"bounded", "over_the_top", "all", "separatrix_misses", "rest"}
            assert set(entry[mode]["bounded"]["3s"]) == {"pooled", "theta", "theta_dot"}
            assert entry[mode]["bounded"]["1s"]["pooled"] <= entry[mode]["bounded"]["3s"]["pooled"] + 1e-12
            assert ev.rmse(label, mode, 3.0) == entry[mode]["bounded"]["3s"]["pooled"]
            assert ev.inputs[label].mode(mode).separatrix_misses == entry[mode]["separatrix_misses"]
    # For DMDc (Φ = x) correction changes nothing.
    e = ev.inputs["u=0"]
    assert e.mode("corrected").all["3s"] == e.mode("lifted").all["3s"]
    assert 1e-6 < ev.one_step.states["theta_dot"] < 0.05
    with pytest.raises(KeyError, match="2s"):
        ev.rmse("u=0", horizon_s=2.0)


def test_evaluation_of_chosen_rollouts_and_given_predictions_is_that_of_the_full_report(small_data):
    system = koopfast.Pendulum()
    model = copy.deepcopy(fit_dmdc(small_data.train))
    model.K = model.K * 1.002  # so that misses and the two modes differ
    test = fresh_trajectories(system, n_starts=30, n_steps=300, seed=1)
    full = evaluate(model, system, test, horizons_s=(1.0, 3.0))
    chosen = [("u~U(-1,1)", "corrected"), ("u=0", "lifted")]
    part = evaluate(model, system, test, horizons_s=(1.0, 3.0), rollouts=chosen, one_step=False)
    assert part.one_step is None and set(part.inputs) == {"u=0", "u~U(-1,1)"}
    for label, mode in chosen:
        assert set(part.to_dict()["inputs"][label]) == {"n_bounded", "n_over_the_top", mode}
        with pytest.raises(KeyError, match="not scored"):
            part.inputs[label].mode("lifted" if mode == "corrected" else "corrected")
        same = (json.dumps(d.to_dict()["inputs"][label][mode], sort_keys=True) for d in (part, full))
        assert next(same) == next(same)  # NaN (no over-the-top starts) compares equal as text
    # Predictions handed in are scored as they are: the truth itself scores zero.
    truth = {("u=0", "corrected"): test["truth"]["u=0"]}
    given = evaluate(model, system, test, horizons_s=(3.0,), rollouts=list(truth), one_step=False, predictions=truth)
    assert given.rmse("u=0", horizon_s=3.0, subset="all") == 0.0
    assert full.rmse("u=0", horizon_s=3.0, subset="all") > 0.01
    for bad in ([("u=1", "corrected")], [("u=0", "pure")], ["u=0"]):
        with pytest.raises(koopfast.InvalidInputError, match="rollouts: expected"):
            evaluate(model, system, test, rollouts=bad)


SIGINT_CHILD = """
import signal
import sys
# A shell's background job starts with SIGINT ignored, and Python then keeps it so: Ctrl-C's handler back.
signal.signal(signal.SIGINT, signal.default_int_handler)
from koopfast import generate_dataset
from koopfast.learn import ModelConfig, build_model
from koopfast.learn import TrainConfig, train
split = generate_dataset(n_trajectories=200, n_steps=60, seed=4).split(seed=0)
cfg = TrainConfig(horizon=5, batch_size=32, batches_per_epoch=3, max_epochs=100000, time_budget_s=None, progress=False,
                  seed=5, threads=1, checkpoint=sys.argv[1])
result = train(build_model(ModelConfig(hidden=[16], n_observables=4)), split.train, split.validation, cfg,
               on_epoch=lambda m, r: (print("epoch", len(r.history), flush=True), sys.stdin.readline()))
print("stopped:", result.stop_reason, flush=True)
"""


def test_a_real_sigint_keeps_the_best_model_and_a_resumable_state(small_data, tmp_path):
    import signal
    import subprocess
    import sys

    ckpt = tmp_path / "best.npz"
    proc = subprocess.Popen(
        [sys.executable, "-c", SIGINT_CHILD, str(ckpt)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        out = ""
        for line in proc.stdout:
            out += line
            # Python drops a KeyboardInterrupt raised inside a finaliser (it reports it and goes on),
            # so a signal is sent again three epochs later while training still runs; once one is
            # handled no epoch follows, so no second signal can land in the interrupted run's shutdown.
            if line.strip() in ("epoch 3", "epoch 6", "epoch 9"):
                proc.send_signal(signal.SIGINT)
            if line.startswith("epoch"):
                # The child waits after each epoch until it is read, so that a slow reader (a busy
                # machine) still signals it while it trains.
                proc.stdin.write("\n")
                proc.stdin.flush()
        assert proc.wait(timeout=60) == 0
    finally:
        proc.kill()
        proc.stdout.close()
        proc.stdin.close()
    assert "stopped: interrupted (Ctrl-C)" in out
    saved = load(ckpt)
    state = torch.load(str(ckpt) + ".state", weights_only=True)
    assert state["epoch"] >= 2  # the epochs before the signal were saved
    assert saved.kind == "rldk" and 0 <= saved.info["checkpoint"]["epoch"] <= state["epoch"]


def test_separatrix_misses_and_the_rest_match_the_rollout(small_data):
    # A DMDc model made to grow sends some bounded starts over the top and keeps others.
    system = koopfast.Pendulum()
    model = copy.deepcopy(fit_dmdc(small_data.train))
    model.K = model.K * 1.002
    test = fresh_trajectories(system, n_starts=40, n_steps=300, seed=1)
    res = evaluate(model, system, test, horizons_s=(3.0,))
    for label, u in test["u"].items():
        truth = test["truth"][label]
        pred = model.rollout(test["x0"], u, correct=True, on_diverge="ignore")
        bounded = np.abs(truth[..., 0]).max(axis=1) <= np.pi
        missed = bounded & (np.abs(pred[..., 0]).max(axis=1) > np.pi)
        assert 0 < missed.sum() < bounded.sum()
        entry = res.inputs[label].mode("corrected")
        assert entry.separatrix_misses == missed.sum()
        kept = bounded & ~missed
        rest = np.sqrt(np.mean((pred[kept, 1:] - truth[kept, 1:]) ** 2))
        assert entry.rest.pooled == pytest.approx(rest, rel=1e-12)
