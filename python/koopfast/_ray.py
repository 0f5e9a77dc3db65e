"""Ray, the optional engine of `koopfast.montecarlo` and `koopfast.sweep`: imported on use only."""

from __future__ import annotations

import os

from ._core import InvalidInputError


def require_ray(argument: str):
    """The `ray` module, or `InvalidInputError` naming `argument` and how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise InvalidInputError(
            f"{argument}: this needs Ray, which is not installed: pip install 'koopfast[ray]'"
        ) from exc
    return ray


def start_ray(argument: str, address: str | None = None, num_cpus: int | None = None):
    """Connect to the cluster at `address` (or ``RAY_ADDRESS``), else start a local Ray on
    `num_cpus` cores (default: all); nothing if Ray is already initialised. Returns `ray`.

    A local Ray gets worker niceness 0: Ray's default, 15, starves trials on a machine with other
    CPU-bound work (a 4-second trial took 220 s beside two busy processes)."""
    ray = require_ray(argument)
    if not ray.is_initialized():
        address = address or os.environ.get("RAY_ADDRESS")
        if address is None:
            os.environ.setdefault("RAY_worker_niceness", "0")
        ray.init(address=address, num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    return ray
