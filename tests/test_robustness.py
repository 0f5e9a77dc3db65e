"""Files under attack, writers killed mid-write, concurrent and forked callers, memory limits.

The case counts here feed the fault table in docs/robustness.md."""

import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from reference import random_model

import koopfast
from koopfast import FileFormatError, InvalidInputError

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def model_file(tmp_path):
    return random_model("autoencoder", "selu").save(tmp_path / "model.npz")


def _rewrite(src: Path, dst: Path, change):
    """Copy an npz member by member, letting `change(name, data) -> data | None` alter or drop members."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            data = change(item.filename, zin.read(item.filename))
            if data is not None:
                zout.writestr(item.filename, data)
    return dst


def _npy(array) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=True)
    return buf.getvalue()


def test_truncated_files_are_refused_at_every_length(model_file, tmp_path):
    raw = model_file.read_bytes()
    cut = tmp_path / "cut.npz"
    lengths = sorted(set(np.linspace(0, len(raw) - 1, 60).astype(int)))
    for n in lengths:
        cut.write_bytes(raw[:n])
        with pytest.raises(FileFormatError):
            koopfast.load(cut)
    cut.write_bytes(raw)  # the control: the whole file, written the same way, loads
    np.testing.assert_array_equal(koopfast.load(cut).K, koopfast.load(model_file).K)


def test_bit_flips_are_refused_or_harmless(model_file, tmp_path):
    """A flipped bit either makes the file unreadable (FileFormatError) or changes a number (the
    zip CRC catches most); it never crashes, hangs or yields a model that fails to run."""
    raw = bytearray(model_file.read_bytes())
    rng = np.random.default_rng(0)
    original = koopfast.load(model_file)
    flipped, refused = tmp_path / "flip.npz", 0
    positions = rng.integers(0, len(raw), 200)
    for pos in positions:
        data = bytearray(raw)
        data[pos] ^= 1 << int(rng.integers(0, 8))
        flipped.write_bytes(bytes(data))
        try:
            m = koopfast.load(flipped)
        except FileFormatError:
            refused += 1
            continue
        # Harmless: the same structure, and it runs.
        assert (m.kind, m.n_states, m.n_inputs, m.K.shape, m.B.shape) == (
            original.kind, original.n_states, original.n_inputs, original.K.shape, original.B.shape
        )  # fmt: skip
        with np.errstate(all="ignore"):
            assert m.rollout(np.zeros((2, 2)), np.zeros((2, 5, 1)), on_diverge="ignore").shape == (2, 6, 2)
    assert refused > 150, refused


def test_wrong_version_shape_and_foreign_files(model_file, tmp_path):
    def meta(**kw):
        """A member rewriter that changes `kw` in the file's metadata."""
        saved = json.loads(str(np.load(model_file)["meta"][()]))
        return lambda name, data: _npy(np.array(json.dumps({**saved, **kw}))) if name == "meta.npy" else data

    cases = {
        "version 2": (_rewrite(model_file, tmp_path / "v2.npz", meta(format_version=2)), "model format version 2"),
        "other format": (
            _rewrite(model_file, tmp_path / "fmt.npz", meta(format="koopfast.dataset")),
            "not a koopfast model",
        ),
        "unknown kind": (_rewrite(model_file, tmp_path / "kind.npz", meta(kind="transformer")), "unknown kind"),
        "unknown activation": (
            _rewrite(model_file, tmp_path / "act.npz", meta(activation="gelu")),
            "unknown activation 'gelu'",
        ),
        "K wrong shape": (
            _rewrite(model_file, tmp_path / "k.npz", lambda n, d: _npy(np.zeros((2, 3))) if n == "K.npy" else d),
            "K has shape",
        ),
        "K float32": (
            _rewrite(
                model_file, tmp_path / "k32.npz", lambda n, d: _npy(np.zeros((3, 3), np.float32)) if n == "K.npy" else d
            ),
            "members \\['K'\\] are not finite float64",
        ),
        "NaN in B": (
            _rewrite(
                model_file, tmp_path / "nan.npz", lambda n, d: _npy(np.full((3, 1), np.nan)) if n == "B.npy" else d
            ),
            "members \\['B'\\] are not finite float64",
        ),
        "missing K": (
            _rewrite(model_file, tmp_path / "nok.npz", lambda n, d: None if n == "K.npy" else d),
            "inconsistent model file",
        ),
        "layer shape": (
            _rewrite(
                model_file,
                tmp_path / "w.npz",
                lambda n, d: _npy(np.zeros((5, 5))) if n == "encoder.0.weight.npy" else d,
            ),
            "encoder.0",
        ),
        "no meta": (
            _rewrite(model_file, tmp_path / "nometa.npz", lambda n, d: None if n == "meta.npy" else d),
            "no 'meta' member",
        ),
        "meta not JSON": (
            _rewrite(
                model_file, tmp_path / "badjson.npz", lambda n, d: _npy(np.array("{oops")) if n == "meta.npy" else d
            ),
            "corrupt",
        ),
        "meta is a list": (
            _rewrite(
                model_file, tmp_path / "list.npz", lambda n, d: _npy(np.array("[1, 2]")) if n == "meta.npy" else d
            ),
            "not a koopfast model",
        ),
        "oversized meta": (
            _rewrite(
                model_file, tmp_path / "big.npz", lambda n, d: _npy(np.array("x" * 3_000_000)) if n == "meta.npy" else d
            ),
            "metadata of",
        ),
        "huge declared array": (
            _rewrite(model_file, tmp_path / "huge.npz", lambda n, d: _huge_header() if n == "K.npy" else d),
            "corrupt|inconsistent",
        ),
        "pickled object": (
            _rewrite(
                model_file,
                tmp_path / "pickle.npz",
                lambda n, d: _npy(np.array([{"x": 1}], dtype=object)) if n == "K.npy" else d,
            ),
            "corrupt",
        ),
        "dataset file": (
            koopfast.generate_dataset(n_trajectories=3, n_steps=5).save(tmp_path / "ds.npz"),
            "not a koopfast model",
        ),
        "text file": (_write(tmp_path / "t.npz", b"hello, world\n"), "corrupt"),
        "empty file": (_write(tmp_path / "e.npz", b""), "corrupt"),
        "plain npy": (_write(tmp_path / "p.npz", _npy(np.zeros(3))), "corrupt"),
    }
    for path, match in cases.values():
        with pytest.raises(FileFormatError, match=match):
            koopfast.load(path)
    with pytest.raises(FileNotFoundError):
        koopfast.load(tmp_path / "missing.npz")
    with pytest.raises(FileNotFoundError):
        koopfast.load(tmp_path)


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def _huge_header() -> bytes:
    """A .npy header that declares a 10^12-element array but carries 8 bytes of data."""
    header = "{'descr': '<f8', 'fortran_order': False, 'shape': (1000000, 1000000), }"
    header = header + " " * (63 - (len(header) + 10) % 64) + "\n"
    return b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header.encode() + b"\0" * 8


