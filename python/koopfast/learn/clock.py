"""The clock that training's time budgets read: one name, so tests can run training on a
simulated clock (``monkeypatch.setattr("koopfast.learn.clock.now", fake)``)."""

import time

now = time.perf_counter
