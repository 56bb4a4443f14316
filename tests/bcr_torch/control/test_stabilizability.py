"""The PBH test against an independent reference: scipy's DARE with Q = I (observable) has a
stabilising solution exactly when (F, G) is stabilisable."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from bcr_torch.control.stabilizability import unstabilisable_modes
from bcr_torch.errors import ConfigError
from bcr_torch.running.config import load_config


def _scipy_stabilisable(F, G) -> bool:
    n, m = F.shape[0], G.shape[1]
    try:
        X = scipy.linalg.solve_discrete_are(F, G, np.eye(n), np.eye(m))
    except (np.linalg.LinAlgError, ValueError):
        return False
    K = np.linalg.solve(np.eye(m) + G.T @ X @ G, G.T @ X @ F)
    return bool(np.abs(np.linalg.eigvals(F - G @ K)).max() < 1 - 1e-9)


def test_agrees_with_scipys_dare_on_random_pairs_with_hidden_modes():
    rng = np.random.default_rng(0)
    verdicts = []
    for trial in range(200):
        n, m = rng.integers(2, 5), rng.integers(1, 3)
        # A block the input cannot reach, stable or not, rotated out of sight.
        hidden = rng.uniform(0.3, 1.6)
        F = np.zeros((n, n))
        F[:-1, :-1] = rng.normal(size=(n - 1, n - 1))
        F[-1, -1] = hidden
        F[:-1, -1] = rng.normal(size=n - 1) * (trial % 2)
        G = np.zeros((n, m))
        G[:-1] = rng.normal(size=(n - 1, m))
        T = np.linalg.qr(rng.normal(size=(n, n)))[0]
        F, G = T @ F @ T.T, T @ G
        ours = not unstabilisable_modes(F, G)
        verdicts.append(ours)
        assert ours == _scipy_stabilisable(F, G), (trial, hidden)
    assert 20 < sum(verdicts) < 180  # both kinds of pair were there


def test_a_fixed_plant_no_input_reaches_is_refused_when_the_config_loads():
    with pytest.raises(ConfigError, match=r"plant \(linear\): the mode\(s\) lambda = 1.2 of F "
                                          "cannot be stabilised"):
        load_config("laplacian", ["plant.type='linear'", "plant.F=[[1.2, 0.0], [0.0, 0.5]]",
                                  "plant.G=[[0.0], [1.0]]",
                                  "plant.noise_cov=[[1.0, 0.0], [0.0, 1.0]]"])


def test_a_stable_hidden_mode_is_fine():
    from bcr_torch.running.config import PlantConfig
    from bcr_torch.systems.plant_types import get_plant_type

    get_plant_type("not-controllable").check(PlantConfig(type="not-controllable"))
    assert unstabilisable_modes([[0.5, 0.0], [0.0, 1.2]], [[0.0], [1.0]]) == []


def test_a_marginal_mode_no_input_reaches_counts():
    """On the unit circle is not stable: a rotation without input stays, never decays."""
    assert len(unstabilisable_modes([[0.0, 1.0], [-1.0, 0.0]], [[0.0], [0.0]])) == 2
