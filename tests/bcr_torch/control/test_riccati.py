"""solve_dare: agreement with scipy, properties, flagged failures, gradients, bad input.

Every test runs on both backends: the compiled kernel and the pure-torch path.
"""

import warnings

import numpy as np
import pytest
import scipy.linalg
import torch

from bcr_torch import DareStatus, InputError, SolverError, lqr_gain, solve_dare
from bcr_torch.control import riccati_kernel
from tests.bcr_torch.control import darex
from tests.kernels import switched_backend

F64 = torch.float64


@pytest.fixture(autouse=True, params=["cpp", "torch"])
def backend(request):
    """Run the test with each kernel choice as the process default. (It takes no
    monkeypatch: a test's own monkeypatch of the kernel state must be undone before this
    fixture restores the default, or the default it set leaks into later tests.)"""
    with switched_backend(riccati_kernel.KERNEL, request.param):
        yield request.param


def random_systems(batch, n, m, seed=0, dtype=F64):
    """Random stabilizable (generic) systems with PD costs."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(*batch, n, n, generator=g, dtype=dtype)
    B = torch.randn(*batch, n, m, generator=g, dtype=dtype)
    Lq = torch.randn(*batch, n, n, generator=g, dtype=dtype)
    Lr = torch.randn(*batch, m, m, generator=g, dtype=dtype)
    Q = Lq @ Lq.mT / n + 0.1 * torch.eye(n, dtype=dtype)
    R = Lr @ Lr.mT / m + 0.1 * torch.eye(m, dtype=dtype)
    return A, B, Q, R


def scipy_dare(A, B, Q, R):
    flat = [t.reshape(-1, *t.shape[-2:]).numpy() for t in (A, B, Q, R)]
    X = np.stack([scipy.linalg.solve_discrete_are(*args) for args in zip(*flat, strict=True)])
    return torch.from_numpy(X).reshape(A.shape)


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
@pytest.mark.parametrize("n,m", [(1, 1), (2, 2), (4, 2), (6, 3)])
def test_agrees_with_scipy(batch, n, m):
    A, B, Q, R = random_systems(batch, n, m, seed=n * 10 + m)
    sol = solve_dare(A, B, Q, R)
    assert sol.X.shape == (*batch, n, n) and sol.K.shape == (*batch, m, n)
    assert sol.ok.shape == batch and bool(sol.ok.all())
    X_ref = scipy_dare(A, B, Q, R)
    rel = torch.linalg.matrix_norm(sol.X - X_ref) / torch.linalg.matrix_norm(X_ref)
    assert rel.max() < 1e-10
    K_ref = torch.linalg.solve(R + B.mT @ X_ref @ B, B.mT @ X_ref @ A)
    assert torch.allclose(sol.K, K_ref, rtol=1e-9, atol=1e-11)


def test_properties_residual_and_closed_loop_stability():
    A, B, Q, R = random_systems((20,), 4, 2, seed=3)
    sol = solve_dare(A, B, Q, R)
    X, K = sol.X, sol.K
    res = A.mT @ X @ A - A.mT @ X @ B @ K + Q - X
    assert torch.linalg.matrix_norm(res).max() < 1e-9 * torch.linalg.matrix_norm(X).max()
    rho = torch.linalg.eigvals(A - B @ K).abs().amax(-1)
    assert bool((rho < 1).all())
    assert bool((torch.linalg.eigvalsh(X) > 0).all())
    assert bool((sol.residual < 1e-12).all())


def test_broadcasting_shared_costs_and_batched_dynamics():
    A, B, _, _ = random_systems((2, 3), 3, 1, seed=5)
    Q, R = torch.eye(3, dtype=F64), torch.eye(1, dtype=F64)
    sol = solve_dare(A, B[:1], Q, R)  # B broadcasts over the first batch dim
    one = solve_dare(A[1, 2], B[0, 2], Q, R)
    assert sol.X.shape == (2, 3, 3, 3)
    assert torch.allclose(sol.X[1, 2], one.X, rtol=1e-12)


def test_near_unit_circle_converges():
    # Double integrator with a tiny input cost: closed-loop poles close to the unit circle.
    dt = 1e-3
    A = torch.tensor([[1.0, dt], [0.0, 1.0]], dtype=F64)
    B = torch.tensor([[0.0], [dt]], dtype=F64)
    sol = solve_dare(A, B, torch.diag(torch.tensor([1e-4, 0.0], dtype=F64)),
                     torch.eye(1, dtype=F64))
    assert bool(sol.ok)
    X_ref = scipy_dare(A, B, torch.diag(torch.tensor([1e-4, 0.0], dtype=F64)),
                       torch.eye(1, dtype=F64))
    assert torch.allclose(sol.X, X_ref, rtol=1e-7)
    assert int(sol.iterations) > 10


def test_undetectable_system_is_solved_like_scipy():
    # Issue 10, item 5: doubling from Q = 0 finds the non-stabilizing X = 0; the stabilizing
    # solution (scipy) is X = 3, K = 1.5, closed loop 0.5. The regularised retry finds it.
    one = torch.ones(1, 1, dtype=F64)
    A, B, Q, R = 2 * one, one, 0 * one, one
    sol = solve_dare(A, B, Q, R)
    X_ref = scipy_dare(A, B, Q, R)
    assert bool(sol.ok) and int(sol.status) == DareStatus.OK
    assert torch.allclose(X_ref, 3 * one, rtol=1e-12)
    assert torch.allclose(sol.X, X_ref, rtol=1e-12)
    assert torch.allclose(sol.K, 1.5 * one, rtol=1e-12)


def test_unobservable_mode_on_the_unit_circle_is_flagged():
    # A = 1, B = 1, Q = 0: every X = 0 solution leaves the closed loop at 1, and no stabilizing
    # solution exists (the regularised retry's Newton-Hewer gain halves every step).
    one = torch.ones(1, 1, dtype=F64)
    for newton_iter in (8, 100):
        sol = solve_dare(one, one, 0 * one, one, newton_iter=newton_iter)
        assert not bool(sol.ok)
        assert int(sol.status) != DareStatus.OK


def test_unstabilizable_system_is_flagged():
    one = torch.ones(1, 1, dtype=F64)
    for Q in (0 * one, one):
        sol = solve_dare(2 * one, 0 * one, Q, one)  # B = 0: the unstable mode is out of reach
        assert not bool(sol.ok)
    A = torch.diag(torch.tensor([2.0, 0.5], dtype=F64))
    B = torch.tensor([[0.0], [1.0]], dtype=F64)
    sol = solve_dare(A, B, torch.diag(torch.tensor([0.0, 1.0], dtype=F64)), torch.eye(1, dtype=F64))
    assert not bool(sol.ok)


def partly_undetectable_systems(batch, n, m, hidden, seed):
    """Stabilizable systems whose first ``hidden`` coordinates span an unstable mode (or
    modes) that Q does not see, exactly: ``A = [[A_h, A_hv], [0, A_v]]`` (so that span is
    A-invariant) with eigenvalues of A_h of modulus in [1.5, 2.5] and of A_v in [0.2, 0.8],
    ``Q = diag(0, Q_v)`` with Q_v PD; R PD; random B whose hidden rows are orthonormal
    (``hidden <= m``), so that the hidden modes are well controllable and scipy, the
    reference, is accurate (a near-singular B_h gives X ~ 1e5 and scipy residuals ~ 1e-8)."""
    g = torch.Generator().manual_seed(seed)

    def block(k, low, high):  # V diag(+-lam) V^T, V orthogonal
        V, _ = torch.linalg.qr(torch.randn(batch, k, k, generator=g, dtype=F64))
        sign = torch.where(torch.rand(batch, k, generator=g) < 0.5, -1.0, 1.0).to(F64)
        lam = low + (high - low) * torch.rand(batch, k, generator=g, dtype=F64)
        return V @ torch.diag_embed(sign * lam) @ V.mT

    v = n - hidden
    A = torch.zeros(batch, n, n, dtype=F64)
    A[:, :hidden, :hidden] = block(hidden, 1.5, 2.5)
    A[:, hidden:, hidden:] = block(v, 0.2, 0.8)
    A[:, :hidden, hidden:] = 0.5 * torch.randn(batch, hidden, v, generator=g, dtype=F64)
    B = torch.randn(batch, n, m, generator=g, dtype=F64)
    B[:, :hidden] = torch.linalg.qr(torch.randn(batch, m, m, generator=g, dtype=F64))[0][
        :, :hidden]
    Lq = torch.randn(batch, v, v, generator=g, dtype=F64)
    Q = torch.zeros(batch, n, n, dtype=F64)
    Q[:, hidden:, hidden:] = Lq @ Lq.mT / v + 0.1 * torch.eye(v, dtype=F64)
    Lr = torch.randn(batch, m, m, generator=g, dtype=F64)
    R = Lr @ Lr.mT / m + 0.1 * torch.eye(m, dtype=F64)
    return A, B, Q, R


@pytest.mark.parametrize("n,m,hidden", [(2, 1, 1), (3, 2, 2), (4, 2, 1), (6, 3, 2)])
def test_partly_undetectable_systems_are_solved_like_scipy(n, m, hidden):
    # Issue 10, item 5: an unstable mode unseen by Q stalls doubling at a non-stabilizing
    # solution; scipy finds the stabilizing one, and so must solve_dare.
    A, B, Q, R = partly_undetectable_systems(64, n, m, hidden, seed=40 + n)
    sol = solve_dare(A, B, Q, R)
    assert bool(sol.ok.all()), torch.bincount(sol.status, minlength=len(DareStatus))
    X_ref = scipy_dare(A, B, Q, R)
    rel = torch.linalg.matrix_norm(sol.X - X_ref) / torch.linalg.matrix_norm(X_ref)
    assert rel.max() < 1e-8
    for a, b, q, r, x in zip(*(t.numpy() for t in (A, B, Q, R, sol.X)), strict=True):
        res, rho = numpy_residual_and_rho(a, b, q, r, x)
        assert res < 1e-12 and rho < 1


def test_retried_element_leaves_its_neighbours_identical():
    # A failing element (undetectable, retried) and an unstabilizable one beside good ones:
    # the good ones' X, K and iteration counts equal solving them alone, bit for bit.
    A, B, Q, R = random_systems((3,), 2, 1, seed=41)
    U, P, W, _ = partly_undetectable_systems(1, 2, 1, 1, seed=42)
    A = torch.stack([A[0], U[0], A[1], torch.diag(torch.tensor([2.0, 0.5], dtype=F64)), A[2]])
    B = torch.stack([B[0], P[0], B[1], torch.tensor([[0.0], [1.0]], dtype=F64), B[2]])
    Q = torch.stack([Q[0], W[0], Q[1], Q[1], Q[2]])
    R = torch.stack([R[0], R[0], R[1], R[1], R[2]])
    sol = solve_dare(A, B, Q, R)
    assert sol.ok.tolist() == [True, True, True, False, True]
    for i in (0, 1, 2, 4):
        alone = solve_dare(A[i], B[i], Q[i], R[i])
        assert torch.equal(sol.X[i], alone.X) and torch.equal(sol.K[i], alone.K)
        assert int(sol.iterations[i]) == int(alone.iterations)
    assert torch.allclose(sol.X[1], scipy_dare(A[1], B[1], Q[1], R[1]), rtol=1e-10)


def test_unstabilizable_element_is_flagged_and_leaves_others_intact():
    A, B, Q, R = random_systems((4,), 2, 1, seed=7)
    good = solve_dare(A, B, Q, R)
    A_bad, B_bad = A.clone(), B.clone()
    A_bad[2] = torch.diag(torch.tensor([2.0, 0.5], dtype=F64))
    B_bad[2] = torch.tensor([[0.0], [1.0]], dtype=F64)  # unstable mode is uncontrollable
    sol = solve_dare(A_bad, B_bad, Q, R)
    assert sol.ok.tolist() == [True, True, False, True]
    assert sol.num_failed == 1
    keep = torch.tensor([0, 1, 3])
    assert torch.equal(sol.X[keep], good.X[keep])
    with pytest.raises(SolverError, match="1 of 4"):
        solve_dare(A_bad, B_bad, Q, R, throw=True)


def numpy_residual_and_rho(A, B, Q, R, X):
    """Relative DARE residual (the solver's definition) and rho(A - B K), computed in numpy."""
    K = np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A)
    AtXA = A.T @ X @ A
    res = AtXA - A.T @ X @ B @ K + Q - X
    scale = np.linalg.norm(Q) + np.linalg.norm(AtXA) + np.linalg.norm(X)
    return np.linalg.norm(res) / scale, np.abs(np.linalg.eigvals(A - B @ K)).max()


