"""Baselines fitted by least squares: DMDc on the state, the floor the authors' code sits on; EDMDc on
the random dictionaries users pick instead of a learned lifting (random Fourier features, Gaussian
RBFs: `fit_edmdc_features`, `KoopmanModel`s the Rust engine runs, and `tune_edmdc_features`, which
chooses their hyper-parameters on validation data); and numpy EDMDc on a polynomial or a given
dictionary — with `pendulum_dictionary`, the pendulum's exact model structure, the noise floor of a dataset."""

from __future__ import annotations

import copy
import itertools

import numpy as np

from ._arguments import as_threads
from ._types import ArrayLike, Dictionary
from .data import Dataset
from .errors import InvalidInputError
from .koopman_model import KoopmanModel, describe_data
from .validation import VALIDATION_STEPS, validation_windows, window_rmse


def fit_dmdc(dataset: Dataset, ridge: float = 0.0) -> KoopmanModel:
    """DMD with control: x_{k+1} ≈ A x_k + B u_k over every one-step pair of `dataset`."""
    n, m = dataset.n_states, dataset.n_inputs
    x, u, target = dataset.pairs()
    w = np.concatenate([x, u], axis=1)
    gram = w.T @ w / len(w) + ridge * np.eye(n + m)
    theta = np.linalg.solve(gram, w.T @ target / len(w))
    return KoopmanModel(
        "linear",
        n,
        m,
        dataset.dt,
        theta.T[:, :n].copy(),
        theta.T[:, n:].copy(),
        np.zeros(n),
        np.zeros(n),
        np.ones(n),
        info={"fit": "dmdc", "ridge": ridge},
        **describe_data(dataset),
    )


class EDMDcModel:
    """EDMD with control on a fixed dictionary: Φ(x) = [x − x_eq; monomials of x̃ of degree
    2..`degree`, minus their value at x_eq], x̃ = (x − x_eq)/scale; or, with `dictionary` (a
    function of x of shape (..., n) to (..., k)), Φ(x) = [x − x_eq; dictionary(x) − dictionary(x_eq)].
    K, B by ridge least squares.

    A numpy model (the dictionary is not an MLP, so it has no model file and no Rust path); it
    offers the same `rollout(x0, u, correct=...)` as `KoopmanModel`, with re-lifting as an option.
    """

    kind = "edmdc"

    def __init__(self, degree: int, x_eq: np.ndarray, scale: np.ndarray, dt: float, K=None, B=None, dictionary=None):
        self.degree, self.x_eq, self.scale, self.dt = degree, np.asarray(x_eq, float), np.asarray(scale, float), dt
        self.n_states = len(self.x_eq)
        self.dictionary = dictionary
        self.powers = (
            []
            if dictionary
            else [p for p in itertools.product(range(degree + 1), repeat=self.n_states) if 2 <= sum(p) <= degree]
        )
        self.K, self.B = K, B

    @property
    def n_inputs(self) -> int:
        return self.B.shape[1]

    @property
    def n_lifted(self) -> int:
        return self.K.shape[0]

    @property
    def norm_std(self) -> np.ndarray:
        """The training data's per-state σ, as `KoopmanModel.norm_std`."""
        return self.scale

    def lift(self, x: np.ndarray) -> np.ndarray:
        e = x - self.x_eq
        if self.dictionary:
            return np.concatenate([e, self.dictionary(x) - self.dictionary(self.x_eq)], axis=-1)
        if not self.powers:
            return e
        # Each state's powers 0..degree once, by repeated products (several times cheaper than pow),
        # then every monomial as the product of its factors (zero at x_eq: degree >= 2).
        xt = (e / self.scale)[..., None]
        table = np.cumprod(np.concatenate([np.ones_like(xt), np.repeat(xt, self.degree, -1)], -1), -1)
        monomials = np.prod(table[..., np.arange(self.n_states), np.array(self.powers)], axis=-1)
        return np.concatenate([e, monomials], axis=-1)

    def project(self, z: np.ndarray) -> np.ndarray:
        return z[..., : self.n_states] + self.x_eq

    def rollout(self, x0: ArrayLike, u: ArrayLike, correct: bool = True, **_ignored) -> np.ndarray:
        x0, u = np.asarray(x0, float), np.asarray(u, float)
        xs = np.empty((len(x0), u.shape[1] + 1, self.n_states))
        xs[:, 0] = x0
        z = self.lift(x0)
        # A corrected rollout re-lifts from the state rows alone; the other rows need not be computed.
        K, B = (self.K[: self.n_states], self.B[: self.n_states]) if correct else (self.K, self.B)
        with np.errstate(over="ignore", invalid="ignore"):
            for k in range(u.shape[1]):
                z = z @ K.T + u[:, k] @ B.T
                xs[:, k + 1] = self.project(z)
                if correct:
                    z = self.lift(xs[:, k + 1])
        return xs


