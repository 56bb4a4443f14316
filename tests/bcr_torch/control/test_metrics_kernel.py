"""stationary_cost J(K) on both backends (the compiled ``bcr_torch::stationary_cost`` and the
pure-torch path) against scipy's Lyapunov solver and closed forms."""

import math

import numpy as np
import pytest
import scipy.linalg
import torch

from bcr_torch.control import metrics, riccati_kernel
from bcr_torch.control.metrics import stationary_cost
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import build_task
from tests.kernels import switched_backend

F64 = torch.float64


@pytest.fixture(autouse=True, params=["cpp", "torch"])
def backend(request, monkeypatch):
    """Each kernel choice as the process default; counts the kernel's calls."""
    calls = []
    kernel = metrics._stationary_cost_kernel

    def counted(*args):
        calls.append(args[0].shape)
        return kernel(*args)

    monkeypatch.setattr(metrics, "_stationary_cost_kernel", counted)
    with switched_backend(riccati_kernel.KERNEL, request.param):
        yield request.param, calls


def scipy_cost(F, G, Q, R, K, noise):
    """J = trace(P noise), P = Q + K'RK + Acl' P Acl (scipy), or inf if rho(Acl) >= 1."""
    closed = F - G @ K
    if max(abs(np.linalg.eigvals(closed))) >= 1:
        return math.inf
    P = scipy.linalg.solve_discrete_lyapunov(closed.T, Q + K.T @ R @ K)
    return float(np.trace(P @ noise))


def random_problem(g, n, m, radius):
    """F, G, Q, R, K with the closed loop scaled to spectral radius ``radius``; noise PSD."""
    G = g.normal(size=(n, m))
    K = g.normal(size=(m, n)) * 0.3
    closed = g.normal(size=(n, n))
    closed *= radius / max(abs(np.linalg.eigvals(closed)))
    F = closed + G @ K
    Lq, Lr, W = g.normal(size=(n, n)), g.normal(size=(m, m)), g.normal(size=(n, n))
    return F, G, Lq @ Lq.T + 0.1 * np.eye(n), Lr @ Lr.T + 0.1 * np.eye(m), K, W @ W.T


@pytest.mark.parametrize("n, m", [(1, 1), (2, 2), (3, 1), (4, 2), (5, 3), (8, 2), (9, 2)])
def test_a_batch_agrees_with_scipy(n, m, backend):
    """Per-run F, G, Q, R, K and noise; stable (rho up to 0.999) and unstable runs mixed.
    n = 9 is beyond the kernel's arrays: the torch path on either backend."""
    g = np.random.default_rng(n * 10 + m)
    radii = [0.3, 0.9, 0.999, 1.01, 2.0, 0.6]
    problems = [random_problem(g, n, m, r) for r in radii]
    stacked = [torch.tensor(np.stack(p), dtype=F64) for p in zip(*problems, strict=True)]
    J = stationary_cost(*stacked)
    for j, problem, radius in zip(J.tolist(), problems, radii, strict=True):
        expected = scipy_cost(*problem)
        if radius >= 1:
            assert math.isinf(j) and math.isinf(expected)
        else:
            # J grows like 1 / (1 - rho^2): the relative error bound grows with it.
            assert j == pytest.approx(expected, rel=1e-11 / (1 - radius))
    kernel_ran = backend[0] == "cpp" and n <= metrics.KERNEL_MAX_STATES
    assert bool(backend[1]) == kernel_ran


def test_shared_matrices_and_a_two_dimensional_batch_agree_with_scipy(backend):
    """F, G, Q, R, noise shared (unbatched) or expanded, K per element of a (3, 4) batch."""
    g = np.random.default_rng(7)
    F, G, Q, R, _, noise = random_problem(g, 4, 2, 0.5)
    K = g.normal(size=(3, 4, 2, 4)) * 0.05
    t = [torch.tensor(v, dtype=F64) for v in (F, G, Q, R, K, noise)]
    expanded = [t[0].expand(3, 4, 4, 4), t[1], t[2].expand(3, 4, 4, 4), t[3], t[4],
                t[5].expand(4, 4, 4)]
    for args in (t, expanded):
        J = stationary_cost(*args)
        assert J.shape == (3, 4)
        for i in range(3):
            for j in range(4):
                expected = scipy_cost(F, G, Q, R, K[i, j], noise)
                assert float(J[i, j]) == pytest.approx(expected, rel=1e-11)


