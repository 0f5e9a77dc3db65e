"""Training's thread choice: the rule, the load measurement, and a run beside a busy process."""

import subprocess
import sys
import time

import pytest

from koopfast._threads import LoadMonitor, threads_for, usable_cores


def test_threads_use_the_cores_other_processes_leave_free():
    assert threads_for(0.0, 2, 2) == 2
    assert threads_for(0.2, 2, 2) == 2  # a core busy a fifth of the time is still ours
    assert threads_for(0.3, 2, 2) == 1
    assert threads_for(1.0, 2, 2) == 1
    assert threads_for(2.0, 2, 2) == 1  # never fewer than one
    assert threads_for(0.0, 16, 4) == 4  # never more than asked
    assert threads_for(None, 2, 2) == 1  # unmeasurable: the safe choice


@pytest.fixture
def busy_core():
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    time.sleep(0.3)
    yield
    proc.kill()
    proc.wait()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/stat")
def test_a_busy_neighbour_is_measured(busy_core):
    monitor = LoadMonitor()
    time.sleep(0.5)
    # Other load on the machine only adds to what the busy loop uses.
    assert monitor.sample() >= 0.6


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/stat")
def test_training_beside_a_busy_process_leaves_it_its_core(busy_core):
    torch = pytest.importorskip("torch")
    from koopfast import generate_dataset
    from koopfast.learn import ModelConfig, TrainConfig, build_model, train

    split = generate_dataset(n_trajectories=120, n_steps=40, seed=3).split()
    before = torch.get_num_threads()
    torch.set_num_threads(usable_cores())
    try:
        cfg = TrainConfig(
            horizon=5, batch_size=64, batches_per_epoch=3, max_epochs=3, time_budget_s=None, progress=False
        )
        result = train(build_model(ModelConfig(hidden=[16], n_observables=4)), split.train, split.validation, cfg)
        assert all(h["threads"] <= max(1, usable_cores() - 1) for h in result.history), result.history
        assert torch.get_num_threads() == usable_cores()  # the caller's setting is restored
    finally:
        torch.set_num_threads(before)
