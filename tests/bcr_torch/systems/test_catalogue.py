"""The named systems: matrices as their sources define them, J* against scipy, the
not-controllable pair as claimed, and per-parameter prior std (the known-F regime's prior)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch

from bcr_torch.errors import ConfigError
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import build_task
from bcr_torch.systems.catalogue import MATRIX_SYSTEMS, SYSTEMS


def _over(system: str) -> list[str]:
    """Overrides that put system ``system`` into the laplacian experiment's config."""
    s = SYSTEMS[system]
    over = [f'plant.type="{s.plant["type"]}"', "plant.F=[]", "plant.G=[]", "plant.noise_cov=[]"]
    for key in ("Q", "R"):
        over.append(f"cost.{key}={s.cost[key]!r}".replace("'", '"'))
    return over


def test_matrices_follow_the_formulas_of_their_source():
    # Dean et al.'s examples.py, written out independently: I + 0.01 (Adj - D) + node terms.
    adj = np.diag([1.0, 1.0], 1) + np.diag([1.0, 1.0], -1)
    laplacian = np.eye(3) + 0.01 * (adj - np.diag(adj.sum(1))) + np.diag([0.02, 0.03, 0.02])
    np.testing.assert_allclose(MATRIX_SYSTEMS["laplacian"].F, laplacian, atol=1e-15)
    np.testing.assert_allclose(MATRIX_SYSTEMS["large-transient"].F,
                               np.diag([1.01] * 3) + np.diag([1.5, 1.5], -1))
    np.testing.assert_allclose(MATRIX_SYSTEMS["chained-integrator"].F, [[1, 0.1], [0, 1]])
    np.testing.assert_allclose(MATRIX_SYSTEMS["chained-integrator"].G, [[0], [0.1]])
    h, g = 0.05, 9.81
    pendulum = np.array([[1, 0, h, 0], [0, 1, 0, h], [0, g * h, 1, -h],
                         [0, 2 * g * h, 0, 1 - 2 * h]])
    np.testing.assert_allclose(MATRIX_SYSTEMS["inverted-pendulum"].F, pendulum)


def test_not_controllable_is_stabilizable_but_not_controllable():
    F = np.array(MATRIX_SYSTEMS["not-controllable"].F)
    G = np.array(MATRIX_SYSTEMS["not-controllable"].G)
    n = F.shape[0]
    ctrb = np.hstack([np.linalg.matrix_power(F, k) @ G for k in range(n)])
    assert np.linalg.matrix_rank(ctrb) < n
    # PBH: every eigenvalue that [F - lambda I, G] loses rank at is inside the unit circle.
    for lam in np.linalg.eigvals(F):
        if np.linalg.matrix_rank(np.hstack([F - lam * np.eye(n), G])) < n:
            assert abs(lam) < 1


@pytest.mark.parametrize("system", [s for s in SYSTEMS if SYSTEMS[s].matrices is not None
                                    and not SYSTEMS[s].matrices.output_feedback])
def test_optimal_cost_and_reference_match_scipy(system, tmp_path):
    """J* = tr(X Omega) with X from scipy's DARE; the run folder's reference block agrees."""
    import json

    from bcr_torch.running.experiment import run_experiment

    cfg = load_config("laplacian", [*_over(system), "runs=2", "steps=5", "window=2",
                                    'controllers=["oracle", "ce"]'])
    task = build_task(cfg)
    m = SYSTEMS[system].matrices
    F, G = np.array(m.F), np.array(m.G)
    Q = np.atleast_2d(SYSTEMS[system].cost["Q"]) * (np.eye(len(F)) if np.ndim(
        SYSTEMS[system].cost["Q"]) == 0 else 1)
    R = np.atleast_2d(SYSTEMS[system].cost["R"]) * (np.eye(G.shape[1]) if np.ndim(
        SYSTEMS[system].cost["R"]) == 0 else 1)
    X = scipy.linalg.solve_discrete_are(F, G, Q, R)
    K = np.linalg.solve(R + G.T @ X @ G, G.T @ X @ F)
    np.testing.assert_allclose(task.optimal_cost.numpy(), np.trace(X), rtol=1e-9)
    run_experiment(cfg, tmp_path, quiet=True)
    ref = json.loads((tmp_path / "results.json").read_text())["reference"]
    np.testing.assert_allclose(ref["J_star"], np.trace(X), rtol=1e-9)
    np.testing.assert_allclose(ref["K_star"], K, rtol=1e-7, atol=1e-10)
    radius = max(abs(np.linalg.eigvals(F - G @ K)))
    np.testing.assert_allclose(ref["spectral_radius"], radius, rtol=1e-9)
    assert radius < 1


def test_a_named_system_refuses_its_own_matrices():
    with pytest.raises(ConfigError, match="has its own F and G"):
        load_config("laplacian", ['plant.type="uav"'])  # the laplacian TOML sets plant.F


def test_a_named_system_takes_a_noise_matrix_and_checks_it():
    over = [*_over("laplacian"), "plant.noise_cov=[[1.0, 0, 0], [0, 0, 0], [0, 0, 0]]"]
    task = build_task(load_config("laplacian", over))
    assert torch.equal(task.plant.noise_cov, torch.diag(torch.tensor([1.0, 0, 0],
                                                                     dtype=torch.float64)))
    with pytest.raises(ConfigError, match="plant.noise_cov must be a 3x3"):
        load_config("laplacian", [*_over("laplacian"), "plant.noise_cov=[[1.0]]"])


def test_a_per_parameter_prior_std_sets_the_prior_covariance():
    from bcr_torch.controllers import build_controller

    std = [[1e-6] * 3 + [1.0] * 3 for _ in range(3)]
    cfg = load_config("laplacian", ["runs=2", "steps=3", f"posterior.prior_std={std}"])
    controller = build_controller("ce", cfg)
    controller.start(build_task(cfg), torch.Generator().manual_seed(0))
    expected = np.diag(np.square(np.array(std).reshape(-1)))
    np.testing.assert_allclose(controller.filter.covariance[0].numpy(), expected, rtol=1e-12)
    with pytest.raises(ConfigError, match="posterior.prior_std must be a number > 0"):
        load_config("laplacian", ["posterior.prior_std=[[1.0, 0.0]]"])


@pytest.mark.parametrize("name, n, m, seed", [("random-6x2", 6, 2, 6), ("random-8x3", 8, 3, 8),
                                              ("random-10x4", 10, 4, 10)])
def test_the_seeded_systems_are_their_recipe_and_controllable(name, n, m, seed):
    """The stress suite's larger systems, regenerated here with numpy from the recipe: spectral
    radius 1.01 before rounding (within rounding after), (F, G) controllable."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    F = 1.01 * A / np.abs(np.linalg.eigvals(A)).max()
    G = rng.standard_normal((n, m)) / np.sqrt(n)
    system = MATRIX_SYSTEMS[name]
    np.testing.assert_allclose(system.F, F, atol=5e-5 + 1e-12)
    np.testing.assert_allclose(system.G, G, atol=5e-5 + 1e-12)
    Fs, Gs = np.array(system.F), np.array(system.G)
    assert abs(np.abs(np.linalg.eigvals(Fs)).max() - 1.01) < 1e-3
    ctrb = np.hstack([np.linalg.matrix_power(Fs, k) @ Gs for k in range(n)])
    assert np.linalg.matrix_rank(ctrb) == n and m < n
    assert SYSTEMS[name].plant["type"] == name
