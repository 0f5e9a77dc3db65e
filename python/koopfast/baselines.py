"""Baselines fitted by least squares: DMDc on the state, the floor the authors' code sits on; EDMDc on
the random dictionaries users pick instead of a learned lifting (random Fourier features, Gaussian
RBFs: `fit_edmdc_features`, `KoopmanModel`s the Rust engine runs, and `tune_edmdc_features`, which
chooses their hyper-parameters on validation data); and numpy EDMDc on a polynomial or a given
dictionary — with `pendulum_dictionary`, the pendulum's exact model structure, the noise floor of a dataset."""

from __future__ import annotations

import copy
import itertools
from typing import NamedTuple

import numpy as np

from ._arguments import as_threads
from ._types import ArrayLike, Dictionary
from .data import Dataset
from .errors import InvalidInputError
from .koopman_model import KoopmanModel, describe_data
from .standardise import Standardisation, channel_scale, default_anchor
from .validation import VALIDATION_STEPS, validation_windows, window_rmse


def fit_dmdc(dataset: Dataset, ridge: float = 0.0) -> KoopmanModel:
    """DMD with control: x̃_{k+1} ≈ A x̃_k + B ũ_k over every one-step pair of `dataset`, in its
    standardised coordinates (`koopfast.standardise`; `ridge` there), so in the user's units
    x_{k+1} ≈ A x_k + B u_k + c."""
    frame = Standardisation.of(dataset)
    n, m = dataset.n_states, dataset.n_inputs
    x, u, target = frame.dataset(dataset).pairs()
    moments = pair_moments(np.concatenate([x, u], axis=1), target)
    theta, c = affine_solution(moments, moments.gram + ridge * np.eye(n + m))
    model = KoopmanModel(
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
        c=c,
        **describe_data(dataset),
    )
    return frame.to_user(model)


class Moments(NamedTuple):
    """The moments of a least-squares fit z⁺ ≈ θᵀ w + c over one-step pairs: the centred
    covariances E[(w − w̄)(w − w̄)ᵀ] (`gram`) and E[(w − w̄)(z⁺ − z̄⁺)ᵀ] (`cross`) and the means w̄
    (`w_mean`), z̄⁺ (`next_mean`). Centring frees the intercept c: the fit does not depend on
    where the lifting or the units put their origin."""

    gram: np.ndarray
    cross: np.ndarray
    w_mean: np.ndarray
    next_mean: np.ndarray


def pair_moments(w: np.ndarray, target: np.ndarray) -> Moments:
    """The `Moments` of regressors `w` (pairs × k) and targets `target` (pairs × p)."""
    w_mean, next_mean = w.mean(axis=0), target.mean(axis=0)
    wc = w - w_mean
    return Moments(wc.T @ wc / len(w), wc.T @ (target - next_mean) / len(w), w_mean, next_mean)


