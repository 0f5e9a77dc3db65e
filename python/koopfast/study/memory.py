"""Peak memory of a block of work, for the training-efficiency study."""

from __future__ import annotations

import os
import threading


class PeakMemory:
    """The peak growth of this process's resident memory while the `with` block runs, sampled every
    20 ms from /proc/self/statm (Linux; `growth_mib` stays None elsewhere)."""

    def __init__(self) -> None:
        self.growth_mib: float | None = None

    @staticmethod
    def _resident() -> int | None:
        try:
            with open("/proc/self/statm") as fh:
                return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, IndexError):
            return None

    def __enter__(self) -> PeakMemory:
        self._start = self._peak = self._resident()
        self._stop = threading.Event()
        if self._start is not None:
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        return self

    def _sample(self) -> None:
        while not self._stop.wait(0.02):
            now = self._resident()
            if now is not None and self._peak is not None:
                self._peak = max(self._peak, now)

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._start is not None and self._peak is not None:
            self._thread.join()
            self._peak = max(self._peak, self._resident() or 0)  # what is still held at the end counts too
            self.growth_mib = (self._peak - self._start) / 2**20
