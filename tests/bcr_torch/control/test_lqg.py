"""The LQG reference (issue 37): J* from the library's two batched DAREs against scipy's, the
formula against the closed loop's exact stationary covariance (scipy's Lyapunov solver), the
oracle's simulated average cost against J*, and the output-feedback plant's checks."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch

from bcr_torch.control.lqg import solve_lqg
from bcr_torch.errors import InputError
from bcr_torch.systems.catalogue import SYSTEMS, output_feedback_systems
from bcr_torch.systems.plants import LinearGaussianPlant


def _numpy_system(name):
    system = SYSTEMS[name]
    mats = system.matrices
    F, G = np.array(mats.F), np.array(mats.G)
    C, V = np.array(mats.C), np.array(mats.obs_noise_cov)
    W = np.array(mats.noise())
    n, m = G.shape

    def cost(value, size):
        return value * np.eye(size) if isinstance(value, float) else np.array(value)

    return F, G, C, W, V, cost(system.cost["Q"], n), cost(system.cost["R"], m)


def _scipy_lqg(F, G, C, W, V, Q, R):
    X = scipy.linalg.solve_discrete_are(F, G, Q, R)
    K = np.linalg.solve(R + G.T @ X @ G, G.T @ X @ F)
    P = scipy.linalg.solve_discrete_are(F.T, C.T, W, V)
    L = P @ C.T @ np.linalg.inv(C @ P @ C.T + V)
    Sigma = P - L @ C @ P
    return X, K, P, L, np.trace(X @ W) + np.trace(K.T @ (R + G.T @ X @ G) @ K @ Sigma)


def _stationary_cost(F, G, C, W, V, Q, R, K, L):
    """E[x'Qx + u'Ru] of u = -K xhat_{t|t} with the filter L, exactly: the augmented state
    (x, xhat) is linear Gaussian; its stationary covariance from scipy's Lyapunov solver."""
    n = F.shape[0]
    A = np.block([[F, -G @ K], [L @ C @ F, F - G @ K - L @ C @ F]])
    N = np.block([[W, W @ C.T @ L.T], [L @ C @ W, L @ (C @ W @ C.T + V) @ L.T]])
    S = scipy.linalg.solve_discrete_lyapunov(A, N)
    return np.trace(Q @ S[:n, :n]) + np.trace(K.T @ R @ K @ S[n:, n:])


@pytest.mark.parametrize("name", output_feedback_systems())
def test_lqg_cost_matches_scipy_and_the_closed_loops_stationary_cost(name):
    F, G, C, W, V, Q, R = _numpy_system(name)
    X, K, P, L, J = _scipy_lqg(F, G, C, W, V, Q, R)
    mine = solve_lqg(*(torch.from_numpy(a) for a in (F, G, C, W, V, Q, R)))
    assert bool(mine.ok)
    assert abs(float(mine.cost) - J) <= 1e-10 * abs(J)  # the target: within 1e-10 of scipy's
    # entries that are zero by structure come out at 1e-15 from scipy: atol at 1e-12 of X
    np.testing.assert_allclose(mine.control.X.numpy(), X, rtol=1e-9, atol=1e-12 * abs(X).max())
    np.testing.assert_allclose(mine.filter.X.numpy(), P, rtol=1e-9, atol=1e-12 * abs(P).max())
    np.testing.assert_allclose(mine.kalman_gain.numpy(), L, rtol=1e-9, atol=1e-12)
    exact = _stationary_cost(F, G, C, W, V, Q, R, K, L)
    assert abs(float(mine.cost) - exact) <= 1e-9 * abs(exact)


