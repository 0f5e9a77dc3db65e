"""Type stubs of the native module (rust/src/python/); use the wrappers in `koopfast`."""

from typing import TypedDict, final

import numpy as np
import numpy.typing as npt

__all__ = [
    "__version__",
    "CENTRAL_DIFFERENCE_STEP",
    "central_difference_steps",
    "InvalidInputError",
    "DivergenceError",
    "Pendulum",
    "VanDerPol",
    "Duffing",
    "CartPole",
    "DcMotor",
    "Trajectories",
    "simulate",
    "NativeModel",
    "LinearLaw",
    "MpcLaw",
    "LawRun",
    "Scoring",
    "RolloutArrays",
    "ClosedLoopArrays",
    "Scores",
]
__version__: str
CENTRAL_DIFFERENCE_STEP: float

def central_difference_steps(values: list[float], base: float = ...) -> list[float]: ...

_F64 = npt.NDArray[np.float64]
_I64 = npt.NDArray[np.int64]
_Layers = list[tuple[_F64, _F64]]

class InvalidInputError(ValueError): ...
class DivergenceError(ArithmeticError): ...

@final
class Pendulum:
    def __new__(cls, g: float = ..., length: float = ..., damping: float = ...) -> Pendulum: ...
    @property
    def g(self) -> float: ...
    @property
    def length(self) -> float: ...
    @property
    def damping(self) -> float: ...
    @property
    def name(self) -> str: ...
    @property
    def n_states(self) -> int: ...
    @property
    def n_inputs(self) -> int: ...
    def parameters(self) -> dict[str, float]: ...

@final
class VanDerPol:
    def __new__(cls, mu: float = ...) -> VanDerPol: ...
    @property
    def mu(self) -> float: ...
    @property
    def name(self) -> str: ...
    @property
    def n_states(self) -> int: ...
    @property
    def n_inputs(self) -> int: ...
    def parameters(self) -> dict[str, float]: ...

@final
class Duffing:
    def __new__(cls, alpha: float = ..., beta: float = ..., delta: float = ...) -> Duffing: ...
    @property
    def alpha(self) -> float: ...
    @property
    def beta(self) -> float: ...
    @property
    def delta(self) -> float: ...
    @property
    def name(self) -> str: ...
    @property
    def n_states(self) -> int: ...
    @property
    def n_inputs(self) -> int: ...
    def parameters(self) -> dict[str, float]: ...

@final
class CartPole:
    def __new__(
        cls, gravity: float = ..., cart_mass: float = ..., pole_mass: float = ..., pole_length: float = ...
    ) -> CartPole: ...
    @property
    def gravity(self) -> float: ...
    @property
    def cart_mass(self) -> float: ...
    @property
    def pole_mass(self) -> float: ...
    @property
    def pole_length(self) -> float: ...
    @property
    def name(self) -> str: ...
    @property
    def n_states(self) -> int: ...
    @property
    def n_inputs(self) -> int: ...
    def parameters(self) -> dict[str, float]: ...

@final
class DcMotor:
    def __new__(
        cls,
        current_decay: float = ...,
        current_coupling: float = ...,
        current_drive: float = ...,
        speed_decay: float = ...,
        speed_coupling: float = ...,
        load: float = ...,
    ) -> DcMotor: ...
    @property
    def current_decay(self) -> float: ...
    @property
    def current_coupling(self) -> float: ...
    @property
    def current_drive(self) -> float: ...
    @property
    def speed_decay(self) -> float: ...
    @property
    def speed_coupling(self) -> float: ...
    @property
    def load(self) -> float: ...
    @property
    def name(self) -> str: ...
    @property
    def n_states(self) -> int: ...
    @property
    def n_inputs(self) -> int: ...
    def parameters(self) -> dict[str, float]: ...

_System = Pendulum | VanDerPol | Duffing | CartPole | DcMotor

@final
class Trajectories:
    @property
    def states(self) -> _F64: ...
    @property
    def diverged(self) -> _I64: ...

def simulate(
    system: _System,
    x0: _F64,
    u: _F64,
    dt: float,
    process_noise_var: list[float],
    measurement_noise_var: list[float],
    seed: int,
    threads: int | None,
) -> Trajectories: ...

@final
class LinearLaw:
    """Built by `NativeModel.linear_law`."""

    def tables(self) -> tuple[dict[str, _F64], dict[str, str]]: ...

@final
class MpcLaw:
    """Built by `NativeModel.mpc_law`."""

    def tables(self) -> tuple[dict[str, _F64], dict[str, str]]: ...