def test_loading_never_executes_code_from_the_file(model_file, tmp_path):
    marker = tmp_path / "pwned"
    import pickle

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    payload = pickle.dumps(np.array([Evil()], dtype=object))
    evil = _rewrite(model_file, tmp_path / "evil.npz", lambda n, d: payload if n == "K.npy" else d)
    with pytest.raises(FileFormatError):
        koopfast.load(evil)
    with pytest.raises(FileFormatError):
        koopfast.load_dataset(evil)
    assert not marker.exists()


WRITER = """
import sys, numpy as np
sys.path.insert(0, {tests!r})
from reference import random_model
m = random_model("rldk", "tanh", hidden=(256, 256), n_observables=400)
m.save({path!r})
print("wrote", flush=True)
while True:
    m.save({path!r})
"""


def test_a_killed_writer_leaves_the_old_file_intact(tmp_path):
    path = tmp_path / "model.npz"
    old = random_model("linear")
    old.save(path)
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER.format(tests=str(ROOT / "tests"), path=str(path))],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "wrote"  # a new file replaced the old one
        kinds = set()
        for delay in np.linspace(0.001, 0.05, 25):
            time.sleep(delay)
            kinds.add(koopfast.load(path).kind)  # while it is rewritten: always a complete file
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        kinds.add(koopfast.load(path).kind)
    finally:
        proc.kill()
        proc.wait(timeout=10)
        proc.stdout.close()
    assert kinds == {"rldk"}
    # SIGKILL cannot clean up: at most one hidden temporary file remains, never the target itself.
    leftovers = [p.name for p in tmp_path.iterdir() if p.name != "model.npz"]
    assert all(name.startswith(".model.npz.") and name.endswith(".tmp") for name in leftovers) and len(leftovers) <= 1


