"""The gain that minimises the expected average cost over a set of models (posterior draws).

``bayes_optimal_gain`` minimises, per run,

    f(K) = (1/N) sum_i min(J_i(K), cap * J*_i)

over N models ``(F_i, G_i)``, J_i the stationary average cost of model i under ``u = -K x``
(:mod:`bcr_torch.control.policy_cost`) and J*_i its optimal cost. J_i is infinite where K does not
stabilise model i: the cap (a multiple of the model's own optimum) is the barrier that keeps
the objective finite, and it makes such a model count as a fixed, large loss, so the optimiser
is pulled towards stabilising as much of the posterior as it can without letting one extreme
draw dominate. Models without a stabilizing solution (no J*) are left out.

The steps are Gauss-Newton steps on the models below their cap (``metric^-1 grad``, the
gradient from the implicit adjoint; for a single model the unit step is Hewer's policy
iteration, Fazel et al. 2018), with a backtracking line search that accepts only a sufficient
decrease of f, so f never increases from the start gain. Written by hand because no
maintained library optimises a batch of independent small problems with per-problem line
searches (scipy.optimize loops in Python over problems; torch.optim shares one step size).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from bcr_torch.control.policy_cost import cost_terms, gradient_and_metric


@dataclass
class GainResult:
    """Per run `(k,)` unless said: ``K`` `(k, m, n)`, ``objective`` f(K), ``start_objective``
    f at the chosen start, ``covered`` the share of models below their cap under K,
    ``iterations`` the accepted steps."""

    K: torch.Tensor
    objective: torch.Tensor
    start_objective: torch.Tensor
    covered: torch.Tensor
    iterations: torch.Tensor


def capped_objective(F, G, Q, R, K, noise_cov, optimal_cost, cap):
    """``(f (k,), below (N, k))``: the capped mean cost of gain K `(k, m, n)` over models F
    `(N, k, n, n)`, G `(N, k, n, m)` with optima ``optimal_cost`` `(N, k)` (NaN: left out), and
    which models lie below their cap."""
    J = cost_terms(F, G, Q, R, K, noise_cov, with_value=False)[0]
    return _capped(J, optimal_cost, cap)


def _capped(J, optimal_cost, cap):
    valid = torch.isfinite(optimal_cost)
    limit = cap * torch.where(valid, optimal_cost, 0.0)
    below = valid & (J < limit)
    value = torch.where(below, J, limit)
    count = valid.sum(0).clamp_min(1)
    return value.sum(0) / count, below


def bayes_optimal_gain(F: torch.Tensor, G: torch.Tensor, Q: torch.Tensor, R: torch.Tensor,
                       noise_cov: torch.Tensor, starts: torch.Tensor,
                       optimal_cost: torch.Tensor, cap: float = 10.0, max_iter: int = 20,
                       tol: float = 1e-6) -> GainResult:
    """Minimise the capped expected cost f over the models, per run, from the best start.

    Args:
        F: `(N, k, n, n)`, G: `(N, k, n, m)`: N models for each of k runs.
        Q: `(k or 1, n, n)`; R: `(k or 1, m, m)`; noise_cov: `(k or 1, n, n)`.
        starts: `(S, k, m, n)` candidate start gains (e.g. the previous gain, the gain of the
            posterior mean, the draws' own LQR gains); NaN entries mark a missing candidate.
        optimal_cost: `(N, k)` J*_i of each model, NaN where it has no stabilizing solution.
        cap: a model costs at most ``cap * J*_i`` in f (see the module docstring).
        max_iter: Gauss-Newton steps at most; tol: a run stops when a step lowers f by less
            than ``tol`` relative.

    Returns:
        A :class:`GainResult`; f(K) <= f(start) for every run, by construction.
    """
    S, k = starts.shape[:2]
    m, n = starts.shape[-2:]
    present = torch.isfinite(starts).all(-1).all(-1)  # (S, k)
    safe_starts = torch.where(present[..., None, None], starts, 0.0)
    # Every candidate against every model: (S, N, k) costs in one batched call.
    J = cost_terms(F.unsqueeze(0), G.unsqueeze(0), Q, R, safe_starts.unsqueeze(1), noise_cov,
                   with_value=False)[0]
    f_starts, _ = _capped(J.transpose(0, 1).reshape(F.shape[0], S * k), optimal_cost.repeat(1, S),
                          cap)
    f_starts = torch.where(present, f_starts.reshape(S, k), math.inf)
    best = f_starts.argmin(0)
    K = safe_starts[best, torch.arange(k)]
    f, below = capped_objective(F, G, Q, R, K, noise_cov, optimal_cost, cap)
    f0 = f.clone()
    active = torch.isfinite(f) & below.any(0)
    iterations = torch.zeros(k, dtype=torch.int64)
    eye = torch.eye(m * n, dtype=K.dtype)
    for _ in range(max_iter):
        if not bool(active.any()):
            break
        weight = below.to(K.dtype) / below.sum(0).clamp_min(1)
        grad, metric = gradient_and_metric(F, G, Q, R, K, noise_cov, weight)
        # A tiny ridge keeps the metric invertible where a direction is unexcited (singular
        # noise): there the step follows the gradient.
        ridge = 1e-12 * metric.diagonal(dim1=-2, dim2=-1).amax(-1).clamp_min(1e-300)
        step, info = torch.linalg.solve_ex(metric + ridge[:, None, None] * eye,
                                           grad.reshape(k, m * n, 1))
        step = step.reshape(k, m, n)
        slope = (grad * step).sum((-2, -1))  # > 0 for a descent direction
        usable = active & (info == 0) & torch.isfinite(slope) & (slope > 0)
        eta = torch.ones(k, dtype=K.dtype)
        accepted = torch.zeros(k, dtype=torch.bool)
        for _ in range(12):  # backtracking: eta = 1, 1/2, ..., 1/2048
            trial = K - eta[:, None, None] * step
            f_trial, below_trial = capped_objective(F, G, Q, R, trial, noise_cov,
                                                    optimal_cost, cap)
            ok = usable & ~accepted & (f_trial <= f - 1e-4 * eta * slope)
            K = torch.where(ok[:, None, None], trial, K)
            gain = torch.where(ok, f - f_trial, 0.0)
            converged = ok & (gain <= tol * f.abs())
            f = torch.where(ok, f_trial, f)
            below = torch.where(ok, below_trial, below)
            accepted |= ok
            active = active & ~converged
            eta = torch.where(accepted, eta, 0.5 * eta)
            if bool((accepted | ~usable).all()):
                break
        iterations += accepted.long()
        active = active & accepted  # no acceptable step: a (local) minimum along the metric
    covered = below.sum(0) / torch.isfinite(optimal_cost).sum(0).clamp_min(1)
    return GainResult(K, f, f0, covered.to(K.dtype), iterations)
