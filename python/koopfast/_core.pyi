"""Type stubs of the native module (see rust/src/python/mod.rs); use the wrappers in `koopfast`."""

import numpy as np
import numpy.typing as npt

__version__: str

class InvalidInputError(ValueError): ...
class DivergenceError(ArithmeticError): ...

class _System:
    @property
    def name(self) -> str: ...
    @property
    def n_states(self) -> int: ...
    @property
    def n_inputs(self) -> int: ...
    def parameters(self) -> dict[str, float]: ...

class Pendulum(_System):
    g: float
    length: float
    damping: float
    def __init__(self, g: float = 9.81, length: float = 5.0, damping: float = 0.0) -> None: ...

class VanDerPol(_System):
    mu: float
    def __init__(self, mu: float = 1.0) -> None: ...

class Duffing(_System):
    alpha: float
    beta: float
    delta: float
    def __init__(self, alpha: float = -1.0, beta: float = 1.0, delta: float = 0.3) -> None: ...

class CartPole(_System):
    gravity: float
    cart_mass: float
    pole_mass: float
    pole_length: float
    def __init__(
        self, gravity: float = 9.81, cart_mass: float = 1.0, pole_mass: float = 0.1, pole_length: float = 0.5
    ) -> None: ...

def simulate(
    system: _System,
    x0: npt.NDArray[np.float64],
    u: npt.NDArray[np.float64],
    dt: float,
    process_noise_var: list[float],
    measurement_noise_var: list[float],
    seed: int,
    threads: int | None,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]: ...

_F64 = npt.NDArray[np.float64]
_I64 = npt.NDArray[np.int64]
_Layers = list[tuple[_F64, _F64]]

class NativeModel:
    """A model in the Rust engine; built by `koopfast.KoopmanModel.native()`."""

    n_lifted: int
    def __init__(
        self,
        kind: str,
        k: _F64,
        b: _F64,
        x_eq: list[float],
        norm_mean: list[float],
        norm_std: list[float],
        activation: str,
        encoder: list[_Layers],
        decoder: _Layers,
    ) -> None: ...
    def rollout(
        self, x0: _F64, u: _F64, correct: bool, return_lifted: bool, threads: int | None
    ) -> tuple[_F64, _F64 | None, _I64]: ...
    def closed_loop_model(
        self, spec: dict, x0: _F64, n_steps: int, correct: bool, return_lifted: bool, threads: int | None
    ) -> tuple[_F64, _F64 | None, _F64, _I64, _F64, _I64]: ...
    def feedback_inputs(self, spec: dict, x: _F64, threads: int | None) -> _F64: ...
    def score(
        self, spec: dict, states: _F64, inputs: _F64, diverged: list[int], threads: int | None
    ) -> tuple[_F64, _I64]: ...
    def closed_loop_plant(
        self,
        system: _System,
        spec: dict,
        x0: _F64,
        n_steps: int,
        dt: float,
        process_noise_var: list[float],
        measurement_noise_var: list[float],
        seed: int,
        threads: int | None,
    ) -> tuple[_F64, _F64 | None, _F64, _I64, _F64, _I64]: ...
