"""The paper's two observation models built on ``inference``."""

from __future__ import annotations

import torch

from bcr_torch.observation_models import (
    direct_cost_observation_model,
    gain_from_q_matrix,
    indirect_observation_model,
    pack_dynamics,
    unpack_dynamics,
)


def test_pack_unpack_and_indirect_prediction():
    gen = torch.Generator().manual_seed(0)
    f, g = torch.randn(3, 4, 4, generator=gen), torch.randn(3, 4, 2, generator=gen)
    w = pack_dynamics(f, g)
    f2, g2 = unpack_dynamics(w, 4, 2)
    assert torch.equal(f, f2) and torch.equal(g, g2)
    x, u = torch.randn(3, 4, generator=gen), torch.randn(3, 2, generator=gen)
    model = indirect_observation_model(4, 2, torch.eye(4))
    expected = (f @ x[..., None] + g @ u[..., None]).squeeze(-1)
    assert torch.allclose(model.predict(w, torch.cat([x, u], -1)), expected, atol=1e-6)


def test_direct_prediction_and_gain_convention():
    model = direct_cost_observation_model(2, 2, 0.3)
    theta = torch.randn(5, 10, dtype=torch.float64)
    q = model.transform.to_matrix(theta)
    ctx = torch.randn(5, 6, dtype=torch.float64)
    gain = gain_from_q_matrix(q, 2)
    z, x1 = ctx[:, :4], ctx[:, 4:]
    z1 = torch.cat([x1, -(gain @ x1[..., None]).squeeze(-1)], -1)
    expected = torch.einsum("bi,bij,bj->b", z, q, z) - torch.einsum("bi,bij,bj->b", z1, q, z1)
    assert torch.allclose(model.predict(theta, ctx)[..., 0], expected)
    particles = theta[:, None].expand(5, 7, 10)
    assert model.predict(particles, ctx).shape == (5, 7, 1)
