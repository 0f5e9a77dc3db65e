"""Linear baselines fitted by least squares (numpy): DMDc on the state, the floor the authors'
code sits on, EDMDc on a polynomial dictionary, and EDMDc on a given dictionary — with
`pendulum_dictionary`, the pendulum's exact model structure, the noise floor of a dataset."""

from __future__ import annotations

import itertools

import numpy as np

from ._types import ArrayLike, Dictionary
from .data import Dataset
from .koopman_model import KoopmanModel, describe_data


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

    def lift(self, x: np.ndarray) -> np.ndarray:
        e = x - self.x_eq
        if self.dictionary:
            return np.concatenate([e, self.dictionary(x) - self.dictionary(self.x_eq)], axis=-1)
        xt = e / self.scale
        monomials = [np.prod(xt ** np.array(p), axis=-1) for p in self.powers]  # zero at x_eq (degree >= 2)
        return np.concatenate([e, np.stack(monomials, axis=-1)], axis=-1) if monomials else e

    def project(self, z: np.ndarray) -> np.ndarray:
        return z[..., : self.n_states] + self.x_eq

    def rollout(self, x0: ArrayLike, u: ArrayLike, correct: bool = True, **_ignored) -> np.ndarray:
        x0, u = np.asarray(x0, float), np.asarray(u, float)
        xs = np.empty((len(x0), u.shape[1] + 1, self.n_states))
        xs[:, 0] = x0
        z = self.lift(x0)
        with np.errstate(over="ignore", invalid="ignore"):
            for k in range(u.shape[1]):
                z = z @ self.K.T + u[:, k] @ self.B.T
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
    x, u, x_next = dataset.pairs()
    z, z_next = model.lift(x), model.lift(x_next)
    w = np.concatenate([z, u], axis=1)
    gram = w.T @ w / len(w)
    gram += ridge * np.trace(gram) / len(gram) * np.eye(len(gram))
    theta = np.linalg.solve(gram, w.T @ z_next / len(w))
    p = z.shape[1]
    model.K, model.B = theta.T[:, :p].copy(), theta.T[:, p:].copy()
    return model
