"""Datasets: the paper's protocol, splits, regeneration, and the file format."""

import json
import subprocess
import sys

import numpy as np
import pytest

import koopfast
from koopfast import FileFormatError, InvalidInputError, Pendulum, VanDerPol, generate_dataset, load_dataset


@pytest.fixture(scope="module")
def small():
    return generate_dataset(n_trajectories=300, n_steps=50, seed=3)


def test_defaults_are_the_paper_protocol():
    ds = generate_dataset(n_trajectories=2000)
    assert ds.x.shape == (2000, 201, 2) and ds.u.shape == (2000, 200, 1) and ds.dt == 0.01
    assert ds.system == Pendulum(g=9.81, length=5.0)
    c = ds.config
    assert (c["n_steps"], c["process_noise_var"], c["x0_noise_var"], c["input_kind"]) == (200, 1e-3, 1e-3, "uniform")
    assert -1 <= ds.u.min() < -0.99 and 0.99 < ds.u.max() <= 1
    # x0 uniform in [-2, 2]^2 plus N(0, 1e-3): the spread just exceeds the box.
    x0 = ds.x[:, 0]
    assert np.all(np.abs(x0) < 2.2) and np.abs(x0).max() > 1.98
    np.testing.assert_allclose(x0.var(axis=0), 16 / 12 + 1e-3, rtol=0.1)
    # Process noise: one-step residuals have variance 1e-3 per state.
    clean = koopfast.simulate(ds.system, ds.x[:, :-1].reshape(-1, 2), ds.u.reshape(-1, 1, 1), ds.dt)[:, 1]
    np.testing.assert_allclose((ds.x[:, 1:].reshape(-1, 2) - clean).var(axis=0), 1e-3, rtol=0.03)


def test_bang_inputs_are_plus_minus_one():
    ds = generate_dataset(n_trajectories=50, n_steps=40, input_kind="bang")
    assert set(np.unique(ds.u)) == {-1.0, 1.0}


def test_other_systems_and_per_state_bounds():
    ds = generate_dataset(
        VanDerPol(mu=0.5), n_trajectories=20, n_steps=10, x0_low=[-1, 0], x0_high=[1, 0.5], x0_noise_var=0.0
    )
    assert ds.system == VanDerPol(mu=0.5)
    assert np.all(ds.x[:, 0, 1] >= 0) and np.all(ds.x[:, 0, 1] <= 0.5)


def test_split_is_disjoint_complete_and_seeded(small):
    parts = small.split(seed=1)
    assert [len(p) for p in parts] == [240, 30, 30]
    all_idx = np.concatenate([p.indices for p in parts])
    assert sorted(all_idx.tolist()) == list(range(300))
    again = small.split(seed=1)
    other = small.split(seed=2)
    assert np.array_equal(again.train.indices, parts.train.indices)
    assert not np.array_equal(other.train.indices, parts.train.indices)
    np.testing.assert_array_equal(parts.test.x, small.x[parts.test.indices])
    assert [len(p) for p in small.split(0.5, 0.5, 0.0)] == [150, 150, 0]


@pytest.mark.parametrize("fractions", [(0.8, 0.1, 0.2), (1.2, -0.1, -0.1), ("a", 0.5, 0.5)])
def test_bad_split_fractions(small, fractions):
    with pytest.raises(InvalidInputError):
        small.split(*fractions)


def test_regenerate_is_bit_identical(small):
    part = small.split(seed=0).validation
    again = part.regenerate()
    assert np.array_equal(again.x, part.x) and np.array_equal(again.u, part.u)


def test_same_seed_same_data_for_any_thread_count():
    a = generate_dataset(n_trajectories=100, n_steps=20, seed=9, threads=1)
    b = generate_dataset(n_trajectories=100, n_steps=20, seed=9, threads=2)
    assert np.array_equal(a.x, b.x)


def test_save_load_round_trip_is_exact(small, tmp_path):
    part = small.split().train
    path = part.save(tmp_path / "sub" / "train.npz")
    loaded = load_dataset(path)
    assert np.array_equal(loaded.x, part.x) and np.array_equal(loaded.u, part.u)
    assert np.array_equal(loaded.indices, part.indices)
    assert loaded.system == part.system and loaded.dt == part.dt and loaded.config == part.config
    assert [p.name for p in path.parent.iterdir()] == ["train.npz"]  # no temporary left behind
    with np.load(path, allow_pickle=False) as z:  # documented members, readable without koopfast
        assert set(z.files) == {"x", "u", "lengths", "indices", "meta"}
        assert z["x"].shape == (part.n_trajectories * 51, 2) and z["lengths"].tolist() == [50] * part.n_trajectories
        meta = json.loads(str(z["meta"][()]))
    assert meta["format"] == "koopfast.dataset" and meta["format_version"] == 2
    assert meta["state_names"] == ["theta", "theta_dot"] and meta["input_names"] == ["torque"]
    assert meta["system"] == {"name": "pendulum", "parameters": {"g": 9.81, "length": 5.0, "damping": 0.0}}


