"""Drift models: fixed random walk, Robbins-Monro adaptation, validation, use in filters."""

from __future__ import annotations

import bcr_torch.inference as inf
import pytest
import torch

from tests.inference.helpers import random_linear_problem


def test_random_walk_drift_adds_its_covariance_to_the_kalman_prediction():
    model, z, y = random_linear_problem(3, 1, 1, (2,))
    omega = 0.3 * torch.eye(3, dtype=torch.float64)
    drifting = inf.KalmanFilter(
        model, torch.zeros(3), torch.eye(3), drift=inf.RandomWalkDrift(omega), batch_shape=(2,)
    )
    widened = inf.KalmanFilter(model, torch.zeros(3), 1.3 * torch.eye(3), batch_shape=(2,))
    drifting.update(y[0], z[0])
    widened.update(y[0], z[0])
    assert torch.allclose(drifting.mean, widened.mean)
    assert torch.allclose(drifting.covariance, widened.covariance)


def test_robbins_monro_update_rule():
    drift = inf.RobbinsMonroDrift(0.5 * torch.eye(2, dtype=torch.float64), alpha=0.25)
    state = drift.initial_state(torch.Size([3]), 2, torch.float64, torch.device("cpu"))
    assert state["drift_cov"].shape == (3, 2, 2)
    shift = torch.tensor([[1.0, 2.0], [0.0, 0.0], [-1.0, 1.0]], dtype=torch.float64)
    new = drift.adapt(state, shift)["drift_cov"]
    expected = 0.75 * 0.5 * torch.eye(2) + 0.25 * shift[:, :, None] * shift[:, None, :]
    assert torch.allclose(new, expected.to(torch.float64))
    assert torch.allclose(drift.covariance({"drift_cov": new}), new)


def test_robbins_monro_state_lives_in_the_filter_and_is_masked():
    model, z, y = random_linear_problem(3, 1, 2, (2,))
    f = inf.KalmanFilter(
        model,
        torch.zeros(3),
        torch.eye(3),
        drift=inf.RobbinsMonroDrift(1e-3 * torch.eye(3), alpha=0.05),
        batch_shape=(2,),
    )
    before = f.state_dict()["state"]["drift_cov"].clone()
    f.update(y[0], z[0], mask=torch.tensor([True, False]))
    after = f.state_dict()["state"]["drift_cov"]
    assert not torch.equal(after[0], before[0])
    assert torch.equal(after[1], before[1])
    assert bool((torch.linalg.eigvalsh(after) > 0).all())


@pytest.mark.parametrize(
    "make,match",
    [
        (lambda: inf.RandomWalkDrift(torch.ones(2, 3)), "cov"),
        (lambda: inf.RandomWalkDrift(torch.tensor([[1.0, 2.0], [0.0, 1.0]])), "symmetric"),
        (lambda: inf.RandomWalkDrift(-torch.eye(2)), "positive semi-definite"),
        (lambda: inf.RandomWalkDrift(torch.full((2, 2), float("nan"))), "finite"),
        (lambda: inf.RobbinsMonroDrift(torch.eye(2), alpha=0.0), "alpha"),
        (lambda: inf.RobbinsMonroDrift(torch.eye(2), alpha=1.5), "alpha"),
    ],
)
def test_bad_drift_raises(make, match):
    with pytest.raises(inf.InferenceInputError, match=match):
        make()


def test_drift_dimension_mismatch_raises_at_filter_build():
    model, _, _ = random_linear_problem(3, 1, 1)
    with pytest.raises(inf.InferenceInputError, match="drift"):
        inf.KalmanFilter(
            model, torch.zeros(3), torch.eye(3), drift=inf.RandomWalkDrift(torch.eye(2))
        )
