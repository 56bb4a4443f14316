"""Small linear-Gaussian problems shared by the inference tests."""

from __future__ import annotations

import torch

from inference import LinearObservation


def random_linear_problem(
    d: int, k: int, steps: int, batch=(), noise=0.5, seed=0, dtype=torch.float64
):
    """A LinearObservation with H(z) = z.view(k, d) and a data set.

    Returns (model, contexts `(steps, *batch, k*d)`, observations `(steps, *batch, k)`).
    """
    gen = torch.Generator().manual_seed(seed)

    def matrix_fn(z):
        return z.reshape(*z.shape[:-1], k, d)

    model = LinearObservation(matrix_fn, noise**2 * torch.eye(k, dtype=dtype), d, k, k * d)
    truth = torch.randn(*batch, d, generator=gen, dtype=torch.float64).to(dtype)
    contexts = torch.randn(steps, *batch, k * d, generator=gen, dtype=torch.float64).to(dtype)
    observations = model.predict(truth.expand(steps, *batch, d), contexts)
    observations = observations + noise * torch.randn(
        observations.shape, generator=gen, dtype=torch.float64
    ).to(dtype)
    return model, contexts, observations
