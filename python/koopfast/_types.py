"""Type aliases of the public API."""

from __future__ import annotations

import os
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from ._core import CartPole, Duffing, Pendulum, VanDerPol
from .systems import PythonSystem, RecordedSystem

ArrayLike = npt.ArrayLike
PathLike = str | os.PathLike
Variance = float | npt.ArrayLike  # one variance for every state, or one per state
System = Pendulum | VanDerPol | Duffing | CartPole | PythonSystem | RecordedSystem
Dictionary = Callable[[np.ndarray], np.ndarray]