def affine_solution(moments: Moments, gram: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """θ and c of the fit z⁺ ≈ θᵀ w + c from `moments`, with `gram` (its covariance, regularised
    as the caller chooses) in place of ``moments.gram``."""
    theta = solve_gram(gram, moments.cross)
    return theta, moments.next_mean - theta.T @ moments.w_mean


def solve_gram(gram: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """The solution of the normal equations gram θ = rhs; the minimum-norm least-squares one
    where `gram` is singular (a constant channel, fitted without a ridge)."""
    try:
        theta = np.linalg.solve(gram, rhs)
    except np.linalg.LinAlgError:
        theta = None
    if theta is None or not np.all(np.isfinite(theta)):
        theta = np.linalg.lstsq(gram, rhs, rcond=None)[0]
    return theta


class EDMDcModel:
    """EDMD with control on a fixed dictionary: Φ(x) = [x − x_eq; monomials of x̃ of degree
    2..`degree`, minus their value at x_eq], x̃ = (x − centre)/scale (the training data's mean
    and σ); or, with `dictionary` (a
    function of x of shape (..., n) to (..., k)), Φ(x) = [x − x_eq; dictionary(x) − dictionary(x_eq)].
    z⁺ = K z + B u + c, fitted by ridge least squares in standardised coordinates.

    A numpy model (the dictionary is not an MLP, so it has no model file and no Rust path); it
    offers the same `rollout(x0, u, correct=...)` as `KoopmanModel`, with re-lifting as an option.
    """

    kind = "edmdc"

    def __init__(
        self, degree: int, x_eq: np.ndarray, scale: np.ndarray, dt: float, K=None, B=None, dictionary=None, centre=None
    ):
        self.degree, self.x_eq, self.scale, self.dt = degree, np.asarray(x_eq, float), np.asarray(scale, float), dt
        # The monomials' variable is x̃ = (x − centre)/scale: the data's mean keeps it of order one
        # whatever the units' offset.
        self.centre = self.x_eq if centre is None else np.asarray(centre, float)
        self.n_states = len(self.x_eq)
        self.dictionary = dictionary
        self.powers = (
            []
            if dictionary
            else [p for p in itertools.product(range(degree + 1), repeat=self.n_states) if 2 <= sum(p) <= degree]
        )
        self.K, self.B = K, B
        self.c = np.zeros(0 if K is None else len(K))  # the constant term of z⁺ = K z + B u + c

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
        return np.concatenate([e, self._monomials(x) - self._monomials(self.x_eq)], axis=-1)

    def _monomials(self, x: np.ndarray) -> np.ndarray:
        # Each state's powers 0..degree once, by repeated products (several times cheaper than pow),
        # then every monomial as the product of its factors.
        xt = ((x - self.centre) / self.scale)[..., None]
        table = np.cumprod(np.concatenate([np.ones_like(xt), np.repeat(xt, self.degree, -1)], -1), -1)
        return np.prod(table[..., np.arange(self.n_states), np.array(self.powers)], axis=-1)

    def project(self, z: np.ndarray) -> np.ndarray:
        return z[..., : self.n_states] + self.x_eq

    def rollout(self, x0: ArrayLike, u: ArrayLike, correct: bool = True, **_ignored) -> np.ndarray:
        x0, u = np.asarray(x0, float), np.asarray(u, float)
        xs = np.empty((len(x0), u.shape[1] + 1, self.n_states))
        xs[:, 0] = x0
        z = self.lift(x0)
        # A corrected rollout re-lifts from the state rows alone; the other rows need not be computed.
        rows = self.n_states if correct else self.n_lifted
        K, B, c = self.K[:rows], self.B[:rows], self.c[:rows]
        with np.errstate(over="ignore", invalid="ignore"):
            for k in range(u.shape[1]):
                z = z @ K.T + u[:, k] @ B.T + c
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
    x_eq = default_anchor(dataset.x_flat) if x_eq is None else np.asarray(x_eq, float)
    scale = dataset.x_flat.std(axis=0)
    model = EDMDcModel(
        degree, x_eq, np.where(scale > 0, scale, 1.0), dataset.dt, dictionary=dictionary, centre=dataset.x_flat.mean(0)
    )
    s, k = dataset.pair_indices()
    lifted = model.lift(dataset.x_flat)  # each state once, though most start one pair and end another
    # The regression in standardised coordinates, as `fit_edmdc_features`': the state rows scaled
    # by the states' σ, the inputs by theirs (`koopfast.standardise`), every regressor centred
    # (`pair_moments`), then mapped back, so units do not matter.
    d = np.ones(lifted.shape[1])
    d[:n] = channel_scale(dataset.x_flat)[1]
    u_scale = channel_scale(dataset.u_flat)[1]
    zt = lifted / d
    moments = pair_moments(np.concatenate([zt[s], dataset.u_flat[k] / u_scale], axis=1), zt[s + 1])
    theta, ct = affine_solution(moments, regularised(moments.gram, ridge))
    p = lifted.shape[1]
    model.K = d[:, None] * theta.T[:, :p] / d[None, :]
    model.B = d[:, None] * theta.T[:, p:] / u_scale[None, :]
    model.c = d * ct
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
    frame = Standardisation.of(dataset, x_eq)
    framed = frame.dataset(dataset)
    model = dictionary_model(framed, features, n_features, length_scale, seed, frame.x_eq)
    solve_normal_equations(model, normal_equations(model, framed, threads), ridge)
    return frame.to_user(model, data=dataset)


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


def normal_equations(model: KoopmanModel, dataset: Dataset, threads: int | None) -> Moments:
    """The `Moments` of w = [Φ(x); u] and Φ(x⁺) over the one-step pairs of `dataset`, in chunks.

    Without copying the pairs: the products run over a chunk's contiguous lifted states Z, and the
    terms that are not pairs (each trajectory's last state, and a last state beside the next
    trajectory's first) are subtracted; the inputs sit in an array aligned with Z, zero at last states.
    """
    p, m = model.n_lifted, model.n_inputs
    gram, cross = np.zeros((p + m, p + m)), np.zeros((p + m, p))
    w_sum, next_sum = np.zeros(p + m), np.zeros(p)
    # The products are of z − shift, u − u_shift (the first chunk's means), so that centring them
    # at the end does not cancel digits where the lifting sits far from zero (shifted-data moments).
    shift, u_shift = None, np.zeros(m)
    native, chunk = model.native(), max(1, 50_000 // (int(dataset.lengths.mean()) + 1))
    for start in range(0, len(dataset), chunk):
        part = dataset.subset(np.arange(start, min(start + chunk, len(dataset))))
        z = native.lift(part.x_flat, as_threads(threads))
        if shift is None:
            shift = z.mean(axis=0)
            u_shift = part.u_flat.mean(axis=0) if len(part.u_flat) else u_shift
        z -= shift
        s, k = part.pair_indices()
        last = np.cumsum(part.lengths + 1) - 1
        first = np.concatenate([[0], last[:-1] + 1])
        u = np.zeros((len(z), m))
        u[s] = part.u_flat[k] - u_shift
        z_last = z[last]
        gram[:p, :p] += z.T @ z - z_last.T @ z_last
        gram[:p, p:] += z.T @ u
        gram[p:, p:] += u.T @ u
        cross[:p] += z[:-1].T @ z[1:] - z_last[:-1].T @ z[last[:-1] + 1]
        cross[p:] += u[:-1].T @ z[1:]
        total = z.sum(axis=0)
        w_sum[:p] += total - z_last.sum(axis=0)
        w_sum[p:] += u.sum(axis=0)
        next_sum += total - z[first].sum(axis=0)
    gram[p:, :p] = gram[:p, p:].T
    pairs = int(dataset.lengths.sum())
    w_mean, next_mean = w_sum / pairs, next_sum / pairs
    gram, cross = gram / pairs - np.outer(w_mean, w_mean), cross / pairs - np.outer(w_mean, next_mean)
    assert shift is not None  # a dataset has at least one trajectory
    return Moments(gram, cross, w_mean + np.concatenate([shift, u_shift]), next_mean + shift)


def regularised(gram: np.ndarray, ridge: float) -> np.ndarray:
    """`gram` with a ridge relative to its mean diagonal over the channels that vary (a constant
    channel, zero in the centred `gram`, neither takes a share of the ridge nor dilutes it)."""
    varying = max(int(np.count_nonzero(np.diag(gram) > 0)), 1)
    return gram + ridge * np.trace(gram) / varying * np.eye(len(gram))


def solve_normal_equations(model: KoopmanModel, moments: Moments, ridge: float) -> None:
    """Set K, B and c from the normal equations' `moments` (`normal_equations`) with `ridge` (`regularised`)."""
    p = model.n_lifted
    theta, model.c = affine_solution(moments, regularised(moments.gram, ridge))
    model.K, model.B = theta.T[:, :p].copy(), theta.T[:, p:].copy()
    model.info["ridge"] = ridge


def intercept(model: KoopmanModel, moments: Moments) -> np.ndarray:
    """The c that fits `model`'s K and B to the normal equations' `moments` (`normal_equations`)."""
    return moments.next_mean - model.K @ moments.w_mean[: model.n_lifted] - model.B @ moments.w_mean[model.n_lifted :]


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
    frame = Standardisation.of(train)
    train_frame, validation_frame = frame.dataset(train), frame.dataset(validation)
    for size in n_features:
        for scale in length_scales:
            model = dictionary_model(train_frame, features, size, scale, seed, frame.x_eq)
            moments = normal_equations(model, train_frame, threads)
            for ridge in ridges:
                solve_normal_equations(model, moments, ridge)
                score = validation_error(model, validation_frame, threads=threads, steps=steps)
                rows.append({"n_features": size, "length_scale": scale, "ridge": ridge, "validation_rmse": score})
                if best is None or score < best[0]:
                    best = (score, copy.deepcopy(model))
    assert best is not None  # the grid is not empty
    model = frame.to_user(best[1], data=train)
    model.info["validation_rmse"] = best[0]
    return model, rows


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
