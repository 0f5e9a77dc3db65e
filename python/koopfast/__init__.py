"""koopfast: learn linear (Koopman) models of controlled nonlinear systems and control them with LQR.

Layout: the numpy side is this package (data, systems, `KoopmanModel`, baselines, control), the
fast parts run in a Rust core (`koopfast._core`), the torch side (networks, differentiable least
squares, training) is `koopfast.learn`, and the paper's study (reproduction, evaluation, figures)
is `koopfast.study`. ``import koopfast`` never imports torch.

Array conventions: float64, C order, batch-major — x0 ``(batch, n_states)``,
u ``(batch, n_steps, n_inputs)``, trajectories ``(batch, n_steps + 1, n_states)`` with index 0 = x0.
"""

from ._core import CartPole, DcMotor, Duffing, Pendulum, VanDerPol, __version__
from .c_export import CompiledController, ExportedController, compile_c, export_c
from .control import LQRController, design_lqr, plant_linearisation
from .data import Dataset, DatasetSplit, load_dataset
from .delays import DelayLoopResult, DelaySession, delay_closed_loop, delay_dataset, delay_session
from .errors import (
    BudgetWarning,
    CheckpointError,
    ControlCheckWarning,
    ControlDesignError,
    DivergenceError,
    FileFormatError,
    InvalidInputError,
    NonFiniteWarning,
    SolverError,
    SolverWarning,
    SpectralRadiusWarning,
    TrainingDivergedError,
    TrainingWarning,
)
from .feedback import Controller, ControllerSession
from .generate import generate_dataset
from .koopman_model import KoopmanModel, load, load_controller
from .loops import ClosedLoopResult, closed_loop
from .mpc import MPCController, design_mpc
from .simulate import diverged_steps, simulate
from .systems import PythonSystem, make_system

__all__ = [
    "BudgetWarning",
    "CartPole",
    "CheckpointError",
    "ClosedLoopResult",
    "CompiledController",
    "Controller",
    "ControllerSession",
    "ControlDesignError",
    "DcMotor",
    "DelayLoopResult",
    "DelaySession",
    "Dataset",
    "DatasetSplit",
    "DivergenceError",
    "Duffing",
    "ExportedController",
    "FileFormatError",
    "InvalidInputError",
    "KoopmanModel",
    "LQRController",
    "MPCController",
    "NonFiniteWarning",
    "Pendulum",
    "PythonSystem",
    "SolverError",
    "SolverWarning",
    "ControlCheckWarning",
    "SpectralRadiusWarning",
    "TrainingDivergedError",
    "TrainingWarning",
    "VanDerPol",
    "__version__",
    "closed_loop",
    "compile_c",
    "design_lqr",
    "delay_closed_loop",
    "delay_dataset",
    "delay_session",
    "design_mpc",
    "diverged_steps",
    "export_c",
    "generate_dataset",
    "load",
    "load_controller",
    "load_dataset",
    "make_system",
    "plant_linearisation",
    "simulate",
]