def pendulum_dictionary(x: np.ndarray) -> np.ndarray:
    """[sin θ, cos θ − 1, θ̇ sin θ, θ̇ cos θ]: with θ, θ̇ and u, the pendulum's RK4 step at dt = 0.01
    is linear in these to within ~4e-7 per step (rms over the paper's data), so a least-squares fit on them has
    next to no approximation error: what it misses at 10 s is the noise of the data it was fitted on."""
    theta, omega = x[..., 0], x[..., 1]
    s, c = np.sin(theta), np.cos(theta)
    return np.stack([s, c - 1.0, omega * s, omega * c], axis=-1)


def fit_edmdc(
    dataset: Dataset,
    degree: int = 3,
    ridge: float = 1e-8,
    x_eq: ArrayLike | None = None,
    dictionary: Dictionary | None = None,
) -> EDMDcModel:
    """EDMDc over every one-step pair of `dataset` (float64), with monomials up to `degree`, or with
    the observables `dictionary(x)` (e.g. `pendulum_dictionary`) in their place."""
    n = dataset.n_states
    x_eq = np.zeros(n) if x_eq is None else np.asarray(x_eq, float)
    scale = dataset.x_flat.std(axis=0)
    model = EDMDcModel(degree, x_eq, np.where(scale > 0, scale, 1.0), dataset.dt, dictionary=dictionary)
    s, k = dataset.pair_indices()
    lifted = model.lift(dataset.x_flat)  # each state once, though most start one pair and end another
    z, z_next = lifted[s], lifted[s + 1]
    w = np.concatenate([z, dataset.u_flat[k]], axis=1)
    gram = w.T @ w / len(w)
    gram += ridge * np.trace(gram) / len(gram) * np.eye(len(gram))
    theta = np.linalg.solve(gram, w.T @ z_next / len(w))
    p = z.shape[1]
    model.K, model.B = theta.T[:, :p].copy(), theta.T[:, p:].copy()
    return model


FEATURES = ("fourier", "rbf", "thinplate")
# The model file's name of each dictionary.
DICTIONARY_OF = {"fourier": "cos", "rbf": "gaussian", "thinplate": "thinplate"}


def fourier_layer(n_states: int, n_features: int, length_scale: float, rng: np.random.Generator) -> tuple:
    """(W, b) of random Fourier features cos(w·x̃ + b), w ~ N(0, I/ℓ²), b ~ U[0, 2π): features of a
    Gaussian kernel of width ℓ (Rahimi & Recht 2007), in standardised state units."""
    return rng.normal(0.0, 1.0 / length_scale, (n_features, n_states)), rng.uniform(0.0, 2 * np.pi, n_features)


def _dictionary_layer(dataset: Dataset, features: str, n_features: int, length_scale: float, rng) -> tuple:
    """The (W, b) layer of a `KoopmanModel` "edmdc" dictionary, in standardised state units."""
    n = dataset.n_states
    if features == "fourier":
        return fourier_layer(n, n_features, length_scale, rng)
    x = dataset.x_flat
    std = x.std(axis=0)
    standard = (x - x.mean(axis=0)) / np.where(std > 0, std, 1.0)
    if features == "thinplate":
        # Centres uniform in the data's box (Korda & Mezić 2018 draw theirs uniform in the state box).
        centres = rng.uniform(standard.min(axis=0), standard.max(axis=0), (n_features, n))
        return centres, np.zeros(n_features)
    chosen = rng.choice(len(x), n_features, replace=len(x) < n_features)
    return standard[chosen], np.full(n_features, float(length_scale))


