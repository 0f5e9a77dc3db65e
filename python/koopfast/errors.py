"""Every exception and warning koopfast raises, in one place (none needs torch).

`InvalidInputError` and `DivergenceError` are defined by the Rust core and registered under this
package, so they pickle and cross process boundaries like the Python-defined ones.
"""

from ._core import DivergenceError, InvalidInputError


class FileFormatError(InvalidInputError):
    """A file is missing members, truncated, corrupt, or of another format or version."""


class ControlDesignError(InvalidInputError):
    """The lifted pair cannot be stabilised as asked (uncontrollable unstable or marginal modes)."""


class TrainingDivergedError(DivergenceError):
    """The training loss became non-finite; the model holds the best weights seen before."""


class CheckpointError(FileFormatError):
    """A training-state file is missing, corrupt, or does not match this model and configuration."""


class NonFiniteWarning(RuntimeWarning):
    """Some trajectories left the finite range; their rows are NaN from that step on."""


class BudgetWarning(UserWarning):
    """A time budget was too small for what was asked (e.g. fewer ensemble members were trained)."""


class SolverWarning(RuntimeWarning):
    """A controller's solve did not reach its optimum at some steps (an MPC's QP at its iteration
    limit, infeasible, unfactorisable or non-finite); the controller held its last input there."""


class SolverError(RuntimeError):
    """As `SolverWarning`, raised instead under ``on_failure="raise"``."""


class ControlCheckWarning(UserWarning):
    """No model the default compared passed the control checks a controller relies on
    (`koopfast.learn.default.control_checks`); the best-scoring one was kept."""


class SpectralRadiusWarning(UserWarning):
    """The final refit did not reach its spectral-radius bound; the message says by how much."""


class TrainingWarning(UserWarning):
    """A training step went non-finite and the training recovered from it (the message says which
    tensor, which batch, and what was changed), or a network was given up and its candidate left
    out (`train_default`)."""


__all__ = [
    "BudgetWarning",
    "CheckpointError",
    "ControlCheckWarning",
    "ControlDesignError",
    "DivergenceError",
    "FileFormatError",
    "InvalidInputError",
    "NonFiniteWarning",
    "SolverError",
    "SolverWarning",
    "SpectralRadiusWarning",
    "TrainingDivergedError",
    "TrainingWarning",
]
