"""solve_stein against scipy, and flagging of unstable elements."""

import numpy as np
import scipy.linalg
import torch

from bcr_torch import solve_stein


def test_agrees_with_scipy_and_flags_unstable():
    g = torch.Generator().manual_seed(0)
    A = torch.randn(5, 3, 3, generator=g, dtype=torch.float64)
    A = A / (1.2 * torch.linalg.eigvals(A).abs().amax(-1))[:, None, None]  # rho = 1/1.2
    A[3] *= 2.0  # rho = 1/0.6 > 1
    C = torch.eye(3, dtype=torch.float64).expand(5, 3, 3)
    X, ok = solve_stein(A, C)
    assert ok.tolist() == [True, True, True, False, True]
    for i in (0, 1, 2, 4):
        ref = scipy.linalg.solve_discrete_lyapunov(A[i].numpy(), C[i].numpy())
        np.testing.assert_allclose(X[i].numpy(), ref, rtol=1e-10)