def test_version_1_files_are_read(small, tmp_path):
    meta = {
        "format": "koopfast.dataset",
        "format_version": 1,
        "koopfast_version": "0.1.0",
        "dt": small.dt,
        "config": small.config,
        "system": {"name": "pendulum", "parameters": {"g": 9.81, "length": 5.0, "damping": 0.0}},
    }
    np.savez(tmp_path / "v1.npz", x=small.x, u=small.u, indices=small.indices, meta=np.array(json.dumps(meta)))
    old = load_dataset(tmp_path / "v1.npz")
    assert np.array_equal(old.x, small.x) and np.array_equal(old.u, small.u) and old.system == small.system


def test_failed_save_keeps_the_old_file(small, tmp_path, monkeypatch):
    path = small.save(tmp_path / "d.npz")
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(OSError, match="disk full"):
        small.subset([0]).save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["d.npz"]


def _rewrite(src, dst, **changes):
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    np.savez(dst, **arrays)


def test_bad_files_are_refused_clearly(small, tmp_path):
    good = small.save(tmp_path / "good.npz")
    with np.load(good) as z:
        meta = json.loads(str(z["meta"][()]))
    with pytest.raises(FileNotFoundError, match="dataset file not found"):
        load_dataset(tmp_path / "missing.npz")
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    with pytest.raises(FileFormatError, match="unreadable or corrupt"):
        load_dataset(truncated)
    text = tmp_path / "notes.npz"
    text.write_text("hello")
    with pytest.raises(FileFormatError, match="unreadable or corrupt"):
        load_dataset(text)
    cases = {
        "no_meta.npz": (dict(meta=None), "missing \\['meta'\\]"),
        "version.npz": (dict(meta=np.array(json.dumps({**meta, "format_version": 99}))), "format version 99"),
        "format.npz": (dict(meta=np.array(json.dumps({**meta, "format": "other"}))), "not a koopfast dataset"),
        "shape.npz": (dict(u=np.zeros((3, 1))), "inconsistent dataset file"),
        "lengths.npz": (dict(lengths=np.full(300, 49)), "inconsistent dataset file"),
        "nan.npz": (
            dict(x=np.where(np.arange(300 * 51)[:, None] == 700, np.nan, small.x_flat)),
            "trajectory 13 has a non-finite value",
        ),
        "dtype.npz": (dict(x=small.x_flat.astype(np.float32)), "inconsistent dataset file"),
        "pickled.npz": (dict(x=np.array([object()], dtype=object)), "unreadable or corrupt"),
    }
    for name, (change, message) in cases.items():
        _rewrite(good, tmp_path / name, **change)
        with pytest.raises(FileFormatError, match=message):
            load_dataset(tmp_path / name)
    bad_system = tmp_path / "system.npz"
    _rewrite(good, bad_system, meta=np.array(json.dumps({**meta, "system": {"name": "rocket", "parameters": {}}})))
    with pytest.raises(InvalidInputError, match="unknown system 'rocket'"):
        load_dataset(bad_system)


@pytest.mark.parametrize(
    "kwargs,message",
    [
        (dict(n_trajectories=-1), "n_trajectories: expected an integer >= 0"),
        (dict(n_steps=2.5), "n_steps: expected an integer"),
        (dict(dt=0), "dt: expected a finite number > 0"),
        (dict(input_kind="sine"), "input_kind: expected one of"),
        (dict(x0_low=1.0, x0_high=-1.0), "low <= high"),
        (dict(x0_noise_var=-1.0), "x0_noise_var"),
        (dict(process_noise_var=-1.0), "process_noise_var"),
        (dict(seed=-3), "seed"),
    ],
)
def test_generate_rejects_bad_arguments(kwargs, message):
    with pytest.raises(InvalidInputError, match=message):
        generate_dataset(**{"n_trajectories": 5, "n_steps": 5, **kwargs})


def test_cli_generate(tmp_path):
    out = tmp_path / "ds.npz"
    run = subprocess.run(
        [sys.executable, "-m", "koopfast", "generate", "--out", str(out), "--n-trajectories", "40", "--n-steps", "10"],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    assert "40 trajectories x 10 steps" in run.stdout and "32/4/4" in run.stdout
    assert load_dataset(out).x.shape == (40, 11, 2)
    bad = subprocess.run(
        [sys.executable, "-m", "koopfast", "generate", "--out", str(out), "--dt", "-1"], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "dt: expected a finite number > 0" in bad.stderr
