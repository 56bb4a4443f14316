"""Units invariance (issue 32's property): rescaling the state and the input, x -> S x and
u -> T u, with the plant, cost, noise and prior transformed to match, must give the same
closed loop in the new units: every state S x_t and every stage cost equal, to round-off.

The reference is the untransformed run itself, mapped through S: no controller internals.
S and T are diagonal, so the prior's per-entry std transforms entry by entry
(F'_ij = s_i F_ij / s_j, G'_ij = s_i G_ij / t_j) and a Cholesky factor of the plant noise
by S: the same random numbers drive both runs.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bcr_torch.controllers import build_controller
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import build_task
from bcr_torch.running.simulate import simulate

F = np.array([[1.01, 0.01, 0.0], [0.01, 1.01, 0.01], [0.0, 0.01, 1.01]])
G = np.array([[1.0, 0.0], [0.3, 1.0], [0.0, 0.5]])
W = np.diag([1.0, 0.5, 2.0])
Q, R = np.diag([1.0, 2.0, 0.5]), np.diag([1.0, 3.0])
X0 = np.array([3.0, -2.0, 1.0])
# A nominal model off the truth, so that CE acts from the first step (from a prior mean G = 0
# it would keep u = 0, and every units test would hold trivially).
F0, G0 = 0.9 * F, np.array([[1.2, 0.1], [0.0, 0.8], [0.2, 0.6]])
S, T = np.diag([2.0, 0.5, 3.0]), np.diag([0.25, 4.0])
STEPS, RUNS = 60, 6


def _config(s: np.ndarray, t: np.ndarray, key: str):
    """The experiment in units x' = s x, u' = t u (s = t = I: the original)."""
    si, ti = np.linalg.inv(s), np.linalg.inv(t)
    prior_std = np.hstack([np.ones((3, 3)) * np.diag(s)[:, None] / np.diag(s)[None, :],
                           np.ones((3, 2)) * np.diag(s)[:, None] / np.diag(t)[None, :]])
    values = {"plant.F": s @ F @ si, "plant.G": s @ G @ ti, "plant.noise_cov": s @ W @ s,
              "cost.Q": si @ Q @ si, "cost.R": ti @ R @ ti, "task.x0": s @ X0,
              "posterior.prior_std": prior_std,
              "posterior.prior_mean": np.hstack([s @ F0 @ si, s @ G0 @ ti])}
    over = ['plant.type="linear"', 'task.start="fixed"', "task.prime_steps=0",
            "task.divergence_bound=inf", "task.reset_bound=inf", f"runs={RUNS}",
            f"steps={STEPS}", f'controllers=["{key}"]',
            # The likelihood's noise floor is an absolute variance (1e-6 I in any units): off
            # here, where the noise covariance is positive definite.
            "bcr.noise_floor=0.0"]
    over += [f"{name}={np.asarray(v).tolist()}" for name, v in values.items()]
    return load_config("laplacian", over)


def _run(s, t, key):
    cfg = _config(s, t, key)
    task = build_task(cfg)
    trace = simulate(task, build_controller(key, cfg), cfg.steps, cfg.seed, progress=False,
                     expected_cost=False, stream=key)
    return trace.states.numpy(), trace.cost.numpy()


@pytest.mark.parametrize("key", ["oracle", "ce", "ts", "bcr", "ofu", "ofu-anneal", "ofu-auto"])
def test_the_closed_loop_is_the_same_in_any_units(key):
    states, cost = _run(np.eye(3), np.eye(2), key)
    states_t, cost_t = _run(S, T, key)
    assert np.isfinite(states).all() and np.abs(states).max() > 1.0  # it moved
    if key != "oracle":  # the learner acted on its own model: its loop is not the oracle's
        oracle, _ = _run(np.eye(3), np.eye(2), "oracle")
        assert np.abs(states - oracle).max() > 1e-2
    np.testing.assert_allclose(states_t, states @ S.T, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(cost_t, cost, rtol=1e-8, atol=1e-8)


def test_input_exploration_is_not_units_invariant():
    """ce-explore's input noise is isotropic in the input's own units (times the noise scale):
    under u -> T u with T not a multiple of I its closed loop changes. A measured defect of the
    baseline, kept as the literature defines it."""
    states, _ = _run(np.eye(3), np.eye(2), "ce-explore")
    states_t, _ = _run(S, T, "ce-explore")
    assert np.abs(states_t - states @ S.T).max() > 1e-3


def test_torch_global_state_untouched():
    before = torch.random.get_rng_state()
    _run(np.eye(3), np.eye(2), "bcr")
    assert torch.equal(before, torch.random.get_rng_state())
