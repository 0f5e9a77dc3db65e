"""Differentiable, regularised least squares for the lifted linear model [K B].

Given lifted states Z = Φ(X) (N, p), inputs U (N, m) and Z' = Φ(X') (N, p), solve

    min_{K, B}  (1/N) Σ ||z'_i − K z_i − B u_i||² + λ ||[K B]||_F²

by the normal equations G Θ = C with G = WᵀW/N + λI, W = [Z U], C = WᵀZ'/N, Θ = [K B]ᵀ, solved by a
Cholesky factorisation in float64. Gradients flow through the solve (torch autograd), so the
observables are trained through the fit. float64 keeps the solve accurate where the float32
pseudo-inverse of the authors' code lost 1–21% of K and B (cond(G) reaches 1e5–1e7).
"""

from __future__ import annotations

from typing import NamedTuple

import torch


class KoopmanFit(NamedTuple):
    """K (p, p), B (p, m), and the condition number of the regularised Gram matrix."""

    K: torch.Tensor
    B: torch.Tensor
    condition: float


def fit_koopman(z: torch.Tensor, u: torch.Tensor, z_next: torch.Tensor, ridge: float = 1e-8, with_condition: bool = False) -> KoopmanFit:
    """Fit z_next ≈ K z + B u by ridge-regularised least squares in float64 (differentiable).

    Parameters
    ----------
    z, z_next : Tensor (N, p)
    u : Tensor (N, m)
    ridge : float
        λ ≥ 0, relative to the unit-scaled Gram matrix (WᵀW/N).
    with_condition : bool
        Also compute cond(G) (an eigenvalue decomposition; off the gradient path).

    Returns
    -------
    KoopmanFit
    """
    if z.ndim != 2 or z_next.shape != z.shape or u.ndim != 2 or u.shape[0] != z.shape[0]:
        raise ValueError(f"fit_koopman: expected z, z_next (N, p) and u (N, m), got {tuple(z.shape)}, {tuple(z_next.shape)}, {tuple(u.shape)}")
    if ridge < 0:
        raise ValueError(f"ridge: expected >= 0, got {ridge}")
    p = z.shape[1]
    w = torch.cat([z, u], dim=1).to(torch.float64)
    target = z_next.to(torch.float64)
    n = w.shape[0]
    gram = w.T @ w / n + ridge * torch.eye(w.shape[1], dtype=torch.float64, device=w.device)
    rhs = w.T @ target / n
    if not bool(torch.isfinite(gram).all() and torch.isfinite(rhs).all()):
        # Non-finite data: propagate NaN so the caller's loss check sees it (LAPACK would abort).
        nan = torch.full((p, p + u.shape[1]), float("nan"), dtype=torch.float64, device=w.device)
        return KoopmanFit(nan[:, :p], nan[:, p:], float("nan"))
    chol, info = torch.linalg.cholesky_ex(gram)
    if int(info) != 0:
        # Rank-deficient without ridge: fall back to a minimum-norm solve.
        theta = torch.linalg.lstsq(gram, rhs, driver="gelsd" if w.device.type == "cpu" else None).solution
    else:
        theta = torch.cholesky_solve(rhs, chol)
    condition = float("nan")
    if with_condition:
        with torch.no_grad():
            eig = torch.linalg.eigvalsh(gram)
            condition = float(eig[-1] / eig[0].clamp_min(torch.finfo(torch.float64).tiny))
    kb = theta.T
    return KoopmanFit(kb[:, :p], kb[:, p:], condition)
