"""The swing-up posterior benchmark's pieces at tiny sizes: its data are the plant's own
transitions, NUTS leaves every global generator as it found it, and each backend is scored."""

from __future__ import annotations

import math
import random

import numpy as np
import torch

from bcr_torch.benchmarks import swingup_posterior as sp


def test_the_data_are_transitions_of_the_true_plants():
    cfg, plant, contexts, observations = sp.swingup_data(runs=3, steps=6)
    assert contexts.shape == (6, 3, 3) and observations.shape == (6, 3, 2)
    x, u = contexts[..., :2], contexts[..., 2:]
    predicted = plant.dynamics(x, u, plant.theta)
    residual = (observations - predicted) / cfg.plant.noise_std  # the process noise, in sd
    assert float(residual.abs().max()) < 6.0 and float(residual.std()) > 0.3
    assert torch.allclose(contexts[1:, :, :2], observations[:-1])  # one trajectory per run
    assert bool((contexts[0, :, 0] == math.pi).all())  # from hanging


def test_nuts_and_the_backends_at_tiny_sizes_leave_the_global_generators_alone():
    cfg, plant, contexts, observations = sp.swingup_data(runs=2, steps=4)
    states = torch.get_rng_state(), np.random.get_state()[1].copy(), random.getstate()  # noqa: NPY002
    draws = sp.nuts_reference(cfg, plant, contexts, observations, warmup=20, samples=20)
    assert torch.equal(torch.get_rng_state(), states[0])
    assert np.array_equal(np.random.get_state()[1], states[1])  # noqa: NPY002
    assert random.getstate() == states[2]
    assert draws.shape == (2, 20, 2, 3) and bool(torch.isfinite(draws).all())
    scores = sp.backend_accuracy(cfg, plant, contexts, observations, draws)
    assert set(scores) == set(sp.BACKENDS)
    for entry in scores.values():
        assert entry["ok"] and all(math.isfinite(entry[k]) for k in
                                   ("mean_error_sd", "mean_error_sd_average", "sd_ratio_error"))
        assert entry["mean_error_sd"] >= entry["mean_error_sd_average"]