def assert_solved_like_scipy(A, B, Q, R, rtol):
    """Every element scipy solves to a small residual with a stabilizing gain must be ok,
    agree with scipy to ``rtol`` and have a residual near round-off and a stable closed loop.

    ``rtol`` allows for scipy's own error: on ill-conditioned data its residual reaches 1e-9.
    """
    sol = solve_dare(A, B, Q, R)
    X_ref = scipy_dare(A, B, Q, R)
    flat = [t.reshape(-1, *t.shape[-2:]).numpy() for t in (A, B, Q, R, X_ref, sol.X)]
    solvable = 0
    for a, b, q, r, x_ref, x in zip(*flat, strict=True):
        res_ref, rho_ref = numpy_residual_and_rho(a, b, q, r, x_ref)
        if not (res_ref < 1e-9 and rho_ref < 1):
            continue
        solvable += 1
        res, rho = numpy_residual_and_rho(a, b, q, r, x)
        assert res < 1e-11 and rho < 1
        assert np.linalg.norm(x - x_ref) <= rtol * np.linalg.norm(x_ref)
    assert solvable == A.shape[0]  # scipy solves all of them; none may be flagged
    assert bool(sol.ok.all()), torch.bincount(sol.status, minlength=len(DareStatus))


def test_ill_conditioned_q_is_not_flagged():
    # Issue 10: the relative change of X, dominated by Q's largest eigenvalue, stopped doubling
    # after one step; hundreds of 1000 such systems were flagged though scipy solves them.
    A, B, _, R = random_systems((1000,), 4, 2, seed=21)
    g = torch.Generator().manual_seed(22)
    U, _ = torch.linalg.qr(torch.randn(1000, 4, 4, generator=g, dtype=F64))
    Q = U @ torch.diag(torch.logspace(0, 10, 4, dtype=F64)) @ U.mT  # cond(Q) = 1e10
    Q = 0.5 * (Q + Q.mT)
    assert_solved_like_scipy(A, B, Q, R, rtol=1e-7)


