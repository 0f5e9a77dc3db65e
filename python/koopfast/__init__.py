"""koopfast: learn linear (Koopman) models of controlled nonlinear systems and control them with LQR.

The fast parts run in a Rust core (`koopfast._core`); training modules (torch) are imported only
when used, so ``import koopfast`` stays light.

Array conventions: float64, C order, batch-major — x0 ``(batch, n_states)``,
u ``(batch, n_steps, n_inputs)``, trajectories ``(batch, n_steps + 1, n_states)`` with index 0 = x0.
"""

from ._core import (
    CartPole,
    DivergenceError,
    Duffing,
    InvalidInputError,
    Pendulum,
    VanDerPol,
    __version__,
)
from .simulate import NonFiniteWarning, simulate
from .systems import PythonSystem, make_system
from .data import Dataset, DatasetSplit, FileFormatError, generate_dataset, load_dataset
from .model import KoopmanModel, load
from .control import ClosedLoopResult, ControlDesignError, LQRController, closed_loop, design_lqr

__all__ = [
    "CartPole",
    "ClosedLoopResult",
    "ControlDesignError",
    "KoopmanModel",
    "LQRController",
    "closed_loop",
    "design_lqr",
    "load",
    "Dataset",
    "DatasetSplit",
    "DivergenceError",
    "Duffing",
    "FileFormatError",
    "InvalidInputError",
    "NonFiniteWarning",
    "Pendulum",
    "PythonSystem",
    "VanDerPol",
    "__version__",
    "generate_dataset",
    "load_dataset",
    "make_system",
    "simulate",
]
