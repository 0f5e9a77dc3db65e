"""Linear baselines fitted by least squares (numpy): DMDc on the state, the floor the authors'
code sits on."""

from __future__ import annotations

import numpy as np

from .data import Dataset
from .model import KoopmanModel


def fit_dmdc(dataset: Dataset, ridge: float = 0.0) -> KoopmanModel:
    """DMD with control: x_{k+1} ≈ A x_k + B u_k over every one-step pair of `dataset`."""
    n, m = dataset.x.shape[-1], dataset.u.shape[-1]
    x = dataset.x[:, :-1].reshape(-1, n)
    w = np.concatenate([x, dataset.u.reshape(-1, m)], axis=1)
    target = dataset.x[:, 1:].reshape(-1, n)
    gram = w.T @ w / len(w) + ridge * np.eye(n + m)
    theta = np.linalg.solve(gram, w.T @ target / len(w))
    return KoopmanModel(
        "linear", n, m, dataset.dt, theta.T[:, :n].copy(), theta.T[:, n:].copy(),
        np.zeros(n), np.zeros(n), np.ones(n), info={"fit": "dmdc", "ridge": ridge},
    )