def test_cheap_control_limit_is_solved():
    # Issue 10: with R = 1e-10 Q, 63 of 64 were flagged LARGE_RESIDUAL.
    A, B, Q, R = random_systems((64,), 4, 2, seed=23)
    assert_solved_like_scipy(A, B, Q, 1e-10 * R, rtol=1e-10)


def test_partly_undetectable_system_is_solved_like_scipy():
    # The unstable mode 2 is invisible to Q: doubling stalls at a solution that ignores it
    # (NOT_STABILIZING before the regularised retry); scipy's stabilizing X is the answer.
    A = torch.diag(torch.tensor([0.5, 2.0], dtype=F64))
    B = torch.ones(2, 1, dtype=F64)
    Q = torch.diag(torch.tensor([1.0, 0.0], dtype=F64))
    R = torch.eye(1, dtype=F64)
    sol = solve_dare(A, B, Q, R)
    assert int(sol.status) == DareStatus.OK
    assert torch.allclose(sol.X, scipy_dare(A, B, Q, R), rtol=1e-10)
    assert float(torch.linalg.eigvals(A - B @ sol.K).abs().max()) < 1


def test_not_converged_is_flagged():
    A, B, Q, R = random_systems((3,), 4, 2, seed=2)
    sol = solve_dare(A, B, Q, R, max_iter=1)
    assert not bool(sol.ok.any())
    assert bool((sol.status == DareStatus.NOT_CONVERGED).all())


