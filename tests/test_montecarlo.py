"""Monte-Carlo closed loops in chunks, in this process and as tasks on a real local Ray (2 CPUs)."""

import json
import sys

import numpy as np
import pytest

import koopfast
from koopfast import InvalidInputError, closed_loop, design_lqr
from koopfast.baselines import fit_edmdc_features
from koopfast.montecarlo import monte_carlo


@pytest.fixture(scope="module")
def loop():
    split = koopfast.generate_dataset(n_trajectories=200, n_steps=100, seed=0).split(seed=0)
    model = fit_edmdc_features(split.train, "fourier", 30, 1.0, 1e-8)
    return model, design_lqr(model, Q=[40.0, 4.0], u_max=5.0, design="linearised")


def run(loop, **kw):
    model, controller = loop
    args = dict(n_starts=250, chunk_size=100, seed=7, process_noise_var=1e-5, settle_tol=0.1)
    return monte_carlo(model, controller, koopfast.Pendulum(), 300, **{**args, **kw})


def test_statistics_match_closed_loop_on_each_chunk(loop):
    model, controller = loop
    res = run(loop, threads=1)
    assert res.n_trajectories == 250 and res.chunks == 3 and res.seconds == pytest.approx(3.0)
    # Each chunk is one closed loop with its own noise seed, spawned from `seed`.
    seeds = [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(7).spawn(3)]
    parts = [
        closed_loop(model, controller, res.x0[i * 100 : (i + 1) * 100], 300, system=koopfast.Pendulum(),
                    seed=s, process_noise_var=1e-5, settle_tol=0.1, on_diverge="ignore")
        for i, s in enumerate(seeds)
    ]  # fmt: skip
    cost = np.concatenate([p.cost for p in parts])
    settle = np.concatenate([p.settling_time for p in parts])
    np.testing.assert_array_equal(res.cost, cost)
    np.testing.assert_array_equal(res.settling_time, settle)
    settled = np.isfinite(settle)
    assert 0 < settled.sum() < 250  # the statistics below are not vacuous
    assert res.settled_fraction == settled.mean()
    assert res.settling_time_quantiles["q50"] == np.quantile(settle[settled], 0.5)
    assert res.cost_quantiles["q95"] == np.quantile(cost, 0.95)
    worst = np.argsort(-cost)[:5]
    assert [w["cost"] for w in res.worst] == cost[worst].tolist()
    assert res.worst[0]["x0"] == res.x0[worst[0]].tolist()
    # Starts uniform in the pendulum's protocol box, drawn from the seed.
    np.testing.assert_array_equal(res.x0, np.random.default_rng(7).uniform(-2.0, 2.0, (250, 2)))


def test_the_thread_count_does_not_change_the_result(loop):
    one, two = run(loop, threads=1), run(loop, threads=2)
    np.testing.assert_array_equal(one.cost, two.cost)
    assert json.dumps(one.summary()) == json.dumps(two.summary())  # as text: NaN settling times compare equal


def test_given_starts_and_diverged_runs_come_first_among_the_worst(loop):
    model, controller = loop
    x0 = np.array([[0.5, 0.0], [0.0, 1.5e308], [1.0, 0.5]])  # the second overflows to inf within 200 steps
    res = monte_carlo(model, controller, koopfast.Pendulum(), 200, x0=x0, chunk_size=2)
    assert res.chunks == 2 and res.diverged_fraction == pytest.approx(1 / 3)
    assert res.worst[0]["x0"] == [0.0, 1.5e308] and res.worst[0]["diverged_step"] > 0
    assert res.worst[1]["cost"] >= res.worst[2]["cost"]


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"runner": "spark"}, "runner: expected one of"),
        ({"chunk_size": 0}, "chunk_size: expected an integer >= 1"),
        ({"x0": np.zeros((3, 2))}, "x0: give the starts or n_starts"),
        ({"n_starts": None}, "n_starts: give the number"),
        ({"n_starts": None, "x0": np.zeros((3, 5))}, r"x0: expected starts of shape \(batch, 2\)"),
        ({"u_max": [-1.0]}, "u_max"),
    ],
)
def test_bad_arguments_are_named(loop, kw, message):
    with pytest.raises(InvalidInputError, match=message):
        run(loop, **kw)


def test_without_ray_the_ray_runner_says_how_to_install_it(loop, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    with pytest.raises(InvalidInputError, match=r"runner: this needs Ray.*pip install 'koopfast\[ray\]'"):
        run(loop, runner="ray")


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_ray_tasks_give_the_in_process_result(loop, local_ray):
    local, on_ray = run(loop, threads=2), run(loop, runner="ray")
    np.testing.assert_array_equal(local.cost, on_ray.cost)
    np.testing.assert_array_equal(local.settling_time, on_ray.settling_time)
    assert on_ray.runner == "ray"
    assert json.dumps({**on_ray.summary(), "runner": "local"}) == json.dumps(local.summary())


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_an_mpc_on_ray_gives_the_in_process_result(loop, local_ray):
    """An `MPCController` (here the time-varying corrected one) crosses to the Ray tasks and back."""
    model, _ = loop
    mpc = koopfast.design_mpc(model, Q=[40.0, 4.0], horizon=10, u_max=5.0, predictor="corrected")
    local, on_ray = (
        run((model, mpc), n_starts=40, chunk_size=20),
        run((model, mpc), n_starts=40, chunk_size=20, runner="ray"),
    )
    np.testing.assert_array_equal(local.cost, on_ray.cost)
    assert 0 < local.settled_fraction
