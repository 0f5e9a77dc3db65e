"""The built-in controlled systems (implemented in Rust) and a by-name constructor for files."""

from __future__ import annotations

from ._core import CartPole, Duffing, InvalidInputError, Pendulum, VanDerPol

SYSTEMS = {cls().name: cls for cls in (Pendulum, VanDerPol, Duffing, CartPole)}


def make_system(name: str, parameters: dict | None = None):
    """Build a system from its name and parameter dict (as stored in dataset and model files).

    Raises `InvalidInputError` for an unknown name or parameter.
    """
    if name not in SYSTEMS:
        raise InvalidInputError(f"system: unknown system {name!r}; expected one of {sorted(SYSTEMS)}")
    cls = SYSTEMS[name]
    parameters = dict(parameters or {})
    known = cls().parameters()
    unknown = sorted(set(parameters) - set(known))
    if unknown:
        raise InvalidInputError(f"{name}: unknown parameter(s) {unknown}; expected some of {list(known)}")
    return cls(**{k: float(v) for k, v in parameters.items()})


def system_to_dict(system) -> dict:
    """The JSON form of a system: {"name": ..., "parameters": {...}}."""
    return {"name": system.name, "parameters": dict(system.parameters())}
