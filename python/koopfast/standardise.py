"""Standardised coordinates: every fit (DMDc, EDMDc with each dictionary, RLDK, the ensemble, the
autoencoder) works on the training data with each state and input channel centred at its mean and
scaled by its standard deviation, and the model it gives is mapped back to the user's units
exactly, so that a concentration near 0.5 mol/L beside a temperature near 350 K, or an input in
kelvin, fits as well as data near zero, and a change of units changes nothing but the units.

In the standardised frame x̃ = (x − μ_x)/σ_x, ũ = (u − μ_u)/σ_u, a model is anchored (its lifting
zero) at the user's x_eq where one is given, else at the data's mean, and fitted as
z̃⁺ = K̃ z̃ + B̃ ũ + c̃ (the least-squares baselines' intercept c̃ is free; RLDK's is zero). The
model given back is anchored at the user's x_eq, else at `default_anchor` (the origin where the
data spans it, else the data's mean). Back in the user's
units its lifted state is z = D z̃ + δ (D scales the state part by σ_x; δ re-anchors it at the
user's x_eq), so z⁺ = K z + B u + c with K = D K̃ D⁻¹, B = D B̃ / σ_u and c = D c̃ + δ − K δ − B μ_u.

A channel whose spread is below `CONSTANT_SPREAD` of its magnitude (or zero) is constant: it is
centred but not scaled, so it stays (near) zero in the frame and the fits' ridge or minimum-norm
solve leaves it out.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from .data import Dataset
from .koopman_model import KoopmanModel, describe_data

# A channel whose standard deviation is at most this fraction of its mean's magnitude is constant
# (float64 rounding of a constant channel leaves ~1e-16 of it).
CONSTANT_SPREAD = 1e-9


def channel_scale(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and scale of each column of `values` (rows, channels): the standard deviation, or 1
    for a constant channel (`CONSTANT_SPREAD`)."""
    if len(values) == 0:
        return np.zeros(values.shape[1]), np.ones(values.shape[1])
    mean, std = values.mean(axis=0), values.std(axis=0)
    constant = ~(std > CONSTANT_SPREAD * np.abs(mean)) | (std == 0)
    return mean, np.where(constant, 1.0, std)


def default_anchor(x: np.ndarray) -> np.ndarray:
    """Where a model of the states `x` (rows, n_states) is anchored when the user gives no x_eq:
    per state, zero where the data spans it (the origin a user's coordinates usually put at an
    equilibrium), else the data's mean (a temperature near 350 K: an anchor at 0 K would put
    the dictionary's observables at a far-away point, whose large constants cost precision)."""
    low, high = x.min(axis=0), x.max(axis=0)
    return np.where((low <= 0.0) & (high >= 0.0), 0.0, x.mean(axis=0))


