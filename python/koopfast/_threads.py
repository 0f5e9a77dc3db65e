"""How many CPU threads a training run can use without fighting other programs for cores.

On a 2-core machine, two torch threads train the default RLDK about 1.25× faster than one when
both cores are free, but 2.5× slower when another program keeps one core busy (13× beside a
multi-threaded numpy process): OpenMP's threads wait for each other and one of them keeps losing
its core (`benches/bench_training_threads.py`). So the training loop measures, epoch by epoch,
how much CPU the *other* processes used (all cores' busy time from ``/proc/stat`` less this
process's own), and uses the cores that are left.
"""

from __future__ import annotations

import os
import time


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _busy_jiffies() -> tuple[float, float] | None:
    """(busy, total) CPU time of the whole machine in seconds, or None where /proc/stat is missing."""
    try:
        with open("/proc/stat") as fh:
            fields = [float(v) for v in fh.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0.0)  # idle + iowait
    total = sum(fields[:8])  # guest time is already counted in user
    return (total - idle) / tick, total / tick


class LoadMonitor:
    """Measures the cores other processes kept busy since the last `sample` (machine-wide busy CPU
    time less this process's own, over wall time)."""

    def __init__(self) -> None:
        self._last = self._now()

    @staticmethod
    def _now():
        machine = _busy_jiffies()
        own = os.times()
        return machine, own.user + own.system, time.perf_counter()

    def sample(self) -> float | None:
        """Cores busy with other work since the last call, or None where it cannot be measured."""
        now = self._now()
        (machine0, own0, t0), (machine1, own1, t1) = self._last, now
        self._last = now
        if machine0 is None or machine1 is None or t1 - t0 < 0.05:
            return None
        other = (machine1[0] - machine0[0]) - (own1 - own0)
        return max(other / (t1 - t0), 0.0)


def threads_for(other_busy: float | None, cores: int, most: int) -> int:
    """Threads to use given the cores other processes keep busy: the free cores, rounded so that a
    core busy more than a quarter of the time counts as taken; at least 1, at most `most`."""
    if other_busy is None:
        return 1
    return max(1, min(most, int(cores - other_busy + 0.25)))


def probe_other_load(seconds: float = 0.2) -> float | None:
    """Cores busy with other work over a short idle wait of this process."""
    monitor = LoadMonitor()
    time.sleep(seconds)
    return monitor.sample()
