"""Suite-wide settings: torch computes on one thread, so tests run the same (and as fast) on a quiet
machine and beside another CPU-bound process; tests of thread choice set threads themselves. Tests
that start Ray are marked `ray` (the markers are in pyproject.toml; `make check` leaves out `slow`
and `ray`)."""

import warnings

import pytest

try:
    import torch
except ImportError:  # the torch-free parts of the suite
    pass
else:
    torch.set_num_threads(1)

# Fixtures that start a local Ray, and the one that runs the quick reproduction (a minute or
# more): a test that uses one is marked `ray` or `slow`.
RAY_FIXTURES = {"plant_log", "local_ray"}
SLOW_FIXTURES = {"quick_run"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        used = set(getattr(item, "fixturenames", ()))
        if RAY_FIXTURES & used:
            item.add_marker(pytest.mark.ray)
        if SLOW_FIXTURES & used:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray of two CPUs for the module's tests, shut down after them."""
    pytest.importorskip("ray")
    from koopfast._ray import start_ray

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ray = start_ray("test", num_cpus=2)
    yield ray
    ray.shutdown()
