"""The expected-cost gain against scipy minimising the same closed-form objective."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
import torch

from bcr_torch.control.posterior_gain import bayes_optimal_gain
from bcr_torch.control.riccati import solve_dare

T = torch.float64


def _optimal_costs(F, G, Q, R, W):
    sol = solve_dare(F.reshape(-1, *F.shape[-2:]), G.reshape(-1, *G.shape[-2:]),
                     Q.expand(F.shape[0] * F.shape[1], *Q.shape[-2:]),
                     R.expand(F.shape[0] * F.shape[1], *R.shape[-2:]))
    J = (sol.X * W.reshape(-1, *W.shape[-2:])).sum((-2, -1)).reshape(F.shape[:2])
    return torch.where(sol.ok.reshape(F.shape[:2]), J, math.nan)


def test_scalar_discrete_posterior_matches_scipy():
    """Three scalar models, equal weight: E[J(k)] = mean_i (q + r k^2) w / (1 - (f_i - g_i k)^2),
    minimised by scipy over the interval where every model is stable."""
    f = np.array([0.9, 1.1, 1.3])
    g = np.array([1.0, 0.5, 0.8])
    q, r, w = 1.0, 0.1, 1.0

    def expected(k):
        a = f - g * k
        return np.inf if np.any(np.abs(a) >= 1) else np.mean((q + r * k * k) * w / (1 - a**2))

    low = max((f - 1) / g)
    high = min((f + 1) / g)
    ref = scipy.optimize.minimize_scalar(expected, bounds=(low, high), method="bounded",
                                         options={"xatol": 1e-12})
    F = torch.tensor(f, dtype=T).reshape(3, 1, 1, 1)
    G = torch.tensor(g, dtype=T).reshape(3, 1, 1, 1)
    Q, R, W = (torch.full((1, 1, 1), v, dtype=T) for v in (q, r, w))
    starts = torch.tensor([1.2], dtype=T).reshape(1, 1, 1, 1)
    out = bayes_optimal_gain(F, G, Q, R, W, starts, _optimal_costs(F, G, Q, R, W), cap=1e6,
                             max_iter=200, tol=1e-15)
    assert out.K.item() == pytest.approx(ref.x, abs=1e-6)
    assert out.objective.item() == pytest.approx(ref.fun, rel=1e-10)
    assert out.objective.item() <= out.start_objective.item()


def test_matrix_models_match_scipy_minimize_and_runs_are_independent():
    """Two runs of 8 random 2x2 models each: the gain agrees with scipy's BFGS on the same
    mean of Lyapunov costs (scipy.linalg.solve_discrete_lyapunov), run by run."""
    gen = torch.Generator().manual_seed(5)
    N, k, n, m = 8, 2, 2, 1
    F = torch.tensor([[1.0, 0.1], [0.0, 1.0]], dtype=T) + 0.03 * torch.randn(
        N, k, n, n, generator=gen, dtype=T)
    G = torch.tensor([[0.0], [1.0]], dtype=T) + 0.05 * torch.randn(N, k, n, m, generator=gen,
                                                                  dtype=T)
    Q, R, W = torch.eye(n, dtype=T)[None], torch.eye(m, dtype=T)[None], torch.eye(n, dtype=T)[None]
    optimal = _optimal_costs(F, G, Q, R, W)
    mean_gain = solve_dare(F.mean(0), G.mean(0), Q.expand(k, n, n), R.expand(k, m, m)).K
    out = bayes_optimal_gain(F, G, Q, R, W, mean_gain[None], optimal, cap=1e6, max_iter=200,
                             tol=1e-15)
    assert bool((out.covered == 1).all())  # every model stabilized: no cap involved
    for run in range(k):
        Fs, Gs = F[:, run].numpy(), G[:, run].numpy()

        def expected(vec, Fs=Fs, Gs=Gs):
            K = vec.reshape(m, n)
            total = 0.0
            for Fi, Gi in zip(Fs, Gs, strict=True):
                closed = Fi - Gi @ K
                if np.max(np.abs(np.linalg.eigvals(closed))) >= 1:
                    return 1e12
                sigma = scipy.linalg.solve_discrete_lyapunov(closed, np.eye(n))
                total += np.trace((np.eye(n) + K.T @ K) @ sigma)
            return total / len(Fs)

        ref = scipy.optimize.minimize(expected, mean_gain[run].numpy().ravel(), method="BFGS",
                                      options={"gtol": 1e-10})
        np.testing.assert_allclose(out.K[run].numpy().ravel(), ref.x, atol=1e-5)
        assert out.objective[run].item() == pytest.approx(ref.fun, rel=1e-9)


def test_cap_bounds_an_unstabilizable_model_and_best_start_is_taken():
    """A model no gain of the candidates stabilizes counts as cap * J* (a constant), so the
    optimum is that of the other models; the start with the lowest objective is chosen."""
    f = torch.tensor([0.5, 0.6, 5.0], dtype=T).reshape(3, 1, 1, 1)
    g = torch.tensor([1.0, 1.0, -1.0], dtype=T).reshape(3, 1, 1, 1)
    Q, R, W = (torch.ones(1, 1, 1, dtype=T) for _ in range(3))
    optimal = _optimal_costs(f, g, Q, R, W)
    starts = torch.tensor([[[[0.0]]], [[[3.0]]]], dtype=T)  # 3.0 destabilises models 0 and 1
    out = bayes_optimal_gain(f, g, Q, R, W, starts, optimal, cap=10.0, max_iter=100, tol=1e-14)
    assert abs(0.5 - out.K.item()) < 1 and abs(0.6 - out.K.item()) < 1
    assert out.covered.item() == pytest.approx(2 / 3)
    # Reference: scipy over the two stable models' mean cost plus the constant cap term.
    a, b = np.array([0.5, 0.6]), np.array([1.0, 1.0])
    ref = scipy.optimize.minimize_scalar(
        lambda k: np.mean((1 + k * k) / (1 - (a - b * k) ** 2)), bounds=(-0.4, 1.5),
        method="bounded", options={"xatol": 1e-12})
    assert out.K.item() == pytest.approx(ref.x, abs=1e-6)