def test_warm_start_matches_cold_solve():
    A, B, Q, R = random_systems((16,), 4, 2, seed=11)
    cold = solve_dare(A, B, Q, R)
    g = torch.Generator().manual_seed(0)
    A2 = A + 1e-3 * torch.randn(A.shape, generator=g, dtype=F64)
    X_ref = scipy_dare(A2, B, Q, R)
    K_ref = torch.linalg.solve(R + B.mT @ X_ref @ B, B.mT @ X_ref @ A2)
    warm = solve_dare(A2, B, Q, R, X0=cold.X)
    assert bool(warm.ok.all())
    assert torch.allclose(warm.X, X_ref, rtol=1e-8)
    warm_k = solve_dare(A2, B, Q, R, K0=cold.K)
    assert torch.allclose(warm_k.K, K_ref, rtol=1e-8, atol=1e-10)


def test_warm_start_that_is_not_stabilizing_falls_back():
    A, B, Q, R = random_systems((6,), 3, 1, seed=4)
    assert bool((torch.linalg.eigvals(A).abs().amax(-1) > 1).any())  # K = 0 fails for some
    zero_gain = torch.zeros(6, 1, 3, dtype=F64)  # not stabilizing for unstable A
    sol = solve_dare(A, B, Q, R, K0=zero_gain)
    assert bool(sol.ok.all())
    assert torch.allclose(sol.X, scipy_dare(A, B, Q, R), rtol=1e-8)


def test_float32_close_to_float64():
    A, B, Q, R = random_systems((10,), 4, 2, seed=8)
    A = 0.5 * A  # well-conditioned
    X_ref = scipy_dare(A, B, Q, R)
    s32 = solve_dare(*(t.float() for t in (A, B, Q, R)))
    assert s32.X.dtype == torch.float32
    assert bool(s32.ok.all())
    rel = torch.linalg.matrix_norm(s32.X.double() - X_ref) / torch.linalg.matrix_norm(X_ref)
    assert rel.max() < 1e-4


def test_lqr_gain_convenience():
    A, B, Q, R = random_systems((3,), 2, 1, seed=9)
    K, ok = lqr_gain(A, B, Q, R)
    X_ref = scipy_dare(A, B, Q, R)
    K_ref = torch.linalg.solve(R + B.mT @ X_ref @ B, B.mT @ X_ref @ A)
    assert torch.allclose(K, K_ref, rtol=1e-9, atol=1e-11) and bool(ok.all())


def test_gradcheck_float64():
    A, B, _, _ = random_systems((2,), 3, 2, seed=12)
    A = (0.7 * A).requires_grad_()
    B = B.requires_grad_()
    g = torch.Generator().manual_seed(1)
    Lq = torch.randn(2, 3, 3, generator=g, dtype=F64).requires_grad_()
    Lr = torch.randn(2, 2, 2, generator=g, dtype=F64).requires_grad_()

    def f(A, B, Lq, Lr):
        Q = Lq @ Lq.mT + 0.5 * torch.eye(3, dtype=F64)
        R = Lr @ Lr.mT + 0.5 * torch.eye(2, dtype=F64)
        sol = solve_dare(A, B, Q, R)
        return sol.X, sol.K

    assert torch.autograd.gradcheck(f, (A, B, Lq, Lr))


def test_gradients_match_scipy_finite_differences():
    A, B, Q, R = random_systems((), 3, 1, seed=13)
    A = A.requires_grad_()
    W = torch.randn(3, 3, generator=torch.Generator().manual_seed(2), dtype=F64)
    loss = (solve_dare(A, B, Q, R).X * W).sum()
    (grad,) = torch.autograd.grad(loss, A)
    h = 1e-6
    fd = torch.zeros(3, 3, dtype=F64)
    for i in range(3):
        for j in range(3):
            E = torch.zeros(3, 3, dtype=F64)
            E[i, j] = h
            up = (scipy_dare(A.detach() + E, B, Q, R) * W).sum()
            down = (scipy_dare(A.detach() - E, B, Q, R) * W).sum()
            fd[i, j] = (up - down) / (2 * h)
    assert torch.allclose(grad, fd, rtol=1e-5, atol=1e-6)