def test_many_python_threads_match_serial_calls():
    model = random_model("rldk", "tanh", hidden=(32, 32), n_observables=8)
    rng = np.random.default_rng(0)
    jobs = [(rng.uniform(-2, 2, (50, 2)), rng.uniform(-1, 1, (50, 200, 1))) for _ in range(16)]
    serial = [
        (model.rollout(x0, u), koopfast.simulate(koopfast.Pendulum(), x0, u, 0.01, process_noise_var=1e-3, seed=i))
        for i, (x0, u) in enumerate(jobs)
    ]
    results = [None] * len(jobs)

    def work(i):
        x0, u = jobs[i]
        results[i] = (
            model.rollout(x0, u),
            koopfast.simulate(koopfast.Pendulum(), x0, u, 0.01, process_noise_var=1e-3, seed=i),
        )

    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(jobs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    for (a1, b1), (a2, b2) in zip(serial, results):
        np.testing.assert_array_equal(a1, a2)
        np.testing.assert_array_equal(b1, b2)


def _child(queue):
    model = random_model()
    x0, u = np.ones((40, 2)), np.zeros((40, 50, 1))
    queue.put((koopfast.simulate(koopfast.Pendulum(), x0, u, 0.01).sum(), model.rollout(x0, u).sum()))


def test_a_forked_child_can_use_the_core():
    model = random_model()
    x0, u = np.ones((40, 2)), np.zeros((40, 50, 1))
    expected = (
        koopfast.simulate(koopfast.Pendulum(), x0, u, 0.01).sum(),
        model.rollout(x0, u).sum(),
    )  # the parent's pool is live
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_child, args=(queue,)) for _ in range(3)]
    for p in procs:
        p.start()
    got = [queue.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    assert all(g == expected for g in got)


def test_requests_beyond_memory_fail_early_with_a_clear_message():
    model = random_model()
    controller = koopfast.design_lqr(model, Q=np.eye(model.n_lifted), design="lifted")
    # 10^5 trajectories x 10^7 steps of output from a tiny input: refused before allocating.
    with pytest.raises(InvalidInputError, match=r"needs \d+.* GiB .* available"):
        koopfast.closed_loop(model, controller, np.zeros((100_000, 2)), 10**7, system=koopfast.Pendulum())
    with pytest.raises(InvalidInputError, match=r"needs \d+.* GiB .* available"):
        koopfast.closed_loop(model, controller, np.zeros((100_000, 2)), 10**7)
    # A zero-stride view of 10^11 inputs cannot be made contiguous: a clear error, not a MemoryError.
    huge_u = np.lib.stride_tricks.as_strided(np.zeros(1), (10, 10**10, 1), (0, 0, 0))
    with pytest.raises(InvalidInputError, match="u: too large to convert"):
        model.rollout(np.zeros((10, 2)), huge_u)
    with pytest.raises(InvalidInputError, match="u: too large to convert"):
        koopfast.simulate(koopfast.Pendulum(), np.zeros((10, 2)), huge_u, 0.01)


def _raise_invalid_input(_):
    koopfast.simulate(koopfast.Pendulum(), np.zeros((1, 3)), np.zeros((1, 5, 1)), 0.01)


def test_every_exception_pickles_and_crosses_a_process_boundary():
    import concurrent.futures
    import pickle

    import koopfast.errors

    for name in koopfast.errors.__all__:
        cls = getattr(koopfast.errors, name)
        back = pickle.loads(pickle.dumps(cls(f"{name}: a message")))
        assert type(back) is cls and str(back) == f"{name}: a message"
    # An error raised by the Rust core in a worker process arrives as itself.
    ctx = mp.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=ctx) as pool:
        with pytest.raises(InvalidInputError, match="x0: expected shape"):
            pool.submit(_raise_invalid_input, 0).result(timeout=120)