_Law = LinearLaw | MpcLaw

class _MpcSettings(TypedDict):
    """What `NativeModel.mpc_law` / `ltv_mpc_law` read (`crate::mpc::_MpcSettings`, the reference
    as `reference_rows` rows, `u_path` rows of input references)."""

    horizon: int
    q: list[float]
    r: list[float]
    terminal: list[float]
    u_ref: list[float]
    u_path: list[float] | None
    u_min: list[float] | None
    u_max: list[float] | None
    du_max: list[float] | None
    y_min: list[float] | None
    y_max: list[float] | None
    slack_weight: float
    reference: list[float]
    reference_rows: int
    u_start: list[float]
    max_iterations: int

@final
class LawRun:
    """Built by `NativeModel.law_run`."""

    @property
    def failed(self) -> int: ...

@final
class Scoring:
    def __new__(
        cls,
        state_weight: list[float],
        input_weight: list[float],
        x_ref: list[float],
        u_ref: list[float],
        settle_tol: float,
    ) -> Scoring: ...

@final
class RolloutArrays:
    @property
    def states(self) -> _F64: ...
    @property
    def lifted(self) -> _F64 | None: ...
    @property
    def diverged(self) -> _I64: ...

@final
class ClosedLoopArrays:
    @property
    def states(self) -> _F64: ...
    @property
    def lifted(self) -> _F64 | None: ...
    @property
    def inputs(self) -> _F64: ...
    @property
    def diverged(self) -> _I64: ...
    @property
    def cost(self) -> _F64: ...
    @property
    def settled(self) -> _I64: ...
    @property
    def solver_failures(self) -> npt.NDArray[np.uint64]: ...

@final
class Scores:
    @property
    def cost(self) -> _F64: ...
    @property
    def settled(self) -> _I64: ...

@final
class NativeModel:
    """A model in the Rust engine; built by `koopfast.KoopmanModel.native()`."""

    def __new__(
        cls,
        kind: str,
        k: _F64,
        b: _F64,
        x_eq: list[float],
        norm_mean: list[float],
        norm_std: list[float],
        activation: str,
        encoder: list[_Layers],
        decoder: _Layers,
        fixed_activation: str = "cos",
        fixed: _Layers | None = None,
        c: list[float] | None = None,
    ) -> NativeModel: ...
    @property
    def n_lifted(self) -> int: ...
    def linear_law(
        self, gain: _F64, x_ref: list[float], u_ref: list[float], u_min: list[float] | None, u_max: list[float] | None
    ) -> LinearLaw: ...
    def mpc_law(
        self,
        lifted: bool,
        a: _F64,
        b: _F64,
        c: list[float],
        output: _F64,
        output_offset: list[float],
        settings: _MpcSettings,
    ) -> MpcLaw: ...
    def ltv_mpc_law(self, plant: _System | None, dt: float, local: bool, settings: _MpcSettings) -> MpcLaw: ...
    def lift_jacobian(self, x: list[float]) -> tuple[list[float], _F64]: ...
    def lifting_tables(self) -> tuple[dict[str, _F64], dict[str, str]]: ...
    def lift(self, x: _F64, threads: int | None) -> _F64: ...
    def rollout(self, x0: _F64, u: _F64, correct: bool, return_lifted: bool, threads: int | None) -> RolloutArrays: ...
    def closed_loop_model(
        self,
        law: _Law,
        scoring: Scoring,
        x0: _F64,
        n_steps: int,
        correct: bool,
        return_lifted: bool,
        threads: int | None,
    ) -> ClosedLoopArrays: ...
    def law_inputs(self, law: _Law, x: _F64, threads: int | None) -> _F64: ...
    def law_run(self, law: _Law, batch: int) -> LawRun: ...
    def law_run_inputs(
        self, law: _Law, run: LawRun, x: _F64, trajectories: list[int], step: int, threads: int | None
    ) -> _F64: ...
    def law_run_applied(self, law: _Law, run: LawRun, trajectory: int, u: list[float]) -> None: ...
    def law_run_failures(self, law: _Law, run: LawRun) -> _F64: ...
    def score(
        self, scoring: Scoring, states: _F64, inputs: _F64, diverged: list[int], threads: int | None
    ) -> Scores: ...
    def closed_loop_plant(
        self,
        system: _System,
        law: _Law,
        scoring: Scoring,
        x0: _F64,
        n_steps: int,
        dt: float,
        process_noise_var: list[float],
        measurement_noise_var: list[float],
        seed: int,
        threads: int | None,
    ) -> ClosedLoopArrays: ...