def test_gradient_of_failed_element_is_zero_and_others_unaffected():
    A, B, Q, R = random_systems((3,), 2, 1, seed=14)
    A = A.clone()
    A[1] = torch.diag(torch.tensor([2.0, 0.5], dtype=F64))
    B = B.clone()
    B[1] = torch.tensor([[0.0], [1.0]], dtype=F64)
    A.requires_grad_()
    sol = solve_dare(A, B, Q, R)
    (grad,) = torch.autograd.grad(sol.X.sum(), A)
    assert bool(torch.isfinite(grad).all())
    assert torch.equal(grad[1], torch.zeros(2, 2, dtype=F64))
    alone = A.detach()[0].clone().requires_grad_()
    (g0,) = torch.autograd.grad(solve_dare(alone, B[0], Q[0], R[0]).X.sum(), alone)
    assert torch.allclose(grad[0], g0, rtol=1e-10)


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(A=torch.eye(2, 3, dtype=F64)), "A must be square"),
        (dict(B=torch.ones(3, 1, dtype=F64)), r"B must have shape \(\*batch, 2, m\)"),
        (dict(Q=torch.eye(3, dtype=F64)), r"Q must have shape \(\*batch, 2, 2\)"),
        (dict(R=torch.eye(2, dtype=F64)), r"R must have shape \(\*batch, 1, 1\)"),
        (dict(A=torch.ones(4, 2, 2, dtype=F64), B=torch.ones(3, 2, 1, dtype=F64)),
         "batch shapes do not broadcast"),
        (dict(A=torch.tensor([[1.0, float("nan")], [0.0, 1.0]], dtype=F64)), "A has non-finite"),
        (dict(Q=torch.tensor([[1.0, 0.5], [0.0, 1.0]], dtype=F64)), "Q must be symmetric"),
        (dict(Q=-torch.eye(2, dtype=F64)), "Q must be positive semi-definite"),
        (dict(R=torch.zeros(1, 1, dtype=F64)), "R must be positive definite"),
        (dict(R=torch.eye(1, dtype=torch.float32)), "share one dtype"),
    ],
)
def test_bad_input_names_the_argument(change, match):
    args = dict(A=torch.eye(2, dtype=F64), B=torch.ones(2, 1, dtype=F64),
                Q=torch.eye(2, dtype=F64), R=torch.eye(1, dtype=F64))
    args.update(change)
    with pytest.raises(InputError, match=match):
        solve_dare(**args)


def test_array_likes_are_float64_and_other_types_a_type_error():
    """numpy arrays and nested lists are taken as float64 (scipy is the reference); a
    string or a number is refused naming the argument; mixing them with float32 tensors is
    the dtype error of mixed tensors."""
    A, B = np.array([[1.0, 0.1], [0.0, 1.0]]), [[0.0], [0.1]]
    sol = solve_dare(A, B, np.eye(2).tolist(), np.eye(1))
    np.testing.assert_allclose(sol.X.numpy(), scipy.linalg.solve_discrete_are(
        A, np.array(B), np.eye(2), np.eye(1)), rtol=1e-10)
    assert sol.X.dtype == torch.float64
    with pytest.raises(TypeError, match="A must be a torch.Tensor, numpy array or nested list"):
        solve_dare("eye", torch.ones(2, 1), torch.eye(2), torch.eye(1))
    with pytest.raises(InputError, match="B must be real numbers in rows of equal length"):
        solve_dare(A, [[0.0], [0.1, 2.0]], np.eye(2), np.eye(1))
    with pytest.raises(InputError, match="must share one dtype"):
        solve_dare(np.eye(2), torch.ones(2, 1), torch.eye(2), torch.eye(1))


def test_symmetry_tolerance_scales_with_the_matrix():
    # A large Q with round-off asymmetry of relative size 1e-15 is accepted.
    Q = 1e6 * torch.eye(2, dtype=F64)
    Q[0, 1] = 1e-9
    sol = solve_dare(torch.eye(2, dtype=F64), torch.eye(2, dtype=F64), Q, torch.eye(2, dtype=F64))
    assert bool(sol.ok)


def test_large_systems_run_on_the_torch_path(backend):
    # n = 17 exceeds the kernel's fixed-size arrays; the torch path solves it either way.
    A, B, Q, R = random_systems((2,), 17, 2, seed=31)
    sol = solve_dare(0.3 * A, B, Q, R)
    assert bool(sol.ok.all())
    assert torch.allclose(sol.X, scipy_dare(0.3 * A, B, Q, R), rtol=1e-9)


def test_backend_switch_and_fallback_warn_once(backend, monkeypatch):
    A, B, Q, R = random_systems((3,), 2, 1, seed=32)
    X_ref = scipy_dare(A, B, Q, R)
    monkeypatch.setattr(riccati_kernel.KERNEL, "state", {"loaded": False, "warned": set(),
                                                         "error": RuntimeError("no compiler"),
                                                         "default": None})
    monkeypatch.setenv("BCR_RICCATI_BACKEND", "auto")
    with pytest.warns(RuntimeWarning, match="kernel unavailable .no compiler.; solve_dare runs "
                                            "the pure-torch solver"):
        sol = solve_dare(A, B, Q, R)
    assert torch.allclose(sol.X, X_ref, rtol=1e-10)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once: the second solve is silent
        solve_dare(A, B, Q, R)
        solve_dare(A, B, Q, R, kernel="torch")  # asked for: no warning
    with pytest.raises(RuntimeError, match="kernel='cpp' but the Riccati kernel"):
        solve_dare(A, B, Q, R, kernel="cpp")
    with pytest.raises(InputError, match="kernel: expected one of auto, cpp, torch, got 'f'"):
        solve_dare(A, B, Q, R, kernel="f")
    # The variable is the process default, read once: a new value is seen by a new reading.
    monkeypatch.setitem(riccati_kernel.KERNEL.state, "default", None)
    monkeypatch.setenv("BCR_RICCATI_BACKEND", "torch")
    with pytest.warns(RuntimeWarning, match="BCR_RICCATI_BACKEND=torch"):
        solve_dare(A, B, Q, R)
    monkeypatch.setitem(riccati_kernel.KERNEL.state, "default", None)
    monkeypatch.setenv("BCR_RICCATI_BACKEND", "fortran")
    with pytest.raises(InputError, match="BCR_RICCATI_BACKEND must be one of auto, cpp, torch"):
        solve_dare(A, B, Q, R)


