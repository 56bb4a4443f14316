"""The average cost J(K) of a linear policy on a linear plant, differentiable through the
implicit adjoint of its Lyapunov equation, and the pieces of its Gauss-Newton step.

For ``x' = F x + G u + xi``, ``u = -K x``, ``xi ~ N(0, Omega)`` and ``Acl = F - G K``:
``J(K) = trace((Q + K'RK) Sigma)`` with ``Sigma = Acl Sigma Acl' + Omega`` (the stationary state
covariance), and, with ``P = Q + K'RK + Acl' P Acl`` (the adjoint, the policy's value matrix),

    dJ/dK = 2 ((R + G'PG) K - G'PF) Sigma        (Fazel, Ge, Kakade & Mesbahi 2018)
    dJ/dF = 2 P Acl Sigma,  dJ/dG = -2 P Acl Sigma K',  dJ/dQ = Sigma,  dJ/dR = K Sigma K',
    dJ/dOmega = P.

One Stein solve forward (Sigma) and one backward (P).
:func:`bcr_torch.control.metrics.stationary_cost`
prices executed gains (no gradients, a compiled kernel); this module is what an optimiser
differentiates.
"""

from __future__ import annotations

import math

import torch

from bcr_torch.control.stein import solve_stein_small


def _stable(closed: torch.Tensor) -> torch.Tensor:
    """`(*b,)` bool: finite and spectral radius < 1 (from the eigenvalues, so a singular noise
    cannot let the Stein series "converge" on an unstable loop)."""
    finite = torch.isfinite(closed).all(-1).all(-1)
    safe = torch.where(finite[..., None, None], closed, 0.0)
    return finite & (torch.linalg.eigvals(safe).abs().amax(-1) < 1)


def cost_terms(F, G, Q, R, K, noise_cov, with_value: bool = True):
    """J, Sigma and (optionally) P of the policy K, for every element of the batch.

    Args:
        F: `(*b, n, n)`; G: `(*b, n, m)`; Q: `(*b, n, n)`; R: `(*b, m, m)`; K: `(*b, m, n)`;
            noise_cov: `(*b, n, n)` (leading dims broadcast).
        with_value: also solve for P (the backward's and the Gauss-Newton step's adjoint).

    Returns:
        ``(J (*b,), Sigma (*b, n, n), P (*b, n, n) or None, stable (*b,))``; J is ``inf`` and
        Sigma, P are zero where the closed loop is not Schur stable.
    """
    closed = F - G @ K
    stable = _stable(closed)
    closed = torch.where(stable[..., None, None], closed, 0.0)  # any solvable system
    stage = Q + K.mT @ R @ K
    sigma, ok_sigma = solve_stein_small(closed, noise_cov)
    J = (stage * sigma).sum((-2, -1))
    good = stable & ok_sigma & torch.isfinite(J)
    P = None
    if with_value:
        P, ok_p = solve_stein_small(closed.mT, stage)
        good = good & ok_p
        P = torch.where(good[..., None, None], P, 0.0)
    sigma = torch.where(good[..., None, None], sigma, 0.0)
    return torch.where(good, J, math.inf), sigma, P, good


class _PolicyCost(torch.autograd.Function):
    """J(K) whose backward is the implicit adjoint above; unstable elements get J = inf and
    zero gradients."""

    @staticmethod
    def forward(ctx, F, G, Q, R, K, noise_cov):
        J, sigma, P, _ = cost_terms(F, G, Q, R, K, noise_cov)
        ctx.shapes = [t.shape for t in (F, G, Q, R, K, noise_cov)]
        ctx.save_for_backward(F, G, R, K, sigma, P)
        return J

    @staticmethod
    def backward(ctx, grad_J):
        F, G, R, K, sigma, P = ctx.saved_tensors
        g = grad_J[..., None, None]
        PAS = P @ (F - G @ K) @ sigma  # zero where unstable (P and Sigma are)
        grads = (lambda: 2 * g * PAS, lambda: -2 * g * PAS @ K.mT, lambda: g * sigma,
                 lambda: g * K @ sigma @ K.mT,
                 lambda: 2 * g * ((R + G.mT @ P @ G) @ K - G.mT @ P @ F) @ sigma,
                 lambda: g * P)
        needs = zip(grads, ctx.needs_input_grad, ctx.shapes, strict=True)
        return tuple(_sum_to(grad(), shape) if need else None for grad, need, shape in needs)


def _sum_to(grad: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """Sum a gradient over the dims its input was broadcast along, back to ``shape``."""
    lead = grad.dim() - len(shape)
    grad = grad.sum(tuple(range(lead))) if lead else grad
    dims = tuple(i for i, size in enumerate(shape) if size == 1 and grad.shape[i] != 1)
    return grad.sum(dims, keepdim=True) if dims else grad


def policy_cost(F: torch.Tensor, G: torch.Tensor, Q: torch.Tensor, R: torch.Tensor,
                K: torch.Tensor, noise_cov: torch.Tensor) -> torch.Tensor:
    """J(K) `(*b,)`, differentiable in every argument through the implicit adjoint.

    Args:
        F: `(*b, n, n)`; G: `(*b, n, m)`; Q: `(*b, n, n)`; R: `(*b, m, m)`; K: `(*b, m, n)`;
            noise_cov: `(*b, n, n)` (leading dims broadcast; Q, R, noise_cov symmetric).

    Returns:
        The stationary average stage cost; ``inf`` (with zero gradient) where ``F - G K`` is
        not Schur stable.
    """
    return _PolicyCost.apply(F, G, Q, R, K, noise_cov)


def gradient_and_metric(F, G, Q, R, K, noise_cov, weight):
    """Weighted sums over draws of dJ/dK and of the Gauss-Newton metric, per run.

    Args:
        F, G: `(N, k, n, n)`, `(N, k, n, m)` draws; Q, R, noise_cov: `(k or 1, ., .)`;
            K: `(k, m, n)` one gain per run; weight: `(N, k)`, the draws' weights in the sum
            (0 leaves a draw out).

    Returns:
        ``(grad (k, m, n), metric (k, mn, mn))``: ``grad = sum_i w_i dJ_i/dK`` and
        ``metric = sum_i w_i 2 (R + G_i'P_iG_i) kron Sigma_i`` (row-major vec of K), the
        Gauss-Newton curvature, which for a single model makes the step Hewer's policy
        iteration.
    """
    _, sigma, P, good = cost_terms(F, G, Q, R, K, noise_cov)
    w = torch.where(good, weight, 0.0)[..., None, None]
    H = R + G.mT @ P @ G  # (N, k, m, m)
    grad = (w * 2 * (H @ K - G.mT @ P @ F) @ sigma).sum(0)
    m, n = K.shape[-2:]
    kron = (H[..., :, None, :, None] * sigma[..., None, :, None, :]).reshape(
        *H.shape[:-2], m * n, m * n)
    metric = (w * 2 * kron).sum(0)
    return grad, metric