def test_the_oracles_average_cost_is_j_star():
    """Seeded (seed 0), 300 runs x 2500 steps of the oracle on laplacian-partial from x = 0:
    the mean stage cost over steps 500-2500 within 4 standard errors (over runs) of J*."""
    from bcr_torch.running.output_feedback import (
        OracleLQG,
        lqg_reference,
        simulate_output_feedback,
        system_task,
    )

    task = system_task("laplacian-partial", 300)
    trace = simulate_output_feedback(task, OracleLQG(), 2500, seed=0)
    per_run = trace.cost[500:].mean(0).numpy()
    J = float(lqg_reference(task).cost[0])
    assert abs(per_run.mean() - J) < 4 * per_run.std(ddof=1) / np.sqrt(len(per_run)), \
        (per_run.mean(), J)


def test_an_output_feedback_plant_refuses_bad_input_by_name():
    F, G, W = np.diag([1.2, 0.5]), np.eye(2), np.eye(2)
    with pytest.raises(InputError, match=r"C: expected shape \(p, 2\)"):
        LinearGaussianPlant(F, G, W, C=np.eye(3), obs_noise_cov=np.eye(3))
    with pytest.raises(InputError, match="obs_noise_cov must be positive definite"):
        LinearGaussianPlant(F, G, W, C=np.eye(2), obs_noise_cov=np.diag([1.0, 0.0]))
    with pytest.raises(InputError, match=r"obs_noise_cov: expected shape \(1, 1\)"):
        LinearGaussianPlant(F, G, W, C=np.array([[1.0, 1.0]]), obs_noise_cov=np.eye(2))
    with pytest.raises(InputError, match="lambda = 1.2 of F are not detectable"):
        LinearGaussianPlant(F, G, W, C=np.array([[0.0, 1.0]]), obs_noise_cov=np.eye(1))
    with pytest.raises(InputError, match="C and obs_noise_cov go together"):
        LinearGaussianPlant(F, G, W, C=np.eye(2))


def test_the_state_feedback_simulator_refuses_an_output_feedback_task():
    from bcr_torch.controllers import Oracle
    from bcr_torch.running.simulate import simulate
    from bcr_torch.systems.tasks import LQTask

    plant = LinearGaussianPlant(np.diag([1.01, 0.5]), np.eye(2), np.eye(2), C=np.eye(2)[:1],
                                obs_noise_cov=np.eye(1))
    task = LQTask(plant, np.eye(2), np.eye(2), num_runs=2)
    with pytest.raises(InputError, match="output feedback .*simulate_output_feedback"):
        simulate(task, Oracle(), 5, seed=0)


def test_toml_output_feedback_plants_are_checked_and_kept_out_of_state_feedback(tmp_path):
    """[plant] C and obs_noise_cov of a linear plant: checked at load by the plant's checks,
    and refused for a state-feedback kind (its controllers would see x)."""
    from bcr_torch.errors import ConfigError
    from bcr_torch.running.config import load_config

    base = ['plant.type="linear"', "plant.F=[[1.2, 0.0], [0.0, 0.5]]", "plant.G=[[1.0], [0.0]]",
            "plant.noise_cov=[[1.0, 0.0], [0.0, 1.0]]", "task.prime_steps=0"]
    with pytest.raises(ConfigError, match="lambda = 1.2 of F are not detectable"):
        load_config("laplacian", [*base, "plant.C=[[0.0, 1.0]]", "plant.obs_noise_cov=[[1.0]]"])
    with pytest.raises(ConfigError, match="obs_noise_cov must be positive definite"):
        load_config("laplacian", [*base, "plant.C=[[1.0, 1.0]]", "plant.obs_noise_cov=[[0.0]]"])
    with pytest.raises(ConfigError, match="go together"):
        load_config("laplacian", [*base, "plant.C=[[1.0, 1.0]]"])
    with pytest.raises(ConfigError, match="output-feedback plant .* does not run as kind"):
        load_config("laplacian", [*base, "plant.C=[[1.0, 1.0]]", "plant.obs_noise_cov=[[1.0]]"])
    with pytest.raises(ConfigError, match="output-feedback plant"):
        load_config("laplacian", ['plant.type="uav-positions"', "plant.F=[]", "plant.G=[]",
                                  "plant.noise_cov=[]"])