@pytest.mark.parametrize("a, b, k", [(0.9, 1.0, 0.0), (1.2, 0.5, 1.0), (-0.5, 2.0, -0.2),
                                     (1.2, 0.5, 0.4)])
def test_a_scalar_plant_has_the_closed_form(a, b, k, backend):
    q, r, var = 2.0, 0.5, 0.3
    s = [torch.tensor([[v]], dtype=F64) for v in (a, b, q, r, k, var)]
    J = float(stationary_cost(*s))
    closed = (a - b * k) ** 2
    if closed >= 1:
        assert math.isinf(J)
    else:
        assert J == pytest.approx((q + r * k * k) * var / (1 - closed), rel=1e-13)


def test_a_unit_eigenvalue_and_a_non_finite_gain_give_inf(backend):
    """The point mass with K = 0 (a Jordan block at 1, singular noise) is not stable; a NaN
    or inf gain is not either; the other runs keep their finite cost."""
    cfg = load_config("pointmass", ["runs=4"])
    task = build_task(cfg)
    B, n, m = 4, task.state_dim, task.control_dim
    K = task.optimal.K.clone()
    K[0] = 0.0
    K[1, 0, 0] = math.nan
    K[2, 1, 3] = math.inf
    plant = task.plant
    J = stationary_cost(plant.F.expand(B, n, n), plant.G.expand(B, n, m),
                        task.Q.expand(B, n, n), task.R.expand(B, m, m), K,
                        plant.noise_cov.expand(B, n, n))
    assert math.isinf(J[0]) and math.isinf(J[1]) and math.isinf(J[2])
    assert float(J[3]) == pytest.approx(float(task.optimal_cost[3]), rel=1e-11)


def test_an_asymmetric_noise_counts_by_its_symmetric_part(backend):
    """J is linear in the noise and trace(P N) = 0 for antisymmetric N: only (W + W')/2
    matters, on both paths."""
    g = np.random.default_rng(11)
    F, G, Q, R, K, noise = random_problem(g, 3, 2, 0.8)
    skew = g.normal(size=(3, 3))
    skew = skew - skew.T
    t = [torch.tensor(v, dtype=F64) for v in (F, G, Q, R, K)]
    J = float(stationary_cost(*t, torch.tensor(noise + skew, dtype=F64)))
    assert J == pytest.approx(scipy_cost(F, G, Q, R, K, noise), rel=1e-11)


def test_float32_and_gradients_take_the_torch_path(backend):
    g = np.random.default_rng(5)
    problem = random_problem(g, 3, 1, 0.7)
    expected = scipy_cost(*problem)
    J32 = stationary_cost(*[torch.tensor(v, dtype=torch.float32) for v in problem])
    assert J32.dtype == torch.float32 and float(J32) == pytest.approx(expected, rel=1e-4)
    t = [torch.tensor(v, dtype=F64) for v in problem]
    t[4].requires_grad_(True)
    J = stationary_cost(*t)
    J.backward()
    assert float(J.detach()) == pytest.approx(expected, rel=1e-11)
    assert bool(torch.isfinite(t[4].grad).all())
    assert not backend[1]  # neither reached the kernel


def test_the_kernel_gives_the_torch_paths_costs_on_point_mass_gains(backend):
    """100 point-mass gains c L* (1 + 0.3 e), c from -0.5 (unstable) to 3: the same stable
    runs (one stability decision) and costs to round-off."""
    cfg = load_config("pointmass")
    task = build_task(cfg)
    B, n, m = task.num_runs, task.state_dim, task.control_dim
    g = torch.Generator().manual_seed(0)
    c = torch.linspace(-0.5, 3, B, dtype=F64)[:, None, None]
    K = c * task.optimal.K * (1 + 0.3 * torch.randn(B, m, n, generator=g, dtype=F64))
    plant = task.plant
    args = (plant.F.expand(B, n, n), plant.G.expand(B, n, m), task.Q.expand(B, n, n),
            task.R.expand(B, m, m), K, plant.noise_cov.expand(B, n, n))
    J = stationary_cost(*args)
    reference = stationary_cost(*args, kernel="torch")
    assert torch.equal(torch.isinf(J), torch.isinf(reference))
    assert 10 < int(torch.isfinite(J).sum()) < B  # both kinds of run are there
    finite = torch.isfinite(J)
    torch.testing.assert_close(J[finite], reference[finite], rtol=1e-12, atol=0)


