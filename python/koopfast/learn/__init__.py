"""The torch side of koopfast: RLDK and autoencoder networks, the differentiable least squares
that fits [K B] per batch, the training loop, ensembles and the final refit, and conversion to
and from the numpy `koopfast.KoopmanModel`. Importing it imports torch."""

from .._defaults import DEFAULT_MEMBERS
from .config import TrainConfig, TrainResult
from .default import control_checks, train_default
from .ensemble import train_ensemble
from .lstsq import KoopmanFit, fit_koopman, fit_stable_rows
from .networks import (
    RLDK,
    DeepKoopmanAE,
    KoopmanNet,
    ModelConfig,
    build_model,
    from_koopman_model,
    stack_members,
    to_koopman_model,
)
from .refit import refit, stable_radius
from .search import ARCHITECTURES, Architecture, train_architectures, train_model
from .trainer import Trainer, train

__all__ = [
    "ARCHITECTURES",
    "Architecture",
    "DEFAULT_MEMBERS",
    "KoopmanFit",
    "DeepKoopmanAE",
    "KoopmanNet",
    "ModelConfig",
    "RLDK",
    "stack_members",
    "TrainConfig",
    "TrainResult",
    "Trainer",
    "build_model",
    "control_checks",
    "fit_koopman",
    "fit_stable_rows",
    "from_koopman_model",
    "refit",
    "stable_radius",
    "to_koopman_model",
    "train",
    "train_architectures",
    "train_default",
    "train_ensemble",
    "train_model",
]
