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
    def __init__(self, gravity: float = 9.81, cart_mass: float = 1.0, pole_mass: float = 0.1, pole_length: float = 0.5) -> None: ...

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
