"""torch's thread count during a training run."""

from __future__ import annotations

import torch


class TorchThreads:
    """torch's intra-op threads for one run: fixed (`threads=N`), or re-chosen after every epoch from
    the cores other processes left free (`koopfast._threads`); the caller's setting is restored."""

    def __init__(self, threads: int | None):
        from .._threads import LoadMonitor, probe_other_load, threads_for, usable_cores

        self._before = torch.get_num_threads()
        self._fixed = threads
        self._cores = usable_cores()
        self._most = min(self._before, self._cores)
        self._monitor: LoadMonitor
        if threads is None:
            self._choose = lambda: threads_for(self._monitor.sample(), self._cores, self._most)
            torch.set_num_threads(threads_for(probe_other_load(), self._cores, self._most))
            self._monitor = LoadMonitor()
        else:
            torch.set_num_threads(threads)

    def update(self) -> None:
        if self._fixed is None:
            torch.set_num_threads(self._choose())

    def restore(self) -> None:
        torch.set_num_threads(self._before)
