"""The paper's two observation models built on ``inference``.

References are computed here, independently of the library: numpy for the prediction, and
scipy's DARE of the true plant for the Q-function matrix, its gain and the Bellman identity.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch

from bcr_torch.systems.observation_models import (
    direct_cost_observation_model,
    gain_from_q_matrix,
    indirect_observation_model,
    pack_dynamics,
    q_matrix,
    unpack_dynamics,
)

F64 = torch.float64


def test_pack_unpack_and_indirect_prediction():
    gen = torch.Generator().manual_seed(0)
    f, g = torch.randn(3, 4, 4, generator=gen), torch.randn(3, 4, 2, generator=gen)
    w = pack_dynamics(f, g)
    # Row-major [F G]: w[6 * i + j] is row i, column j of [F G] (4 x 6).
    fg = torch.cat([f, g], -1)
    assert torch.equal(w, torch.stack([fg[b].flatten() for b in range(3)]))
    f2, g2 = unpack_dynamics(w, 4, 2)
    assert torch.equal(f, f2) and torch.equal(g, g2)
    x, u = torch.randn(3, 4, generator=gen), torch.randn(3, 2, generator=gen)
    model = indirect_observation_model(4, 2, torch.eye(4))
    expected = (f @ x[..., None] + g @ u[..., None]).squeeze(-1)
    assert torch.allclose(model.predict(w, torch.cat([x, u], -1)), expected, atol=1e-6)


def test_direct_prediction_against_numpy():
    """c_hat = z'Mz - z1'Mz1 with z1 = (x1, -L x1), L = M22^-1 M21, all computed in numpy."""
    model = direct_cost_observation_model(2, 2, 0.3)
    gen = torch.Generator().manual_seed(0)
    theta = torch.randn(5, 10, generator=gen, dtype=F64)
    q = model.transform.to_matrix(theta)
    ctx = torch.randn(5, 6, generator=gen, dtype=F64)
    expected = []
    for b in range(5):
        M, z, x1 = q[b].numpy(), ctx[b, :4].numpy(), ctx[b, 4:].numpy()
        L = np.linalg.solve(M[2:, 2:], M[2:, :2])
        z1 = np.concatenate([x1, -L @ x1])
        expected.append(z @ M @ z - z1 @ M @ z1)
    np.testing.assert_allclose(model.predict(theta, ctx)[..., 0].numpy(), expected, rtol=1e-10)
    particles = theta[:, None].expand(5, 7, 10)
    assert model.predict(particles, ctx).shape == (5, 7, 1)


def _plants():
    """(F, G, Q, R) in numpy: the mass-less particle, and random plants with random PD costs
    (an unstable F among them), all stabilizable so scipy's DARE has a stabilizing root."""
    eye = np.eye(2)
    out = [(eye, eye, eye, eye)]
    rng = np.random.default_rng(7)
    for n, m in ((2, 1), (3, 2), (4, 2)):
        F = rng.normal(size=(n, n))
        G = rng.normal(size=(n, m))
        Wq, Wr = rng.normal(size=(n, n)), rng.normal(size=(m, m))
        out.append((F, G, Wq @ Wq.T / n + 0.1 * np.eye(n), Wr @ Wr.T / m + 0.1 * np.eye(m)))
    assert max(abs(np.linalg.eigvals(F)).max() for F, *_ in out) > 1  # one is unstable
    return out


@pytest.mark.parametrize("plant", range(4))
def test_q_function_matrix_gain_is_the_dare_gain_and_satisfies_bellman(plant):
    """For the true plant and cost, with X the stabilizing DARE root (scipy):

    * Bellman: Q(x, u) = c(x, u) + V(F x + G u) with V(x) = x'Xx, i.e.
      M = [[Q + F'XF, F'XG], [G'XF, R + G'XG]] (written out here in numpy);
    * the direct problem's gain L = M22^-1 M21 equals the DARE gain K = (R + G'XG)^-1 G'XF,
      so the sign convention u = -L x is the LQR control;
    * the direct cost model with the true M predicts the stage cost of every noise-free
      transition exactly (Q(x, u) - Q(x', -L x') = c(x, u) because V(x') = Q(x', -L x')).
    """
    F, G, Q, R = _plants()[plant]
    n, m = G.shape
    X = scipy.linalg.solve_discrete_are(F, G, Q, R)
    K = np.linalg.solve(R + G.T @ X @ G, G.T @ X @ F)
    assert max(abs(np.linalg.eigvals(F - G @ K))) < 1  # scipy's root is the stabilizing one
    M_ref = np.block([[Q + F.T @ X @ F, F.T @ X @ G], [G.T @ X @ F, R + G.T @ X @ G]])
    t = [torch.from_numpy(a) for a in (F, G, Q, R, X)]
    M = q_matrix(*t)
    np.testing.assert_allclose(M.numpy(), M_ref, rtol=1e-12, atol=1e-12)

    rng = np.random.default_rng(plant)
    x, u = rng.normal(size=(50, n)), rng.normal(size=(50, m))
    z = np.concatenate([x, u], -1)
    x_next = x @ F.T + u @ G.T
    stage = np.einsum("bi,ij,bj->b", x, Q, x) + np.einsum("bi,ij,bj->b", u, R, u)
    value_next = np.einsum("bi,ij,bj->b", x_next, X, x_next)
    np.testing.assert_allclose(np.einsum("bi,ij,bj->b", z, M_ref, z), stage + value_next,
                               rtol=1e-10)

    L = gain_from_q_matrix(M, n)
    np.testing.assert_allclose(L.numpy(), K, rtol=1e-9, atol=1e-12)

    model = direct_cost_observation_model(n, m, 0.3)
    theta = model.transform.from_factor(torch.linalg.cholesky(M).mT)  # M = m'm, m upper
    ctx = torch.from_numpy(np.concatenate([z, x_next], -1))
    np.testing.assert_allclose(model.predict(theta, ctx)[..., 0].numpy(), stage, rtol=1e-8,
                               atol=1e-10 * float(np.abs(stage).max()))


def test_a_singular_control_block_gives_nan_for_that_element_only():
    from bcr_torch.systems.observation_models import gain_from_q_matrix

    m = torch.eye(3, dtype=torch.float64).repeat(2, 1, 1)
    m[1, 1:, 1:] = 0.0  # M22 singular in element 1
    m[0, 1:, 0] = torch.tensor([0.5, -1.0], dtype=torch.float64)
    gain = gain_from_q_matrix(m, 1)
    assert torch.equal(gain[0], torch.tensor([[0.5], [-1.0]], dtype=torch.float64))
    assert bool(torch.isnan(gain[1]).all())
