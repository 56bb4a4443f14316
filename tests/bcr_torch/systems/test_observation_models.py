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
    whitened_prior,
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


def _point_mass_q_matrix():
    """The paper's point mass (dt 0.01) and cost: its true M from scipy's DARE, numpy."""
    dt = 0.01
    F = np.array([[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt], [0, 0, 0, 1.0]])
    G = np.array([[0, 0], [dt, 0], [0, 0], [0, dt]])
    Q, R = np.diag([1.0, 0.01, 1.0, 0.01]), 0.001 * np.eye(2)
    X = scipy.linalg.solve_discrete_are(F, G, Q, R)
    M = np.block([[Q + F.T @ X @ F, F.T @ X @ G], [G.T @ X @ F, R + G.T @ X @ G]])
    return F, G, Q, R, M


def test_least_squares_in_the_features_cannot_give_the_preconditioner():
    """Why the preconditioner comes from a fit of the nonlinear model: noise-free point-mass
    transitions are fitted exactly by M = blkdiag(Q, R) + [F G]^T S [F G] for any symmetric
    S (here S = 0 and S = the true X), so the linear fit in phi = (M, S) is not identified;
    the true M (scipy's DARE) is the one member with S = M's Schur complement."""
    F, G, Q, R, M = _point_mass_q_matrix()
    rng = np.random.default_rng(3)
    x, u = rng.normal(size=(50, 4)), rng.normal(size=(50, 2))
    z, x_next = np.concatenate([x, u], -1), x @ F.T + u @ G.T
    cost = np.einsum("bi,ij,bj->b", x, Q, x) + np.einsum("bi,ij,bj->b", u, R, u)
    model = direct_cost_observation_model(4, 2, 1.0)
    psi = model.feature_regressor(torch.from_numpy(np.concatenate([z, x_next], -1))).numpy()
    rows, cols = np.triu_indices(6)
    rows_n, cols_n = np.triu_indices(4)
    fg = np.hstack([F, G])
    schur = M[:4, :4] - M[:4, 4:] @ np.linalg.solve(M[4:, 4:], M[4:, :4])
    for S in (np.zeros((4, 4)), schur):
        candidate = scipy.linalg.block_diag(Q, R) + fg.T @ S @ fg
        phi = np.r_[candidate[rows, cols], S[rows_n, cols_n]]
        np.testing.assert_allclose(psi @ phi, cost, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(scipy.linalg.block_diag(Q, R) + fg.T @ schur @ fg, M, rtol=1e-9,
                               atol=1e-12)
    theta = model.transform.from_factor(torch.from_numpy(np.linalg.cholesky(M).T.copy()))
    np.testing.assert_allclose(model.preconditioner(theta).numpy(), np.sqrt(np.diag(M)),
                               rtol=1e-12)


def test_whitened_prior_is_the_law_of_m_w_times_the_scales():
    """Brute force: theta_w ~ N(mean, diag(std^2)) mapped through m = m_w diag(d) and back
    to theta gives exactly mean + std-scaled noise of :func:`whitened_prior`'s Gaussian."""
    model = direct_cost_observation_model(2, 1, 1.0)
    tr = model.transform
    d = torch.tensor([[3.0, 0.01, 50.0], [1.0, 2.0, 0.5]], dtype=F64)
    mean = torch.linspace(-0.5, 0.5, tr.dim, dtype=F64)
    std = torch.linspace(0.5, 2.0, tr.dim, dtype=F64)
    prior_mean, prior_cov = whitened_prior(tr, d, mean, std)
    noise = torch.randn(2, tr.dim, generator=torch.Generator().manual_seed(0), dtype=F64)
    theta_w = mean + std * noise
    m = tr.to_factor(theta_w) @ torch.diag_embed(d)
    mapped = tr.from_factor(m)
    direct = prior_mean + prior_cov.diagonal(dim1=-2, dim2=-1).sqrt() * noise
    torch.testing.assert_close(direct, mapped, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="scale"):
        whitened_prior(tr, -d, mean, std)


def test_bellman_residual_of_the_true_q_matrix_under_process_noise():
    """Why the direct likelihood's sigma cannot be the cost's noise alone on a noisy plant:
    with x' = F x + G u + xi, xi ~ N(0, W), the residual c - z^T M z + z'^T M z' of the TRUE
    M is xi^T X xi + 2 (F x + G u)^T X xi: mean tr(X W) (closed form), variance
    2 tr((X W)^2) + 4 mu^T X W X mu. Checked by Monte Carlo (seed 0, 200000 draws, 5 s.e.)
    on the point mass with the noise of ``direct-pointmass`` (W = dt diag(0, 1/4, 0, 1/4))."""
    F, G, Q, R, M = _point_mass_q_matrix()
    X = M[:4, :4] - M[:4, 4:] @ np.linalg.solve(M[4:, 4:], M[4:, :4])
    K = np.linalg.solve(M[4:, 4:], M[4:, :4])
    W = 0.01 * np.diag([0, 0.25, 0, 0.25])
    rng = np.random.default_rng(0)
    draws = 200_000
    x = np.tile([1.0, 0.0, 0.0, 0.0], (draws, 1))  # the start of a trial on the circle
    u = -x @ K.T
    mu = x @ F.T + u @ G.T
    x_next = mu + rng.normal(size=(draws, 4)) * np.sqrt(np.diag(W))
    cost = np.einsum("bi,ij,bj->b", x, Q, x) + np.einsum("bi,ij,bj->b", u, R, u)
    model = direct_cost_observation_model(4, 2, 1.0)
    theta = model.transform.from_factor(torch.from_numpy(np.linalg.cholesky(M).T.copy()))
    ctx = torch.from_numpy(np.concatenate([x, u, x_next], -1))
    residual = cost - model.predict(theta, ctx)[..., 0].numpy()
    mean_ref = np.trace(X @ W)
    var_ref = 2 * np.trace(X @ W @ X @ W) + 4 * mu[0] @ X @ W @ X @ mu[0]
    assert abs(residual.mean() - mean_ref) < 5 * np.sqrt(var_ref / draws)
    assert abs(residual.var() / var_ref - 1) < 5 * np.sqrt(2 / draws) * 3
    assert np.sqrt(var_ref) > 100 * 0.001  # 100x the cost noise direct-pointmass adds


def bellman_residual_on_oracle_trajectories(trials: int = 200, seed: int = 0):
    """(mean, sd, sd over each trial's first 5 steps) of the true M's Bellman residual on
    the point mass of ``direct-pointmass`` (noise reading "std"), under the LQR gain, from
    starts on the unit circle, 100 steps a trial."""
    F, G, Q, R, M = _point_mass_q_matrix()
    K = np.linalg.solve(M[4:, 4:], M[4:, :4])
    noise_std = np.sqrt(0.01 * np.array([0, 0.25, 0, 0.25]))
    model = direct_cost_observation_model(4, 2, 1.0)
    theta = model.transform.from_factor(torch.from_numpy(np.linalg.cholesky(M).T.copy()))
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0, 2 * np.pi, trials)
    x = np.stack([np.cos(angle), 0 * angle, np.sin(angle), 0 * angle], -1)
    residuals = []
    for _ in range(100):
        u = -x @ K.T
        x_next = x @ F.T + u @ G.T + rng.normal(size=x.shape) * noise_std
        cost = np.einsum("bi,ij,bj->b", x, Q, x) + np.einsum("bi,ij,bj->b", u, R, u)
        ctx = torch.from_numpy(np.concatenate([x, u, x_next], -1))
        residuals.append(cost - model.predict(theta, ctx)[..., 0].numpy())
        x = x_next
    r = np.stack(residuals)  # (100, trials)
    return float(r.mean()), float(r.std()), float(r[:5].std())


if __name__ == "__main__":
    mean, sd, first = bellman_residual_on_oracle_trajectories()
    print(f"direct-pointmass, true M, oracle trajectories: Bellman residual mean {mean:.5f}, "
          f"sd {sd:.4f}, sd over each trial's first 5 steps {first:.3f} (cost noise 0.001)")