def standardised(values: np.ndarray, mean: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(values − mean)/scale, exactly zero in the constant channels (`channel_scale`'s scale 1 where
    the values are not all equal to their mean to the last bit), so a fit sees them as absent."""
    out = (np.asarray(values, dtype=np.float64) - mean) / scale
    constant = scale == 1.0
    if np.any(constant) and len(out):
        spread = np.ptp(out[..., constant].reshape(-1, int(constant.sum())), axis=0)
        flat = spread <= CONSTANT_SPREAD * np.maximum(np.abs(mean[constant]), 1.0)
        columns = np.flatnonzero(constant)[flat]
        out[..., columns] = 0.0
    return out


@dataclass(frozen=True)
class Standardisation:
    """The standardised frame of a training set.

    Parameters
    ----------
    x_mean, x_scale : ndarray
        (n_states,): μ_x and σ_x (1 for a constant channel).
    u_mean, u_scale : ndarray
        (n_inputs,): μ_u and σ_u.
    anchor : ndarray
        (n_states,): the state, in the user's units, where the models given back to the user are
        anchored (their lifting is zero there): the user's x_eq where given, else `default_anchor`.
    fit_anchor : ndarray
        (n_states,): where the fits in the frame are anchored, in the user's units: the user's x_eq
        where given, else μ_x, so that a fit whose least squares has no intercept (RLDK's) sees
        the same problem in any units.
    """

    x_mean: np.ndarray
    x_scale: np.ndarray
    u_mean: np.ndarray
    u_scale: np.ndarray
    anchor: np.ndarray
    fit_anchor: np.ndarray

    @classmethod
    def of(cls, dataset: Dataset, x_eq=None) -> Standardisation:
        """The frame of `dataset` (the training set), anchored at `x_eq` (user units) or
        `default_anchor`.

        Parameters
        ----------
        dataset : Dataset
            The training trajectories.
        x_eq : array_like, optional
            The user's equilibrium.

        Returns
        -------
        Standardisation
        """
        x_mean, x_scale = channel_scale(dataset.x_flat)
        u_mean, u_scale = channel_scale(dataset.u_flat)
        if x_eq is None:
            return cls(x_mean, x_scale, u_mean, u_scale, default_anchor(dataset.x_flat), x_mean.copy())
        given = np.asarray(x_eq, dtype=np.float64)
        return cls(x_mean, x_scale, u_mean, u_scale, given.copy(), given.copy())

    @property
    def x_eq(self) -> np.ndarray:
        """Where the fits in the frame are anchored (`fit_anchor`), in the frame's coordinates."""
        return self.states(self.fit_anchor)

    def states(self, x: np.ndarray) -> np.ndarray:
        """States (user units) in the frame."""
        return standardised(x, self.x_mean, self.x_scale)

    def inputs(self, u: np.ndarray) -> np.ndarray:
        """Inputs (user units) in the frame."""
        return standardised(u, self.u_mean, self.u_scale)

    def dataset(self, data: Dataset) -> Dataset:
        """`data` in the frame: the same trajectories, names and time step, no system (its
        simulator speaks the user's units)."""
        out = copy.copy(data)
        out.x_flat = self.states(data.x_flat)
        out.u_flat = self.inputs(data.u_flat)
        out.system, out.config = None, {}
        return out

    def to_user(self, model: KoopmanModel, x_eq=None, data: Dataset | None = None) -> KoopmanModel:
        """The model `model`, fitted in this frame, in the user's units, anchored at `x_eq` (user
        units; default the frame's anchor): the same predictions of every state and lifted
        rollout, up to rounding.

        Parameters
        ----------
        model : KoopmanModel
            A model of the frame's data, of any kind.
        x_eq : array_like, optional
            Where the user's model is anchored.
        data : Dataset, optional
            The training data in the user's units, whose system and names the model records.

        Returns
        -------
        KoopmanModel
            A new model; `model` is left as it was.
        """
        n, p = model.n_states, model.n_lifted
        mu, sigma = self.x_mean, self.x_scale
        x_eq = self.anchor if x_eq is None else np.asarray(x_eq, dtype=np.float64)
        if model.kind == "linear":
            x_eq = np.zeros(n)  # DMDc's lifting is z = x itself
        # The autoencoder's lifting is all encoder: the state is decoded, not read from z.
        d = np.ones(p)
        if model.kind != "autoencoder":
            d[:n] = sigma
        K = d[:, None] * model.K / d[None, :]
        B = d[:, None] * model.B / self.u_scale[None, :]
        user = copy.copy(model)
        user.__dict__.pop("_native", None)
        user.info = dict(model.info)
        user.K, user.B = K, B
        user.x_eq = x_eq.copy()
        user.norm_mean = mu + sigma * model.norm_mean
        user.norm_std = sigma * model.norm_std
        user.c = np.zeros(p)
        # δ = Φ_user(x at the frame model's anchor); the frame model's own c carries over scaled.
        delta = user.lift((mu + sigma * model.x_eq)[None])[0]
        user.c = d * model.c + delta - K @ delta - B @ self.u_mean
        if data is not None:
            user.system = describe_data(data)["system"]
        return user