def test_float32_and_broadcast_shared_costs(backend):
    # Shared (unbatched) Q and R and a batch-1 B reach the kernel without copies; float32
    # inputs come back as float32.
    A, B, _, _ = random_systems((4, 3), 3, 2, seed=33)
    Q, R = torch.eye(3, dtype=F64), torch.eye(2, dtype=F64)
    sol = solve_dare(0.5 * A, B[:1, :1], Q, R)
    assert sol.X.shape == (4, 3, 3, 3) and bool(sol.ok.all())
    X_ref = scipy_dare(0.5 * A, B[:1, :1].expand(4, 3, 3, 2), Q.expand(4, 3, 3, 3),
                       R.expand(4, 3, 2, 2))
    assert torch.allclose(sol.X, X_ref, rtol=1e-10)
    s32 = solve_dare(*(t.float() for t in (0.5 * A, B[:1, :1], Q, R)))
    assert s32.X.dtype == s32.K.dtype == torch.float32 and bool(s32.ok.all())
    assert torch.allclose(s32.X.double(), X_ref, rtol=1e-4)


def test_a_closed_loop_on_the_unit_circle_is_never_reported_stable(backend):
    """Q = 0 on a non-normal rotation: no stabilising solution exists (every mode is unseen
    and on the unit circle); X = 0, K = 0 leaves the loop at rho = 1, which round-off puts a
    hair inside. None of 200 may be ok; the eigenvalues (numpy) are the reference."""
    rng = np.random.default_rng(0)
    theta = rng.uniform(0.1, np.pi - 0.1, 200)
    rotation = np.stack([np.stack([np.cos(theta), -np.sin(theta)], -1),
                         np.stack([np.sin(theta), np.cos(theta)], -1)], -2)
    S = np.tile(np.eye(2), (200, 1, 1))
    S[:, 0, 1] = rng.uniform(0, 3, 200)  # non-normal
    A = torch.from_numpy(S @ rotation @ np.linalg.inv(S))
    B = torch.from_numpy(rng.normal(size=(200, 2, 1)))
    sol = solve_dare(A, B, torch.zeros(2, 2, dtype=F64), torch.eye(1, dtype=F64))
    radius = np.abs(np.linalg.eigvals((A - B @ sol.K).numpy())).max(-1)
    assert not bool(sol.ok.any()), f"{int(sol.ok.sum())} reported ok, rho {radius[sol.ok]}"
    assert (sol.status[~sol.ok] != 0).all()


# ---------------------------------------------------------------- the DAREX benchmark collection
# Against the closed-form solution where the collection gives one: at least as accurate as
# scipy's solve_discrete_are (10x its error, floor 1e-13). Elsewhere against scipy, within a
# tolerance per case: 1e-13 by default; example 8 (an eigenvalue of A at -0.999982, so a
# closed-loop pole near the unit circle) 1e-11, where both solvers are less sure.
DAREX_AGAINST_SCIPY_TOL = {8: 1e-11}


@pytest.mark.parametrize("number", darex.NUMBERS)
def test_darex_collection(number, backend):
    """Every example of the collection with R > 0, on both kernel paths (example 15, n = 100,
    runs on the torch path under either: the compiled kernel takes n, m <= 16)."""
    case = darex.example(number)
    A, B, Q, R = (torch.from_numpy(np.ascontiguousarray(t)) for t in
                  (case.A, case.B, case.Q, case.R))
    sol = solve_dare(A, B, Q, R)
    assert bool(sol.ok)
    X = sol.X.numpy()
    scipy_X = scipy.linalg.solve_discrete_are(case.A, case.B, case.Q, case.R)
    if case.exact is not None:
        scale = np.linalg.norm(case.exact)
        scipy_error = np.linalg.norm(scipy_X - case.exact) / scale
        error = np.linalg.norm(X - case.exact) / scale
        assert error <= max(10 * scipy_error, 1e-13), (error, scipy_error)
    else:
        error = np.linalg.norm(X - scipy_X) / np.linalg.norm(scipy_X)
        assert error <= DAREX_AGAINST_SCIPY_TOL.get(number, 1e-13), error
    cross = case.A.T @ X @ case.B
    residual = (case.A.T @ X @ case.A - X + case.Q
                - cross @ np.linalg.solve(case.R + case.B.T @ X @ case.B, cross.T))
    assert np.linalg.norm(residual) <= 1e-13 * max(1.0, np.linalg.norm(X))
    closed = case.A - case.B @ sol.K.numpy()
    assert np.abs(np.linalg.eigvals(closed)).max() < 1.0


