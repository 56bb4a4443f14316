"""Batched discrete Stein (Lyapunov) equation ``X = A X A^T + C`` by Smith's doubling.

Hand-written because no maintained library solves this batched in torch: scipy's
``solve_discrete_lyapunov`` loops in Python over a batch and is not differentiable.
"""

from __future__ import annotations

import numpy as np
import torch

from bcr_torch.validation import as_tensor, broadcast_batch, check_matrix


def solve_stein(
    A: torch.Tensor, C: torch.Tensor, max_iter: int = 64, tol: float | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve ``X = A X A^T + C`` for Schur-stable ``A`` (spectral radius < 1).

    Doubling: ``X_{k+1} = X_k + A_k X_k A_k^T``, ``A_{k+1} = A_k A_k``, so after k steps X sums
    ``2^k`` terms of the series ``sum_j A^j C (A^T)^j``; the error falls like ``rho(A)^(2^k)``.

    Args:
        A: `(*batch, n, n)`, Schur stable for the elements that should converge.
        C: `(*batch, n, n)`, broadcasts with ``A``.
        max_iter: doubling steps at most (64 covers rho up to 1 - 1e-15).
        tol: relative size of the last added term that counts as converged
            (default ``eps ** 0.75`` of the dtype).

    Returns:
        ``(X, converged)``: X `(*batch, n, n)` and a bool mask `(*batch)`. Elements that did not
        converge (or went non-finite because rho(A) >= 1) are frozen at their last finite
        value and flagged; they never change the other elements.
    """
    A, C = as_tensor(A, "A"), as_tensor(C, "C")
    check_matrix(A, "A", None, None, ("n", "n"))
    n = A.shape[-1]
    check_matrix(C, "C", n, n)
    batch = broadcast_batch({"A": A, "C": C})
    Ak = A.expand(*batch, n, n)
    X = C.expand(*batch, n, n).clone()
    if tol is None:
        tol = torch.finfo(X.dtype).eps ** 0.75
    done = torch.zeros(batch, dtype=torch.bool, device=X.device)
    broken = torch.zeros_like(done)
    for _ in range(max_iter):
        term = Ak @ X @ Ak.mT
        X_new = X + term
        # Squared Frobenius norms; one that overflows counts as divergence (entries > 1e154
        # in float64 are garbage for any control purpose), so inf/inf never reads as "small".
        size = X_new.square().sum((-2, -1))
        finite = torch.isfinite(size)
        small = term.square().sum((-2, -1)) <= (tol * tol) * size
        broken = broken | (~done & ~finite)
        active = ~done & ~broken
        keep = active[..., None, None]
        X = torch.where(keep, X_new, X)
        # Converged elements get A_k = 0 so later squarings cannot underflow into denormals.
        Ak = torch.where(keep & ~small[..., None, None], Ak @ Ak, torch.zeros_like(Ak))
        done = done | (active & small)
        if bool((done | broken).all()):
            break
    return 0.5 * X + 0.5 * X.mT, done


KRONECKER_MAX_STATES = 6  # up to here one (n^2 x n^2) solve beats the doubling iterations


def solve_stein_small(closed: torch.Tensor, noise_cov: torch.Tensor):
    """Sigma = Acl Sigma Acl^T + Omega for stable ``closed`` `(*b, n, n)` and ``noise_cov``
    `(*b, n, n)` (broadcast): ``(Sigma, ok (*b,))``.

    Small n: one batched linear solve of ``(I - Acl kron Acl) vec(Sigma) = vec(Omega)``
    (faster than Smith's doubling at small n, where the closed loop is evaluated at every step
    of a run). Larger n: :func:`solve_stein`.
    """
    n = closed.shape[-1]
    if n > KRONECKER_MAX_STATES:
        return solve_stein(closed, noise_cov)
    # Usually noise_cov is shared or per run: skip broadcasting the shapes (~5 us). numpy's,
    # as torch.broadcast_shapes imports sympy (~0.5 s) on first use.
    lead, noise_lead = closed.shape[:-2], noise_cov.shape[:-2]
    batch = lead if noise_lead in (lead, ()) else np.broadcast_shapes(lead, noise_lead)
    closed = closed.expand(*batch, n, n)
    kron = (closed[..., :, None, :, None] * closed[..., None, :, None, :]).reshape(
        *batch, n * n, n * n)
    system = torch.eye(n * n, dtype=closed.dtype, device=closed.device) - kron
    rhs = noise_cov.expand(*batch, n, n).reshape(*batch, n * n, 1)
    solution, info = torch.linalg.solve_ex(system, rhs)
    sigma = solution.reshape(*batch, n, n)
    return 0.5 * (sigma + sigma.mT), info == 0