def test_a_loop_within_round_off_of_instability_keeps_the_torch_paths_number(backend):
    """rho = 1 - 1e-9 .. 1 - 1e-15 (J up to ~1e15, decided by round-off): the kernel leaves
    these to the torch path, so they are its numbers exactly; a well-conditioned run beside
    them still agrees with the closed form."""
    rho = torch.tensor([0.5, 1 - 1e-9, 1 - 1e-12, 1 - 1e-15], dtype=F64)
    F = torch.diag_embed(torch.stack([rho, 0.3 * torch.ones(4, dtype=F64)], -1))
    F[:, 0, 1] = 0.7  # non-normal
    G, K = torch.eye(2, dtype=F64).expand(4, 2, 2), torch.zeros(4, 2, 2, dtype=F64)
    Q, R, noise = torch.eye(2, dtype=F64), torch.eye(2, dtype=F64), torch.eye(2, dtype=F64)
    J = stationary_cost(F, G, Q, R, K, noise)
    reference = stationary_cost(F, G, Q, R, K, noise, kernel="torch")
    assert torch.equal(J[1:], reference[1:])
    assert float(J[0]) == pytest.approx(scipy_cost(*(t[0].numpy() for t in (
        F, G, Q.expand(4, 2, 2), R.expand(4, 2, 2), K, noise.expand(4, 2, 2)))), rel=1e-13)
    assert bool(torch.isfinite(J).all()) and float(J[1]) > 1e8


def test_the_stability_verdict_agrees_with_numpys_eigenvalues(backend):
    """2000 random closed loops (n = 1..6), spectral radius 0.5-1.5 and within 1e-3..1e-9 of
    1 on either side, some with a pair lambda_i lambda_j = 1 (unstable, a singular Stein
    system): J is finite exactly where numpy's eigenvalues give rho < 1, and agrees with
    scipy's Lyapunov solve there. The kernel decides by the Lyapunov inertia test and leaves
    what it cannot decide cleanly to torch's eigenvalues."""
    g = np.random.default_rng(2026)
    gaps = np.array([0.5, 0.2, 0.05, 1e-3, 1e-6, 1e-9])
    for n in range(1, 7):
        count = 333 if n > 1 else 335
        closed = g.normal(size=(count, n, n))
        rho = np.abs(np.linalg.eigvals(closed)).max(-1)
        target = 1 + g.choice(gaps, count) * g.choice([-1.0, 1.0], count)
        closed *= (target / rho)[:, None, None]
        if n >= 2:  # eigenvalues 2 and 1/2 (and the rest inside): unstable, singular Stein
            pair = closed[:40]
            basis = g.normal(size=(40, n, n))
            diag = np.zeros((40, n, n))
            diag[:, 0, 0], diag[:, 1, 1] = 2.0, 0.5
            for j in range(2, n):
                diag[:, j, j] = g.uniform(-0.9, 0.9, 40)
            pair[:] = basis @ diag @ np.linalg.inv(basis)
        eye = np.broadcast_to(np.eye(n), closed.shape)
        t = [torch.tensor(v, dtype=F64) for v in (closed, eye, eye, np.eye(n)[None],
                                                    np.zeros((1, n, n)), eye)]
        J = stationary_cost(*t[:3], t[3].expand(count, n, n), t[4].expand(count, n, n),
                            t[5])
        radius = np.abs(np.linalg.eigvals(closed)).max(-1)
        clear = np.abs(radius - 1) > 1e-7  # numpy's own verdict is round-off closer in
        assert np.array_equal(np.isfinite(J.numpy())[clear], (radius < 1)[clear]), n
        for i in np.flatnonzero(clear & (radius < 1 - 1e-2))[:20]:
            expected = scipy_cost(closed[i], np.eye(n), np.eye(n), np.eye(n), np.zeros((n, n)),
                                  np.eye(n))
            assert float(J[i]) == pytest.approx(expected, rel=1e-8 / (1 - radius[i]))