def fit_edmdc_features(
    dataset: Dataset,
    features: str = "fourier",
    n_features: int = 100,
    length_scale: float = 1.0,
    ridge: float = 1e-8,
    seed: int = 0,
    x_eq: ArrayLike | None = None,
    threads: int | None = None,
) -> KoopmanModel:
    """EDMDc on a random dictionary of the standardised state x̃ = (x − μ)/σ (μ, σ of `dataset`), as a
    `KoopmanModel` of kind "edmdc", so its rollouts, lifted propagation and LQR run in the Rust engine.

    Φ(x) = [x − x_eq; ψ(x̃) − ψ(x̃_eq)], u entering linearly, with ψ

    - ``features="fourier"``: random Fourier features ψ_j = cos(w_j·x̃ + b_j), w_j ~ N(0, I/ℓ²),
      b_j ~ U[0, 2π);
    - ``features="rbf"``: Gaussian radial basis functions ψ_j = exp(−‖x̃ − c_j‖²/(2ℓ²)) centred on
      `n_features` training states drawn at random;
    - ``features="thinplate"``: thin-plate splines ψ_j = r_j² ln r_j, r_j = ‖x̃ − c_j‖, centred
      uniformly in the training states' box (the lifting of Korda & Mezić 2018; no length scale),

    ℓ = `length_scale`, drawn from `seed`. [K B] by ridge least squares over every one-step pair
    (`ridge` relative to the Gram matrix's mean diagonal), accumulated over chunks of trajectories.
    """
    model = dictionary_model(dataset, features, n_features, length_scale, seed, x_eq)
    solve_normal_equations(model, *normal_equations(model, dataset, threads), ridge)
    return model


def dictionary_model(dataset: Dataset, features, n_features, length_scale, seed, x_eq) -> KoopmanModel:
    """The "edmdc" `KoopmanModel` of `fit_edmdc_features`' arguments with its dictionary drawn and
    K = I, B = 0, to be solved for (`normal_equations`, `solve_normal_equations`)."""
    if features not in FEATURES:
        raise InvalidInputError(f"features: expected one of {FEATURES}, got {features!r}")
    if isinstance(n_features, bool) or not isinstance(n_features, (int, np.integer)) or n_features < 1:
        raise InvalidInputError(f"n_features: expected an integer >= 1, got {n_features!r}")
    if not (np.isfinite(length_scale) and length_scale > 0):
        raise InvalidInputError(f"length_scale: expected a number > 0, got {length_scale!r}")
    n, m = dataset.n_states, dataset.n_inputs
    std = dataset.x_flat.std(axis=0)
    layer = _dictionary_layer(dataset, features, int(n_features), float(length_scale), np.random.default_rng(seed))
    p = n + int(n_features)
    model = KoopmanModel(
        "edmdc",
        n,
        m,
        dataset.dt,
        np.eye(p),
        np.zeros((p, m)),
        np.zeros(n) if x_eq is None else np.asarray(x_eq, float),
        dataset.x_flat.mean(axis=0),
        np.where(std > 0, std, 1.0),
        DICTIONARY_OF[features],
        [layer],
        info={
            "fit": "edmdc",
            "features": features,
            "n_features": int(n_features),
            "length_scale": length_scale,
            "seed": seed,
        },
        **describe_data(dataset),
    )
    return model


