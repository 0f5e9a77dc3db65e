"""Type aliases of the public API."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Protocol

import numpy as np
import numpy.typing as npt

from ._core import CartPole, DcMotor, Duffing, Pendulum, VanDerPol
from .systems import PythonSystem, RecordedSystem

ArrayLike = npt.ArrayLike
PathLike = str | os.PathLike
Variance = float | npt.ArrayLike  # one variance for every state, or one per state
System = Pendulum | VanDerPol | Duffing | CartPole | DcMotor | PythonSystem | RecordedSystem
Dictionary = Callable[[np.ndarray], np.ndarray]


class RolloutModel(Protocol):
    """A model that predicts: `KoopmanModel`, `EDMDcModel` and the baselines' models."""

    dt: float
    n_states: int

    def rollout(self, x0: ArrayLike, u: ArrayLike, correct: bool = True, *, on_diverge: str = "warn") -> np.ndarray:
        """Predicted states (batch, n_steps + 1, n_states) from x0 (batch, n_states) under u."""
        ...