@pytest.mark.parametrize("torch_threads", [2, 4])
def test_solves_under_several_threads_and_concurrent_callers(backend, torch_threads):
    """With several torch threads, and from four Python threads at once, a batch solve gives
    the bits of one thread, run alone."""
    import concurrent.futures

    systems = [random_systems((64,), 4, 2, seed=seed) for seed in range(4)]
    alone = [solve_dare(*s) for s in systems]
    previous = torch.get_num_threads()
    torch.set_num_threads(torch_threads)
    try:
        with concurrent.futures.ThreadPoolExecutor(4) as pool:
            together = list(pool.map(lambda s: solve_dare(*s), systems))
    finally:
        torch.set_num_threads(previous)
    for a, b in zip(alone, together, strict=True):
        assert torch.equal(a.X, b.X) and torch.equal(a.K, b.K) and torch.equal(a.ok, b.ok)


def _general_path_copy(t):
    """The same values in a non-contiguous layout: solve_dare takes its general path."""
    return t.mT.contiguous().mT if t.dim() >= 2 and t.shape[-1] > 1 else t.unsqueeze(-1)[..., 0]


@pytest.mark.parametrize("layout", ["single", "batch shared Q R", "batch per-run Q R"])
def test_the_fast_path_gives_the_general_paths_numbers_and_scipys(backend, layout):
    """Canonical float64 inputs go straight to the kernel; same statuses and bits as the
    general path (the same values laid out so that it is taken), and scipy's X."""
    A, B, Q, R = random_systems((5,), 4, 2, seed=11)
    if layout == "single":
        A, B, Q, R = A[0], B[0], Q[0], R[0]
    elif layout == "batch shared Q R":
        Q, R = Q[0], R[0]
    fast = solve_dare(A, B, Q, R)
    general = solve_dare(*(_general_path_copy(t) for t in (A, B, Q, R)))
    for name in ("X", "K", "ok", "status", "residual", "iterations"):
        got, want = getattr(fast, name), getattr(general, name)
        assert got.shape == want.shape and got.dtype == want.dtype, name
        assert torch.equal(got, want), name
    Qb = Q.expand(A.shape) if Q.dim() < A.dim() else Q
    Rb = R.expand(*A.shape[:-2], 2, 2) if R.dim() < A.dim() else R
    torch.testing.assert_close(fast.X, scipy_dare(A, B, Qb, Rb), rtol=1e-9, atol=1e-10)


def test_the_fast_path_refuses_bad_values_as_the_general_path_does(backend):
    A, B, Q, R = random_systems((), 3, 1, seed=2)
    bad_q = Q.clone()
    bad_q[0, 1] += 1.0  # not symmetric
    with pytest.raises(InputError, match="Q must be symmetric"):
        solve_dare(A, B, bad_q, R)
    bad_a = A.clone()
    bad_a[1, 1] = float("nan")
    with pytest.raises(InputError, match="A has non-finite entries"):
        solve_dare(bad_a, B, Q, R)


def test_canonical_inputs_take_the_fast_path_and_others_do_not(backend, monkeypatch):
    """Under the compiled kernel a canonical call never reaches the general path's input
    handling; a non-contiguous one does (under torch every call does)."""
    import bcr_torch.control.riccati as riccati

    calls = []
    general = riccati._check_inputs
    monkeypatch.setattr(riccati, "_check_inputs", lambda *a: calls.append(1) or general(*a))
    A, B, Q, R = random_systems((3,), 4, 2, seed=5)
    solve_dare(A, B, Q, R)
    solve_dare(A[0], B[0], Q[0], R[0])
    assert len(calls) == (0 if backend == "cpp" else 2)
    solve_dare(A.mT.contiguous().mT, B, Q, R)
    assert len(calls) == (1 if backend == "cpp" else 3)


class _TaggedTensor(torch.Tensor):
    """A tensor subclass: its calls must keep their own dispatch (the general path)."""


@pytest.mark.parametrize("variant", ["subclass", "parameter", "requires grad", "float32",
                                     "batched B shared A"])
def test_non_canonical_inputs_go_the_general_way_with_scipys_answer(backend, variant,
                                                                    monkeypatch):
    """Each way of not being canonical (the binding checks them all in C++) reaches the
    general path's input handling, and the answer is still scipy's. A Parameter without a
    gradient is a plain tensor to torch's own fast paths (no dispatch of its own), and so
    to this one."""
    import bcr_torch.control.riccati as riccati

    calls = []
    general = riccati._check_inputs
    monkeypatch.setattr(riccati, "_check_inputs", lambda *a: calls.append(1) or general(*a))
    A, B, Q, R = random_systems((3,), 4, 2, seed=6)
    X_ref = scipy_dare(A, B, Q, R)
    if variant == "subclass":
        A = A.as_subclass(_TaggedTensor)
    elif variant == "parameter":
        A = torch.nn.Parameter(A, requires_grad=False)
    elif variant == "requires grad":
        A = A.clone().requires_grad_(True)
    elif variant == "float32":
        A, B, Q, R = (t.float() for t in (A, B, Q, R))
    else:  # one A for a batch of B: broadcasting, which the general path does
        A, X_ref = A[0], scipy_dare(A[0].expand(3, 4, 4), B, Q, R)
    sol = solve_dare(A, B, Q, R)
    assert len(calls) == (0 if variant == "parameter" and backend == "cpp" else 1)
    tol = 1e-4 if variant == "float32" else 1e-9
    torch.testing.assert_close(sol.X.detach().double(), X_ref, rtol=tol, atol=tol)
    assert bool(sol.ok.all())