def normal_equations(model: KoopmanModel, dataset: Dataset, threads: int | None) -> tuple[np.ndarray, np.ndarray]:
    """E[w wᵀ] and E[w Φ(x⁺)ᵀ] over the one-step pairs of `dataset`, w = [Φ(x); u], in chunks.

    Without copying the pairs: the products run over a chunk's contiguous lifted states Z, and the
    terms that are not pairs (each trajectory's last state, and a last state beside the next
    trajectory's first) are subtracted; the inputs sit in an array aligned with Z, zero at last states.
    """
    p, m = model.n_lifted, model.n_inputs
    gram, cross = np.zeros((p + m, p + m)), np.zeros((p + m, p))
    native, chunk = model.native(), max(1, 50_000 // (int(dataset.lengths.mean()) + 1))
    for start in range(0, len(dataset), chunk):
        part = dataset.subset(np.arange(start, min(start + chunk, len(dataset))))
        z = native.lift(part.x_flat, as_threads(threads))
        s, k = part.pair_indices()
        last = np.cumsum(part.lengths + 1) - 1
        u = np.zeros((len(z), m))
        u[s] = part.u_flat[k]
        z_last = z[last]
        gram[:p, :p] += z.T @ z - z_last.T @ z_last
        gram[:p, p:] += z.T @ u
        gram[p:, p:] += u.T @ u
        cross[:p] += z[:-1].T @ z[1:] - z_last[:-1].T @ z[last[:-1] + 1]
        cross[p:] += u[:-1].T @ z[1:]
    gram[p:, :p] = gram[:p, p:].T
    pairs = int(dataset.lengths.sum())
    return gram / pairs, cross / pairs


def regularised(gram: np.ndarray, ridge: float) -> np.ndarray:
    """`gram` with a ridge relative to its mean diagonal."""
    return gram + ridge * np.trace(gram) / len(gram) * np.eye(len(gram))


def solve_normal_equations(model: KoopmanModel, gram: np.ndarray, cross: np.ndarray, ridge: float) -> None:
    """Set K, B from the normal equations (`normal_equations`) with `ridge` (`regularised`)."""
    p = model.n_lifted
    theta = np.linalg.solve(regularised(gram, ridge), cross)
    model.K, model.B = theta.T[:, :p].copy(), theta.T[:, p:].copy()
    model.info["ridge"] = ridge


def validation_error(
    model: KoopmanModel,
    validation: Dataset,
    count: int = 400,
    threads: int | None = None,
    steps: int | None = VALIDATION_STEPS,
) -> float:
    """The validation score RLDK's training uses (`koopfast.validation`): the RMSE of corrected
    rollouts of `steps` steps from every 5th state of `count` trajectories spread through `validation`
    (cut to the shortest; None: whole trajectories from their first states), each state scaled by
    the model's σ; inf if a rollout diverged."""
    return window_rmse(model, *validation_windows(validation, count, steps=steps), threads)


def tune_edmdc_features(
    train: Dataset,
    validation: Dataset,
    features: str = "fourier",
    n_features: tuple[int, ...] = (50, 100, 200),
    length_scales: tuple[float, ...] = (0.5, 1.0, 2.0),
    ridges: tuple[float, ...] = (1e-8, 1e-5),
    seed: int = 0,
    threads: int | None = None,
    steps: int | None = VALIDATION_STEPS,
) -> tuple[KoopmanModel, list[dict]]:
    """`fit_edmdc_features` over the grid n_features × length_scales × ridges, each scored by
    `validation_error` on `validation` (rollouts of `steps` steps; None: whole trajectories);
    returns the best model and one row per configuration."""
    rows, best = [], None
    for size in n_features:
        for scale in length_scales:
            model = dictionary_model(train, features, size, scale, seed, None)
            gram, cross = normal_equations(model, train, threads)
            for ridge in ridges:
                solve_normal_equations(model, gram, cross, ridge)
                score = validation_error(model, validation, threads=threads, steps=steps)
                rows.append({"n_features": size, "length_scale": scale, "ridge": ridge, "validation_rmse": score})
                if best is None or score < best[0]:
                    best = (score, copy.deepcopy(model))
    assert best is not None  # the grid is not empty
    best[1].info["validation_rmse"] = best[0]
    return best[1], rows


# Least-squares baselines by kind, with the keywords each takes beside the data: the one registry
# the CLI, the sweeps and the study fit them through.
BASELINES = {
    "dmdc": ("ridge",),
    "edmdc": ("degree", "dictionary", "ridge"),
    "fourier": ("n_features", "length_scale", "ridge", "seed"),
    "rbf": ("n_features", "length_scale", "ridge", "seed"),
    "thinplate": ("n_features", "ridge", "seed"),
}


def fit_baseline(kind: str, train: Dataset, *, threads: int | None = None, **fields) -> KoopmanModel | EDMDcModel:
    """The least-squares model of `kind` (a key of `BASELINES`) on `train`, with its `fields`:
    `fit_dmdc`, `fit_edmdc` or `fit_edmdc_features`. `InvalidInputError` names a field the kind
    does not take."""
    if kind not in BASELINES:
        raise InvalidInputError(f"kind: expected one of {sorted(BASELINES)}, got {kind!r}")
    extra = set(fields) - set(BASELINES[kind])
    if extra:
        raise InvalidInputError(f"{kind}: takes only {BASELINES[kind]}, got {sorted(extra)}")
    if kind == "dmdc":
        return fit_dmdc(train, **fields)
    if kind == "edmdc":
        return fit_edmdc(train, **fields)
    return fit_edmdc_features(train, kind, **fields, threads=threads)
