"""J(K) and its implicit-adjoint gradient against scipy and finite differences."""

from __future__ import annotations

import numpy as np
import scipy.linalg
import torch

from bcr_torch.control.policy_cost import cost_terms, gradient_and_metric, policy_cost
from bcr_torch.control.riccati import solve_dare


def _problem(seed=0, n=3, m=2, batch=()):
    gen = torch.Generator().manual_seed(seed)
    F = 0.4 * torch.randn(*batch, n, n, generator=gen, dtype=torch.float64)
    G = torch.randn(*batch, n, m, generator=gen, dtype=torch.float64)
    Q = torch.eye(n, dtype=torch.float64).expand(*batch, n, n)
    R = 0.5 * torch.eye(m, dtype=torch.float64).expand(*batch, m, m)
    W = 0.3 * torch.eye(n, dtype=torch.float64).expand(*batch, n, n)
    flat = (F.reshape(-1, n, n), G.reshape(-1, n, m), Q.reshape(-1, n, n), R.reshape(-1, m, m))
    K = (0.7 * solve_dare(*flat).K).reshape(*batch, m, n)  # stabilizing, not optimal
    return F, G, Q, R, K, W


def test_cost_matches_scipy_lyapunov():
    F, G, Q, R, K, W = _problem(batch=(4,))
    J = policy_cost(F, G, Q, R, K, W)
    for i in range(4):
        closed = (F[i] - G[i] @ K[i]).numpy()
        sigma = scipy.linalg.solve_discrete_lyapunov(closed, W[i].numpy())
        expected = np.trace((Q[i] + K[i].T @ R[i] @ K[i]).numpy() @ sigma)
        assert abs(float(J[i]) - expected) <= 1e-10 * expected


def test_gradient_passes_gradcheck_in_every_argument():
    F, G, Q, R, K, W = _problem()
    args = [t.clone().requires_grad_(True) for t in (F, G, Q, R, K, W)]

    def sym(a):
        return 0.5 * (a + a.mT)

    assert torch.autograd.gradcheck(
        lambda f, g, q, r, k, w: policy_cost(f, g, sym(q), sym(r), k, sym(w)), args)


def test_gradient_of_broadcast_inputs_sums_over_the_batch():
    F, G, Q, R, K, W = _problem(batch=(3,))
    K1 = K[0].clone().requires_grad_(True)  # one gain shared by three models
    policy_cost(F, G, Q, R, K1, W).sum().backward()
    expected = sum(torch.autograd.grad(policy_cost(F[i], G[i], Q[i], R[i], K1, W[i]), K1)[0]
                   for i in range(3))
    torch.testing.assert_close(K1.grad, expected)


def test_unstable_loop_is_inf_with_zero_gradient():
    F = torch.tensor([[2.0]], dtype=torch.float64)
    G = torch.tensor([[1.0]], dtype=torch.float64)
    one = torch.ones(1, 1, dtype=torch.float64)
    K = torch.zeros(1, 1, dtype=torch.float64, requires_grad=True)
    J = policy_cost(F, G, one, one, K, one)
    assert J.item() == float("inf")
    J.backward()
    assert K.grad.item() == 0.0


def test_gauss_newton_step_of_one_model_is_policy_iteration():
    """For a single model the unit step metric^-1 grad is Hewer's update K <- (R + G'PG)^-1
    G'PF (computed here from scipy's Lyapunov solution)."""
    F, G, Q, R, K, W = _problem()
    grad, metric = gradient_and_metric(F[None, None], G[None, None], Q[None], R[None], K[None],
                                       W[None], torch.ones(1, 1, dtype=torch.float64))
    step = torch.linalg.solve(metric[0], grad.reshape(-1))
    new = K - step.reshape(K.shape)
    closed = (F - G @ K).numpy()
    P = scipy.linalg.solve_discrete_lyapunov(closed.T, (Q + K.T @ R @ K).numpy())
    Gn, Fn, Rn = G.numpy(), F.numpy(), R.numpy()
    hewer = np.linalg.solve(Rn + Gn.T @ P @ Gn, Gn.T @ P @ Fn)
    np.testing.assert_allclose(new.numpy(), hewer, rtol=1e-9, atol=1e-12)
    assert bool(cost_terms(F, G, Q, R, K, W)[3])
