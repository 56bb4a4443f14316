"""The hot-loop entries of the lean closed loop give the numbers of the checked ones."""

import pytest
import torch

from bcr_torch.control.riccati import solve_dare, solve_dare_trusted

F64 = torch.float64


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_solve_dare_trusted_equals_solve_dare(dtype):
    g = torch.Generator().manual_seed(0)
    A = torch.randn(50, 4, 4, generator=g, dtype=F64).to(dtype)
    B = torch.randn(50, 4, 2, generator=g, dtype=F64).to(dtype)
    A[3] = 2 * torch.eye(4, dtype=dtype)  # unstabilizable with B = 0: flagged, not raised
    B[3] = 0
    Q, R = torch.eye(4, dtype=dtype), 0.1 * torch.eye(2, dtype=dtype)
    fast = solve_dare_trusted(A, B, Q, R, max_iter=50)
    ref = solve_dare(A, B, Q, R, validate=False, max_iter=50)
    for key in ("X", "K", "ok", "status", "residual", "iterations"):
        assert torch.equal(getattr(fast, key), getattr(ref, key)), key
    assert not bool(fast.ok[3]) and int((~fast.ok).sum()) >= 1


def test_solve_dare_trusted_on_the_torch_backend():
    A = torch.tensor([[[1.0, 0.1], [0.0, 1.0]]], dtype=F64)
    B = torch.tensor([[[0.0], [0.1]]], dtype=F64)
    Q, R = torch.eye(2, dtype=F64), torch.eye(1, dtype=F64)
    sol = solve_dare_trusted(A, B, Q, R, kernel="torch")  # falls back to the torch path
    torch.testing.assert_close(sol.X, solve_dare(A, B, Q, R).X)