def test_negative_views_are_read_as_their_values(backend):
    """A negative view (``torch._neg_view``, or ``z.conj().imag``) keeps its memory unnegated:
    the binding must not read it raw. K of a negated A is minus K of A (X is the same) and a
    Q that is negative definite through its view is refused, both as for the materialised
    tensor and against scipy."""
    A, B, Q, R = random_systems((), 3, 1, seed=4)
    sol = solve_dare(torch._neg_view(A), B, Q, R)
    assert torch._neg_view(A).is_neg()
    torch.testing.assert_close(sol.X, scipy_dare(-A, B, Q, R), rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(sol.K, solve_dare(-A, B, Q, R).K, rtol=1e-12, atol=1e-12)
    one = torch.ones(1, 1, dtype=torch.float64)
    minus_one = torch.complex(torch.zeros_like(one), one).conj().imag  # -1 through the view
    assert minus_one.is_neg() and minus_one.is_contiguous()
    with pytest.raises(InputError, match="Q must be positive semi-definite"):
        solve_dare(0.9 * one, one, minus_one, one)


def test_functorch_and_inference_tensors_get_the_plain_answer(backend):
    """Tensors the dispatcher must unwrap first (functionalize) take the general path and get
    scipy's gain; inference tensors are plain and get it too."""
    A, B, Q, R = random_systems((2,), 3, 1, seed=8)
    K_ref = solve_dare(A, B, Q, R, kernel="torch").K
    got = torch.func.functionalize(lambda a: solve_dare(a, B, Q, R).K)(A)
    torch.testing.assert_close(got, K_ref, rtol=1e-9, atol=1e-10)
    with torch.inference_mode():
        A_inf, B_inf, Q_inf, R_inf = (t.clone() for t in (A, B, Q, R))
        got = solve_dare(A_inf, B_inf, Q_inf, R_inf)
    torch.testing.assert_close(got.K, K_ref, rtol=1e-9, atol=1e-10)


def test_a_large_canonical_solve_lets_other_threads_run(backend):
    """The binding solves without the GIL: a thread that counts while a large batch solves
    gets to count (with the GIL held through the solve it would not run at all)."""
    import threading

    if backend != "cpp":
        pytest.skip("the binding is the compiled kernel's")

    A, B, Q, R = random_systems((20000,), 6, 3, seed=9)
    ticks, done = [0], threading.Event()

    def count():
        while not done.is_set():
            ticks[0] += 1

    thread = threading.Thread(target=count)
    thread.start()
    try:
        start = ticks[0]
        solve_dare(A, B, Q, R, validate=False)
        during = ticks[0] - start
    finally:
        done.set()
        thread.join()
    assert during > 0


def test_bad_shapes_and_non_tensors_raise_the_general_paths_errors(backend):
    """The fast path never turns a bad argument into a deep error: 1-d operands and a
    mismatched R reach the general path, which names the argument; a numpy A is the general
    path's to convert, and gets scipy's answer."""
    A, B, Q, R = random_systems((), 3, 1, seed=3)
    with pytest.raises(InputError, match="A"):
        solve_dare(A[0], B, Q, R)
    torch.testing.assert_close(solve_dare(A.numpy(), B, Q, R).X, scipy_dare(A, B, Q, R),
                               rtol=1e-9, atol=1e-10)
    with pytest.raises(InputError, match="R"):
        solve_dare(A, B, Q, torch.eye(2, dtype=torch.float64))


@pytest.mark.parametrize("option, value, match", [
    ("max_iter", 0, r"max_iter: expected an int >= 1, got 0"),
    ("max_iter", -1, r"max_iter: expected an int >= 1, got -1"),
    ("max_iter", 2.5, r"max_iter: expected an int >= 1, got 2.5"),
    ("newton_iter", -1, r"newton_iter: expected an int >= 0, got -1"),
    ("tol", float("nan"), r"tol: expected a positive number, got nan"),
    ("tol", -1.0, r"tol: expected a positive number, got -1.0"),
    ("residual_tol", float("nan"), r"residual_tol: expected a positive number, got nan"),
    ("residual_tol", 0.0, r"residual_tol: expected a positive number, got 0.0"),
])
def test_bad_budgets_and_tolerances_name_the_option(backend, option, value, match):
    """They used to come back as ok=False for every element (max_iter, tol) or, for a NaN
    residual_tol, as ok=True with the residual check off."""
    A, B, Q, R = random_systems((3,), 3, 1, seed=4)
    assert bool(solve_dare(A, B, Q, R).ok.all())  # the kernel (when chosen) is loaded
    with pytest.raises(InputError, match=match):
        solve_dare(A, B, Q, R, **{option: value})


def test_a_system_without_states_or_inputs_is_refused(backend):
    solve_dare(*random_systems((), 2, 1, seed=4))  # the fast path is warm
    eye = torch.eye(1, dtype=F64)
    with pytest.raises(InputError, match=r"A, B: expected at least one state and one input"):
        solve_dare(torch.zeros(0, 0, dtype=F64), torch.zeros(0, 1, dtype=F64),
                   torch.zeros(0, 0, dtype=F64), eye)
    with pytest.raises(InputError, match=r"A, B: expected at least one state and one input"):
        solve_dare(eye, torch.zeros(1, 0, dtype=F64), eye, torch.zeros(0, 0, dtype=F64))