def test_a_unit_eigenvalue_the_lu_pivots_do_not_show_is_not_called_stable(backend):
    """A closed loop met in a direct-massless run (F = G = I, zero noise): eigenvalues 1 to
    round-off and 0.37, the Stein system's columns so differently scaled that its LU pivots
    look well-conditioned (ratio 2e-4) while it is singular to round-off. numpy's eigenvalues
    put the radius at 1 (not stable); the kernel must not call it stable with J = 0 (it
    flags it by the size of its Lyapunov solution, ~6e15, and the torch path decides)."""
    closed = np.array([[1.0000000264010793, 0.00025973639107966897],
                       [-6.390264006566282e-05, 0.37131960155294785]])
    assert np.abs(np.linalg.eigvals(closed)).max() >= 1
    eye = torch.eye(2, dtype=F64)
    K = eye - torch.tensor(closed, dtype=F64)  # F = G = I
    J = stationary_cost(eye, eye, eye, eye, K, torch.zeros(2, 2, dtype=F64))
    assert math.isinf(J)


@pytest.mark.parametrize("shared", [True, False])
def test_gain_cost_gives_scipys_costs_for_all_runs_and_for_a_subset(shared, backend):
    """GainCost (the simulator's per-step J(L_t)): one shared plant or one plant per run,
    every gain or the changed ones by index, stable and unstable loops, against scipy's
    Lyapunov solve."""
    from bcr_torch.control.metrics import GainCost

    g = np.random.default_rng(21 + shared)
    if shared:  # one plant x' = 1.2 x + u + xi, gains c I: radii 1.2, 0.7, 0.2, 0.3, 1.8
        _, _, Q, R, _, noise = random_problem(g, 2, 2, 0.5)
        F, G = 1.2 * np.eye(2) + [[0.0, 0.01], [0.0, 0.0]], np.eye(2)
        problems = [(F, G, Q, R, c * np.eye(2), noise) for c in (0.0, 0.5, 1.0, 1.5, 3.0)]
        args = [torch.tensor(v, dtype=F64) for v in (F, G, Q, R, noise)]
    else:
        problems = [random_problem(g, 4, 2, r) for r in (0.3, 0.9, 1.2, 0.99, 0.6)]
        args = [torch.tensor(np.stack([p[j] for p in problems]), dtype=F64)
                for j in (0, 1, 2, 3, 5)]
    cost = GainCost(*args, num_plants=5)
    assert cost.kernel == (backend[0] == "cpp")
    K = torch.tensor(np.stack([p[4] for p in problems]), dtype=F64)
    expected = [scipy_cost(*p) for p in problems]
    assert 0 < sum(map(math.isinf, expected)) < 5  # both kinds of loop
    for index in (None, torch.tensor([0, 2, 4])):
        picked = range(5) if index is None else index.tolist()
        J = cost(K if index is None else K[index], index)
        for j, i in zip(J.tolist(), picked, strict=True):
            if math.isinf(expected[i]):
                assert math.isinf(j)
            else:
                assert j == pytest.approx(expected[i], rel=1e-9)


def test_gain_cost_differentiates_like_stationary_cost(backend):
    """A plant operand or the gain that needs a gradient takes the differentiable path: the
    same gradient as stationary_cost's (which the implicit adjoint gives; checked against
    finite differences of scipy's cost)."""
    from bcr_torch.control.metrics import GainCost

    g = np.random.default_rng(4)
    F, G, Q, R, K, noise = random_problem(g, 3, 2, 0.7)
    t = [torch.tensor(v, dtype=F64) for v in (F, G, Q, R, noise)]
    t[1].requires_grad_(True)
    J = GainCost(*t, num_plants=1)(torch.tensor(K, dtype=F64)[None])
    J.sum().backward()
    step = 1e-6
    numeric = np.zeros_like(G)
    for i, j in np.ndindex(G.shape):
        dG = np.zeros_like(G)
        dG[i, j] = step
        numeric[i, j] = (scipy_cost(F, G + dG, Q, R, K, noise)
                         - scipy_cost(F, G - dG, Q, R, K, noise)) / (2 * step)
    np.testing.assert_allclose(t[1].grad.numpy(), numeric, rtol=1e-5, atol=1e-8)
