"""Trained Koopman models as plain numpy data, their file format, and `load`.

No torch here: a model file can be used (lifted, rolled out, controlled) by a process that never
imports torch. `koopfast.learn` converts between these and the torch networks.

A model is fully described by:
- ``kind``: "rldk" (Φ(x) = [x − x_eq; ψ(x̃) − ψ(x̃_eq)], project(z) = z[:n_states] + x_eq),
  "autoencoder" (Φ(x) = enc(x̃) − enc(x̃_eq), project(z) = dec(z)·σ + μ), "edmdc" (the RLDK form with
  a fixed dictionary ψ of one layer (W, b): ``activation`` "cos", ψ_j = cos(W_j·x̃ + b_j), random Fourier
  features; "gaussian", ψ_j = exp(−‖x̃ − W_j‖²/(2 b_j²)), radial basis functions; or "thinplate",
  ψ_j = r² ln r with r = ‖x̃ − W_j‖, thin-plate splines, b unused) or "linear"
  (Φ(x) = x: DMDc);
- x̃ = (x − μ)/σ with μ = ``norm_mean``, σ = ``norm_std``;
- dense layers in torch ``nn.Linear`` convention, y = W x + b with W of shape (out, in), the
  ``activation`` between layers and none after the last;
- the discrete lifted dynamics z⁺ = K z + B u + c with time step ``dt`` (c, the constant term, is
  zero for a model anchored where the data's mean input holds it; a model fitted in standardised
  coordinates, `koopfast.standardise`, generally has one);
- ``fixed`` (RLDK, optional): one dictionary layer f of the EDMDc kinds (``fixed_activation``, e.g. "cos":
  random Fourier features) after the learned observables, Φ(x) = [x − x_eq; ψ(x̃) − ψ(x̃_eq);
  f(x̃) − f(x̃_eq)]; its weights stay as drawn while ψ trains;
- ``members`` (RLDK): ψ is that many networks side by side. The file stores their layers as one
  dense MLP (the first layers stacked, later ones block-diagonal), so any reader can evaluate it;
  the Rust engine evaluates each member on its own, at M times one network's cost rather than M².
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from . import _core
from ._arguments import as_float_array, as_threads
from ._core import __version__
from ._io import atomic_write
from ._types import ArrayLike, PathLike, System
from .errors import FileFormatError
from .feedback import Controller, controller_from_file, controller_to_file
from .simulate import check_on_diverge, report_divergence

if TYPE_CHECKING:
    from .data import Dataset

FORMAT = "koopfast.model"
FORMAT_VERSION = 1
KINDS = ("rldk", "autoencoder", "edmdc", "linear")
DICTIONARIES = ("cos", "gaussian", "thinplate")
MAX_META_BYTES = 1 << 20  # a real model's metadata is a few kB; refuse to parse megabytes of JSON


# What the Rust engine evaluates between layers (tests/reference.py has numpy versions of each).
ACTIVATIONS = ("tanh", "relu", "selu", "elu", "identity")


@dataclass
class Prediction:
    """What `KoopmanModel.predict` returns."""

    states: np.ndarray  # (batch, n_steps + 1, n_states), NaN from a divergence on
    lifted: np.ndarray | None  # (batch, n_steps + 1, n_lifted) if asked for
    diverged: np.ndarray  # per trajectory, the first non-finite step, or -1
    dt: float

    @property
    def t(self) -> np.ndarray:
        """Times of the states (s)."""
        return np.arange(self.states.shape[1]) * self.dt


@dataclass(eq=False)
class KoopmanModel:
    """A learned lifted linear model z⁺ = K z + B u with its lifting (see the module docstring).

    Parameters
    ----------
    kind : {"rldk", "autoencoder", "edmdc", "linear"}
        The lifting's form.
    n_states, n_inputs : int
        Sizes of x and u.
    dt : float
        The time step of z⁺ = K z + B u.
    K, B : ndarray
        (n_lifted, n_lifted) and (n_lifted, n_inputs).
    x_eq, norm_mean, norm_std : ndarray
        The equilibrium and the normalisation x̃ = (x − μ)/σ, (n_states,) each.
    activation : str
        Between the encoder's layers (an EDMDc model: its dictionary's kind).
    encoder, decoder : list of (W, b)
        Dense layers, W of shape (out, in); the decoder only for an autoencoder.
    info : dict
        Free metadata (training records, the default's candidates).
    members : int
        Networks side by side in an RLDK's encoder.
    system : dict, optional
        The record of the system it was trained on.
    state_names, input_names : list of str
        Default x0, x1, … and u0, u1, ….
    fixed, fixed_activation
        An RLDK's fixed dictionary layer after its learned observables, and its kind.
    c : ndarray, optional
        (n_lifted,): the constant term of z⁺ = K z + B u + c (default zero).
    """

    kind: str
    n_states: int
    n_inputs: int
    dt: float
    K: np.ndarray
    B: np.ndarray
    x_eq: np.ndarray
    norm_mean: np.ndarray
    norm_std: np.ndarray
    activation: str = "identity"
    encoder: list = field(default_factory=list)
    decoder: list = field(default_factory=list)
    info: dict = field(default_factory=dict)
    members: int = 1
    # What the model was trained on: the system's record (`koopfast.systems.system_to_dict`, None if
    # unknown) and the names of the states and inputs.
    system: dict | None = None
    state_names: list[str] = field(default_factory=list)  # empty: x0, x1, …
    input_names: list[str] = field(default_factory=list)  # empty: u0, u1, …
    # RLDK: fixed features after the learned ones, [] or one (W, b) layer of a dictionary kind.
    fixed: list = field(default_factory=list)
    fixed_activation: str = "cos"
    c: np.ndarray = None  # type: ignore[assignment]  # None: zero, set by __post_init__

    def __post_init__(self) -> None:
        if self.c is None:
            self.c = np.zeros(np.shape(self.K)[0])
        self.state_names = list(self.state_names or [f"x{i}" for i in range(self.n_states)])
        self.input_names = list(self.input_names or [f"u{i}" for i in range(self.n_inputs)])

    def __getstate__(self) -> dict:
        """Copies and pickles leave out the cached engine model (`native` rebuilds it)."""
        return {k: v for k, v in self.__dict__.items() if k != "_native"}

    def check_plant(self, system: System) -> None:
        """Raise `InvalidInputError` if `system` is not the plant this model was trained on (its
        name or parameters differ) or does not have its state and input sizes."""
        from .systems import same_system

        if (system.n_states, system.n_inputs) != (self.n_states, self.n_inputs):
            raise _core.InvalidInputError(
                f"system: {system.name} has {system.n_states} states and {system.n_inputs} inputs, "
                f"the model {self.n_states} and {self.n_inputs}"
            )
        why = same_system(self.system, system)
        if why:
            raise _core.InvalidInputError(f"system: {why}")

    def to_statespace(self):
        """The lifted model as a discrete python-control `StateSpace` (dt = the model's step):
        z⁺ = K z + [B c] [u; 1], the constant term c as the column of one more input, named "1"
        and held at 1, with output y = x − x_eq = C z (RLDK and DMDc: the leading states of z). An
        autoencoder's decoder is not linear, so its output is all of z (C = I)."""
        import control

        p = self.n_lifted
        C = np.eye(p) if self.kind == "autoencoder" else np.eye(self.n_states, p)
        return control.ss(
            self.K,
            np.concatenate([self.B, self.c[:, None]], axis=1),
            C,
            np.zeros((C.shape[0], self.n_inputs + 1)),
            self.dt,
            inputs=[*self.input_names, "1"],
        )

    @property
    def n_lifted(self) -> int:
        return self.K.shape[0]

    def steady_input(self, x: ArrayLike) -> np.ndarray:
        """The input that holds the state `x` (n_states,) under the model's corrected one-step map
        (least squares where no input holds it exactly; for an autoencoder, in the lifted space):
        zero at x_eq for a model without a constant term, the input reference controllers default to.

        Parameters
        ----------
        x : array_like
            A state (n_states,).

        Returns
        -------
        ndarray
            (n_inputs,).
        """
        x = as_float_array("x", x, ndim=1)
        z = self.lift(x[None])[0]
        if self.kind == "autoencoder":
            residual, B = z - self.K @ z - self.c, self.B
        else:
            n = self.n_states
            residual, B = x - self.x_eq - self.K[:n] @ z - self.c[:n], self.B[:n]
        if not np.any(residual):
            return np.zeros(self.n_inputs)
        return np.linalg.lstsq(B, residual, rcond=None)[0]

    def member_layers(self) -> list[list[tuple[np.ndarray, np.ndarray]]]:
        """The encoder as a list of member networks (one unless an RLDK has several members)."""
        return split_blocks(self.encoder, self.members)

    def lift(self, x: ArrayLike, *, threads: int | None = None) -> np.ndarray:
        """Φ(x) for x of shape (batch, n_states); returns (batch, n_lifted). Runs in the Rust core,
        the same bits as the lifting inside every rollout."""
        return self.native().lift(as_float_array("x", x, ndim=2), as_threads(threads))

    def _fingerprint(self) -> tuple:
        """Identity, address, shape and sum of every array the engine copies: cheap next to a
        rebuild, and it changes with any assignment or in-place edit of them."""
        arrays = [self.K, self.B, self.c, self.x_eq, self.norm_mean, self.norm_std]
        arrays += [a for part in (self.encoder, self.decoder, self.fixed) for layer in part for a in layer]
        return (self.kind, self.activation, self.members, self.fixed_activation) + tuple(
            (id(a), np.asarray(a).__array_interface__["data"][0], np.shape(a), float(np.sum(a))) for a in arrays
        )

    def native(self) -> _core.NativeModel:
        """This model in the Rust engine (weights copied), built once and rebuilt only when the
        model's arrays change."""
        key = self._fingerprint()
        cached = self.__dict__.get("_native")
        if cached is not None and cached[0] == key:
            return cached[1]
        c = np.ascontiguousarray

        def layers(part):
            return [(c(w, dtype=np.float64), c(b, dtype=np.float64)) for w, b in part]

        native = _core.NativeModel(
            self.kind,
            c(self.K, dtype=np.float64),
            c(self.B, dtype=np.float64),
            np.ravel(self.x_eq).tolist(),
            np.ravel(self.norm_mean).tolist(),
            np.ravel(self.norm_std).tolist(),
            self.activation,
            [layers(member) for member in self.member_layers()] if self.encoder else [],
            layers(self.decoder),
            self.fixed_activation,
            layers(self.fixed),
            np.ravel(self.c).tolist(),
        )
        self.__dict__["_native"] = (key, native)
        return native

    def rollout(
        self, x0: ArrayLike, u: ArrayLike, correct: bool = True, *, threads: int | None = None, on_diverge: str = "warn"
    ) -> np.ndarray:
        """Predicted states (batch, n_steps + 1, n_states) from x0 (batch, n_states) under u
        (batch, n_steps, n_inputs): ``predict(...).states``."""
        return self.predict(x0, u, correct, threads=threads, on_diverge=on_diverge).states

    def predict(
        self,
        x0: ArrayLike,
        u: ArrayLike,
        correct: bool = True,
        *,
        lifted: bool = False,
        threads: int | None = None,
        on_diverge: str = "warn",
    ) -> Prediction:
        """Roll the model out from x0 (batch, n_states) under u (batch, n_steps, n_inputs).

        ``correct=True``: per-step correction, z ← K·Φ(x̂) + B·u, x̂ ← project(z) (re-lift every step);
        ``correct=False``: pure lifted propagation z ← K z + B u from z₀ = Φ(x₀).
        Runs in the Rust core (GIL released, `threads` cores). With ``lifted=True`` the result also
        holds the propagated lifted states. ``on_diverge`` as in `koopfast.simulate`: a diverged
        trajectory is NaN from that step on, and `Prediction.diverged` gives the step.
        """
        check_on_diverge(on_diverge)
        out = self.native().rollout(
            as_float_array("x0", x0), as_float_array("u", u), bool(correct), bool(lifted), as_threads(threads)
        )
        report_divergence(out.diverged, on_diverge)
        return Prediction(out.states, out.lifted, out.diverged, self.dt)

    # --- files -------------------------------------------------------------------------------
    def save(self, path: PathLike, controller: Controller | None = None) -> Path:
        """Write the model (.npz + JSON metadata, no pickle) atomically; the format is in docs/models.md.
        With `controller` (designed for this model: an `LQRController` or any other kind), it is
        saved too and `load_controller` reads it back."""
        arrays = {
            "K": self.K,
            "B": self.B,
            "c": self.c,
            "x_eq": self.x_eq,
            "norm_mean": self.norm_mean,
            "norm_std": self.norm_std,
        }
        controller_meta = None
        if controller is not None:
            controller_arrays, controller_meta = controller_to_file(controller)
            controller.law(self)  # refuses one designed for another model
            arrays.update(controller_arrays)
        layers: dict[str, list[dict]] = {}
        for part in ("encoder", "decoder", "fixed"):
            layers[part] = []
            for i, (w, b) in enumerate(getattr(self, part)):
                arrays[f"{part}.{i}.weight"], arrays[f"{part}.{i}.bias"] = w, b
                layers[part].append(
                    {"weight": f"{part}.{i}.weight", "bias": f"{part}.{i}.bias", "shape": list(w.shape)}
                )
        meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "koopfast_version": __version__,
            "kind": self.kind,
            "n_states": self.n_states,
            "n_inputs": self.n_inputs,
            "n_lifted": self.n_lifted,
            "dt": self.dt,
            "activation": self.activation,
            "layers": layers,
            "members": self.members,
            "fixed_activation": self.fixed_activation,
            "info": self.info,
            "system": self.system,
            "state_names": self.state_names,
            "input_names": self.input_names,
            "controller": controller_meta,
        }
        arrays["meta"] = np.array(json.dumps(meta))
        return atomic_write(path, lambda f: np.savez(f, **arrays))  # type: ignore[arg-type]


def require_koopman_model(model, purpose: str) -> None:
    """Refuse, naming the argument, a `model` that is not a `KoopmanModel`: a numpy `EDMDcModel`
    (EDMDc on monomials or a Python dictionary) predicts, but has no Rust engine for `purpose`."""
    if not isinstance(model, KoopmanModel):
        raise _core.InvalidInputError(
            f"model: {purpose} needs a KoopmanModel (a trained model, or fit_baseline's 'dmdc', 'fourier' or "
            f"'rbf'), got {type(model).__name__}, which predicts in numpy only"
        )


def load(path: PathLike) -> KoopmanModel:
    """Read a model file written by `KoopmanModel.save`.

    Parameters
    ----------
    path : path
        The .npz file.

    Returns
    -------
    KoopmanModel

    Raises
    ------
    FileNotFoundError
        For a missing file.
    FileFormatError
        For a truncated, corrupt, foreign or wrong-version one.
    """
    return _read(path)[0]


def load_controller(path: PathLike) -> Controller | None:
    """The controller saved with the model at `path` (`save(path, controller=...)`), designed for
    that model (``controller.model``), or None if the file holds none.

    Parameters
    ----------
    path : path
        The .npz file.

    Returns
    -------
    Controller or None

    Raises
    ------
    FileNotFoundError, FileFormatError
        As `load`.
    """
    return _read(path)[1]


def _read(path: PathLike) -> tuple[KoopmanModel, Controller | None]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model file not found: {path}")
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            if "meta" not in z.files:
                raise FileFormatError(f"{path}: not a koopfast model (no 'meta' member)")
            meta_size = z.zip.getinfo("meta.npy").file_size
            if meta_size > MAX_META_BYTES:
                raise FileFormatError(f"{path}: metadata of {meta_size} bytes exceeds the {MAX_META_BYTES}-byte limit")
            meta = json.loads(str(z["meta"][()]))
            if not isinstance(meta, dict) or meta.get("format") != FORMAT:
                raise FileFormatError(f"{path}: not a koopfast model file")
            if meta.get("format_version") != FORMAT_VERSION:
                raise FileFormatError(
                    f"{path}: model format version {meta.get('format_version')!r}, this koopfast reads {FORMAT_VERSION}"
                )
            arrays = {k: z[k] for k in z.files if k != "meta"}
        # Finite float64 only; a saved controller's bounds may be infinite (unbounded), never NaN.
        foreign = sorted(
            k
            for k, v in arrays.items()
            if not (
                isinstance(v, np.ndarray)
                and v.dtype == np.float64
                and np.all(np.isfinite(v) | (k.startswith("controller.") & ~np.isnan(v)))
            )
        )
        if foreign:
            raise FileFormatError(f"{path}: members {foreign} are not finite float64 arrays")
    except FileFormatError:
        raise
    except Exception as exc:  # noqa: BLE001
        # A damaged archive surfaces as many exception types (zipfile, zlib, numpy's header parser,
        # NotImplementedError for a mangled zip version, MemoryError for a mangled size): all mean corrupt.
        raise FileFormatError(f"{path}: unreadable or corrupt model file ({exc})") from None
    try:
        kind, n, m = meta["kind"], int(meta["n_states"]), int(meta["n_inputs"])
        if kind not in KINDS:
            raise ValueError(f"unknown kind {kind!r}")
        if meta["activation"] not in (DICTIONARIES if kind == "edmdc" else ACTIVATIONS):
            raise ValueError(f"unknown activation {meta['activation']!r}")
        parts = {
            part: [(arrays[layer["weight"]], arrays[layer["bias"]]) for layer in meta["layers"].get(part, [])]
            for part in ("encoder", "decoder", "fixed")
        }
        model = KoopmanModel(
            kind,
            n,
            m,
            float(meta["dt"]),
            arrays["K"],
            arrays["B"],
            arrays["x_eq"],
            arrays["norm_mean"],
            arrays["norm_std"],
            meta["activation"],
            parts["encoder"],
            parts["decoder"],
            meta.get("info", {}),
            int(meta.get("members", 1)),
            meta.get("system"),
            meta.get("state_names") or [],
            meta.get("input_names") or [],
            parts["fixed"],
            meta.get("fixed_activation", "cos"),
            # Absent from the files of models without a constant term.
            arrays["c"] if "c" in arrays else np.zeros(len(arrays["K"])),
        )
        _check_shapes(model, meta)
        split_blocks(model.encoder, model.members)
        if len(model.state_names) != n or len(model.input_names) != m:
            raise ValueError(f"state_names/input_names: expected {n} and {m} names")
        controller = None if meta.get("controller") is None else controller_from_file(model, arrays, meta["controller"])
    except (KeyError, ValueError, TypeError, IndexError, _core.InvalidInputError) as exc:
        raise FileFormatError(f"{path}: inconsistent model file ({exc})") from None
    return model, controller


def describe_data(dataset: Dataset) -> dict:
    """What a model records of the data it was fitted on: the system's record and the names."""
    from .systems import system_to_dict

    return {
        "system": system_to_dict(dataset.system),
        "state_names": list(dataset.state_names),
        "input_names": list(dataset.input_names),
    }


def split_blocks(layers: list, members: int) -> list[list[tuple[np.ndarray, np.ndarray]]]:
    """Split one dense MLP whose first layer stacks `members` networks' first layers and whose later
    layers are block-diagonal into those networks' layers (copies). ValueError if the layers do not
    have that structure (widths not divisible, or non-zero weights between blocks)."""
    if isinstance(members, bool) or not isinstance(members, int) or members < 1:
        raise ValueError(f"members: expected an integer >= 1, got {members!r}")
    if members == 1:
        return [list(layers)]
    nets: list[list] = [[] for _ in range(members)]
    for j, (w, b) in enumerate(layers):
        n_out, n_in = w.shape
        if n_out % members or (j > 0 and n_in % members):
            raise ValueError(f"members: layer {j} of shape {w.shape} does not split into {members} members")
        ro, ri = n_out // members, (n_in if j == 0 else n_in // members)
        off_block = w.copy()
        for i in range(members):
            cols = slice(0, n_in) if j == 0 else slice(i * ri, (i + 1) * ri)
            nets[i].append((w[i * ro : (i + 1) * ro, cols].copy(), b[i * ro : (i + 1) * ro].copy()))
            off_block[i * ro : (i + 1) * ro, cols] = 0.0
        if np.any(off_block):
            raise ValueError(f"members: layer {j} has weights between the {members} members' blocks")
    return nets


def _check_shapes(model: KoopmanModel, meta: dict) -> None:
    n, m, p = model.n_states, model.n_inputs, int(meta["n_lifted"])
    expect = {"K": (p, p), "B": (p, m), "c": (p,), "x_eq": (n,), "norm_mean": (n,), "norm_std": (n,)}
    for name, shape in expect.items():
        arr = getattr(model, name)
        if arr.shape != shape or arr.dtype != np.float64 or not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} has shape {arr.shape} and dtype {arr.dtype}, expected finite float64 {shape}")
    for part in ("encoder", "decoder", "fixed"):
        for i, ((w, b), spec) in enumerate(zip(getattr(model, part), meta["layers"].get(part, []))):
            if list(w.shape) != spec["shape"] or b.shape != (w.shape[0],) or w.dtype != np.float64:
                raise ValueError(f"{part}.{i}: weight {w.shape}, bias {b.shape}, expected {spec['shape']}")
    if model.kind == "edmdc" and (len(model.encoder) != 1 or model.members != 1):
        raise ValueError("an EDMDc dictionary is one layer")
    if model.fixed and (model.kind != "rldk" or len(model.fixed) != 1 or model.fixed[0][0].shape[1] != n):
        raise ValueError("fixed features are one dictionary layer of n_states inputs, in an RLDK model")
    if model.fixed_activation not in DICTIONARIES:
        raise ValueError(f"unknown fixed_activation {model.fixed_activation!r}")
    if model.kind in ("rldk", "autoencoder", "edmdc"):
        enc = model.encoder
        if (
            not enc
            or enc[0][0].shape[1] != n
            or any(enc[i + 1][0].shape[1] != enc[i][0].shape[0] for i in range(len(enc) - 1))
        ):
            raise ValueError("encoder layer sizes do not chain")
        out = enc[-1][0].shape[0] + sum(w.shape[0] for w, _ in model.fixed)
        if (model.kind in ("rldk", "edmdc") and n + out != p) or (model.kind == "autoencoder" and out != p):
            raise ValueError(f"encoder output {out} does not match n_lifted {p}")
    if model.kind == "autoencoder":
        dec = model.decoder
        if not dec or dec[0][0].shape[1] != p or dec[-1][0].shape[0] != n:
            raise ValueError("decoder does not map n_lifted to n_states")
    if model.kind == "linear" and p != n:
        raise ValueError("a linear model has n_lifted = n_states")
