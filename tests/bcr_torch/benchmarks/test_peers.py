"""The peer bench's numpy reference does the library's work: its Kalman posterior over w
equals the library's on the same data, and its controllers' costs match the library's
(the timing compares equal algorithms)."""

from __future__ import annotations

import numpy as np
import torch

from bcr_torch.benchmarks.peers import _Reference, library_seconds, reference_seconds


def test_the_reference_posterior_is_the_kalman_filters():
    from bcr_torch.inference import KalmanFilter

    from bcr_torch.systems.observation_models import indirect_observation_model

    rng = np.random.default_rng(0)
    n, m = 3, 2
    F, G = rng.normal(size=(n, n)), rng.normal(size=(n, m))
    W = np.diag([1.0, 0.5, 2.0])
    ref = _Reference(F, G, W, np.eye(n), np.eye(m), "ts", rng, 10.0)
    model = indirect_observation_model(n, m, torch.from_numpy(W))
    d = n * (n + m)
    kf = KalmanFilter(model, torch.zeros(d, dtype=torch.float64),
                      torch.eye(d, dtype=torch.float64), batch_shape=(1,))
    for _ in range(30):
        x, u = rng.normal(size=n), rng.normal(size=m)
        x_next = F @ x + G @ u + rng.normal(size=n)
        ref.update(x, u, x_next)
        kf.update(torch.from_numpy(x_next)[None], torch.from_numpy(np.r_[x, u])[None])
    np.testing.assert_allclose(ref.mean, kf.mean[0].numpy(), rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(ref.cov, kf.covariance[0].numpy(), rtol=1e-8, atol=1e-12)


def test_both_sides_pay_the_same_stage_cost():
    """Seeded, 12 runs x 200 steps of ts on the Laplacian: the mean stage costs of the two
    implementations (different random numbers) within 15% of each other (measured 2-5%
    apart at 40 runs x 500 steps)."""
    lib = library_seconds("ts", 12, 200)[1]
    ref = reference_seconds("ts", 12, 200)[1]
    assert abs(lib / ref - 1) < 0.15, (lib, ref)
