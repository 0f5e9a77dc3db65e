"""Differentiable, regularised least squares for the lifted linear model [K B].

Given lifted states Z = Φ(X) (N, p), inputs U (N, m) and Z' = Φ(X') (N, p), solve

    min_{K, B}  (1/N) Σ ||z'_i − K z_i − B u_i||² + λ ||[K B]||_F²

by the normal equations G Θ = C with G = WᵀW/N + λI, W = [Z U], C = WᵀZ'/N, Θ = [K B]ᵀ, solved by a
Cholesky factorisation in float64. Gradients flow through the solve (torch autograd), so the
observables are trained through the fit. float64 keeps the solve accurate where the float32
pseudo-inverse of the authors' code lost 1–21% of K and B (cond(G) reaches 1e5–1e7).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np
import torch

from . import clock


class KoopmanFit(NamedTuple):
    """What `fit_koopman` fits.

    Parameters
    ----------
    K, B : Tensor
        (p, p) and (p, m).
    condition : float
        The condition number of the regularised Gram matrix.
    """

    K: torch.Tensor
    B: torch.Tensor
    condition: float


def fit_koopman(
    z: torch.Tensor, u: torch.Tensor, z_next: torch.Tensor, ridge: float = 1e-8, with_condition: bool = False
) -> KoopmanFit:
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
        raise ValueError(
            "fit_koopman: expected z, z_next (N, p) and u (N, m), got "
            f"{tuple(z.shape)}, {tuple(z_next.shape)}, {tuple(u.shape)}"
        )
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


def fit_stable_rows(
    gram: torch.Tensor,
    rhs: torch.Tensor,
    n_fixed: int,
    radius: float,
    fixed: torch.Tensor | None = None,
    groups: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
    time_limit_s: float | None = None,
) -> torch.Tensor:
    """[K B] of least squares under a spectral-radius bound, only rows n_fixed… of K, B free.

    Minimises the least-squares loss of the normal equations ``gram`` Θ = ``rhs`` (Θ = [K B]ᵀ,
    shapes (p+m, p+m) and (p+m, p), ``gram`` already regularised) subject to ρ(K) ≤ ``radius``,
    with the first ``n_fixed`` rows of K and B held at their unconstrained solution (or at
    ``fixed``, shape (p+m, n_fixed), as Θ columns). For RLDK those are the state rows, which are all
    a corrected rollout reads, so corrected predictions are unchanged while pure lifted rollouts
    stop growing. ``groups``: (rows, inputs) index pairs splitting the free rows, each row fitted on
    its group's inputs only (zero elsewhere; an RLDK of several members: each member's observables
    on its own block); default one group, every free row on every input.

    The excess loss is ||V||² in whitened coordinates Θ_free = Θ*_free + L⁻ᵀV (gram = LLᵀ, per group).
    First a penalty on the eigenvalue moduli, μ Σ relu(abs(λ_i(K)) − r')², r' = 0.999·radius (0.99·radius
    on a retry), minimised by L-BFGS for growing μ: tight, but it can stall where eigenvalues meet
    (their gradients are undefined there). If it does, a Lyapunov route, which ended inside the
    bound on every case tested, where the first did not: with P
    from the discrete Lyapunov equation of the current K, penalise the singular values of
    P^½ K P^-½ (a smooth penalty; ||P^½ K P^-½||₂ bounds ρ(K)), for growing μ as in the first
    route, updating P up to six times until a result is feasible. The feasible result with the
    smallest excess is returned (float64, off the gradient path). Should neither route get inside
    the bound, the closest result found is moved into it along the segment to a point known to meet
    it, built from the discrete Riccati equation (`_into_the_bound`); that always exists unless the
    fixed rows hold a mode outside the bound that the free rows cannot move (a left eigenvector with
    no weight on the free rows), and only then does ρ of the result exceed ``radius`` (`train`
    reports it as ``TrainResult.spectral_radius``). ``time_limit_s``: no new L-BFGS run is started
    after that many seconds (the first always runs), so a time budget holds.

    Parameters
    ----------
    gram, rhs : Tensor
        The regularised normal equations, (p+m, p+m) and (p+m, p).
    n_fixed : int
        The rows of K and B held (RLDK: the state rows).
    radius : float
        The bound on ρ(K).
    fixed : Tensor, optional
        The held rows' values as Θ columns (p+m, n_fixed); default their unconstrained solution.
    groups : list of (Tensor, Tensor), optional
        (rows, inputs) index pairs splitting the free rows.
    time_limit_s : float, optional
        No new L-BFGS run after that many seconds on training's clock (`koopfast.learn.clock`).

    Returns
    -------
    Tensor
        Θ = [K B]ᵀ, (p+m, p), float64.
    """
    p = rhs.shape[1]
    if not 0 <= n_fixed < p:
        raise ValueError(f"n_fixed: expected 0 <= n_fixed < {p}, got {n_fixed}")
    if not radius > 0:
        raise ValueError(f"radius: expected > 0, got {radius}")
    gram, rhs = gram.detach().to(torch.float64), rhs.detach().to(torch.float64)
    theta = torch.linalg.solve(gram, rhs)
    if fixed is not None:
        # Least squares is separable by output row, so the free rows' optimum does not depend on these.
        theta[:, :n_fixed] = fixed.detach().to(torch.float64)

    def spectral_radius(t: torch.Tensor) -> float:
        return float(torch.linalg.eigvals(t.T[:, :p]).abs().max())

    q = rhs.shape[0]
    if groups is None:
        groups = [(torch.arange(n_fixed, p), torch.arange(q))]
    groups = [
        (torch.as_tensor(rows, device=gram.device), torch.as_tensor(inputs, device=gram.device))
        for rows, inputs in groups
    ]
    if sorted(torch.cat([r for r, _ in groups]).tolist()) != list(range(n_fixed, p)):
        raise ValueError(f"groups: their rows must be the free rows {n_fixed}..{p - 1}, each once")
    chols = []
    for rows, inputs in groups:
        sub_gram = gram[inputs][:, inputs]
        theta[:, rows] = 0.0
        theta[inputs[:, None], rows[None, :]] = torch.linalg.solve(sub_gram, rhs[inputs][:, rows])
        chols.append(torch.linalg.cholesky(sub_gram))

    if spectral_radius(theta) <= radius:
        return theta
    free = [
        torch.zeros(len(inputs), len(rows), dtype=torch.float64, device=gram.device, requires_grad=True)
        for rows, inputs in groups
    ]

    def constrained() -> torch.Tensor:
        t = theta.clone()
        for (rows, inputs), chol, v in zip(groups, chols, free):
            t[inputs[:, None], rows[None, :]] = t[inputs[:, None], rows[None, :]] + torch.linalg.solve_triangular(
                chol.T, v, upper=True
            )
        return t

    def excess(t: torch.Tensor) -> float:
        return sum(
            float(torch.trace(d.T @ gram[inputs][:, inputs] @ d))
            for rows, inputs in groups
            for d in [(t - theta)[inputs[:, None], rows[None, :]]]
        )

    def restart() -> None:
        with torch.no_grad():
            for v in free:
                v.zero_()

    def minimise(penalty_of_k) -> torch.Tensor | None:
        """L-BFGS on ||V||² + penalty_of_k(K); None if it went non-finite."""
        optimiser = torch.optim.LBFGS(
            free, lr=1, max_iter=100, line_search_fn="strong_wolfe", tolerance_grad=1e-14, tolerance_change=1e-16
        )

        def objective():
            optimiser.zero_grad()
            loss = sum((v**2).sum() for v in free) + penalty_of_k(constrained().T[:, :p])
            loss.backward()
            return loss

        optimiser.step(objective)
        result = constrained().detach()
        return result if bool(torch.isfinite(result).all()) else None

    deadline = None if time_limit_s is None else clock.now() + time_limit_s
    tried: list[torch.Tensor] = []
    candidates: list[torch.Tensor] = []

    def out_of_time() -> bool:
        return bool(tried) and deadline is not None and clock.now() > deadline

    def grow_penalty(penalty) -> bool:
        """Minimise penalty(k, mu) for growing mu until a result is inside the bound (kept in
        `candidates`); every result is kept in `tried`. False when a minimisation failed."""
        for mu in (1e2, 1e4, 1e6):
            if out_of_time():
                return True
            result = minimise(functools.partial(penalty, mu=mu))
            if result is None:
                return False
            tried.append(result)
            if spectral_radius(result) <= radius:
                candidates.append(result)
                return True
        return True

    # The penalties aim inside the bound (their minimisers sit O(1/μ) outside their target), further
    # inside when an eigenvalue the free rows barely move stalls just outside.
    with torch.enable_grad():
        for margin in (1e-3, 1e-2):
            target = radius * (1 - margin)
            restart()  # from Θ* again: a stalled start stays stalled
            ran = grow_penalty(
                lambda k, mu, target=target: mu * (torch.relu(torch.linalg.eigvals(k).abs() - target) ** 2).sum()
            )
            if candidates or not ran:
                break
        if not candidates and not out_of_time():
            from scipy.linalg import solve_discrete_lyapunov

            restart()
            target = radius * (1 - 1e-5)
            for _ in range(6):
                if out_of_time():
                    break
                k = constrained().detach().T[:, :p].cpu().numpy()
                scale = max(spectral_radius(constrained().detach()), radius) * 1.001
                w, U = np.linalg.eigh(solve_discrete_lyapunov((k / scale).T, np.eye(p)))
                root = torch.as_tensor(U @ np.diag(np.sqrt(w)) @ U.T, device=gram.device)
                root_inv = torch.as_tensor(U @ np.diag(1 / np.sqrt(w)) @ U.T, device=gram.device)
                ran = grow_penalty(
                    lambda k, mu, root=root, root_inv=root_inv: (
                        mu * (torch.relu(torch.linalg.svdvals(root @ k @ root_inv) - target) ** 2).sum()
                    )
                )
                if candidates or not ran:
                    break
    if not candidates:
        # Eigenvalues stalled on the bound in both routes (or no time was left for them).
        closest = min(tried, key=spectral_radius, default=theta)
        projected = _into_the_bound(closest, n_fixed, radius, groups)
        return closest if projected is None else projected
    return min(candidates, key=excess)


def _into_the_bound(
    theta: torch.Tensor, n_fixed: int, radius: float, groups: list[tuple[torch.Tensor, torch.Tensor]]
) -> torch.Tensor | None:
    """Θ on the segment from a point known to be within ρ ≤ `radius` to `theta`, as near `theta`
    as bisection finds; None where no such point can be built (a mode of the fixed rows that the
    free rows cannot move, or groups not shaped as an RLDK ensemble's).

    The known point moves only free rows' K entries. The first group's rows (with the fixed rows:
    a subsystem whose free rows read only it) get the discrete LQR gain of the scaled subsystem
    (K/s, rows/s) with a tiny state weight: the minimum-energy stabilisation, which reflects each
    mode outside s into it, so ρ < s. Every other group's rows keep only their own block, scaled
    within s, so K is block triangular and its spectrum that of the blocks.
    """
    from scipy.linalg import solve_discrete_are

    p = theta.shape[1]
    k = theta.T[:, :p].cpu().numpy()
    feasible = k.copy()
    aim = radius * (1 - 1e-6)  # eigvals' rounding must not put the result back outside
    scale = aim * (1 - 1e-3)
    first_rows, first_inputs = groups[0]
    subsystem = np.union1d(np.arange(n_fixed), first_rows.cpu().numpy())
    if not np.array_equal(np.intersect1d(first_inputs.cpu().numpy(), np.arange(p)), subsystem):
        return None
    sub = k[np.ix_(subsystem, subsystem)]
    select = np.zeros((len(subsystem), len(first_rows)))
    select[np.searchsorted(subsystem, first_rows.cpu().numpy()), np.arange(len(first_rows))] = 1.0
    a, b = sub / scale, select / scale
    # A larger state weight moves less gently but keeps the Riccati pencil's eigenvalues off the
    # unit circle, where a mode sits near the scaled bound.
    for weight in (1e-8, 1e-4, 1e-2, 1.0):
        try:
            solution = solve_discrete_are(a, b, weight * np.eye(len(subsystem)), np.eye(len(first_rows)))
        except (np.linalg.LinAlgError, ValueError):
            continue
        gain = np.linalg.solve(np.eye(len(first_rows)) + b.T @ solution @ b, b.T @ solution @ a)
        candidate = sub - select @ gain
        if np.abs(np.linalg.eigvals(candidate)).max() <= aim:
            break
    else:
        return None  # not stabilisable within the bound
    feasible[np.ix_(subsystem, subsystem)] = candidate
    for rows, inputs in groups[1:]:
        own = rows.cpu().numpy()
        if not np.isin(own, inputs.cpu().numpy()).all():
            return None
        block = k[np.ix_(own, own)]
        feasible[own] = 0.0
        feasible[np.ix_(own, own)] = block * min(1.0, scale / max(np.abs(np.linalg.eigvals(block)).max(), 1e-300))
    if np.abs(np.linalg.eigvals(feasible)).max() > aim:
        return None  # rounding in the block-triangular spectrum

    def at(t: float) -> np.ndarray:
        return feasible + t * (k - feasible)

    low, high = 0.0, 1.0  # at(low) is within the bound, at(high) is not
    for _ in range(40):
        mid = 0.5 * (low + high)
        if np.abs(np.linalg.eigvals(at(mid))).max() <= aim:
            low = mid
        else:
            high = mid
    result = theta.clone()
    result[:p] = torch.as_tensor(at(low).T, dtype=theta.dtype, device=theta.device)
    return result
