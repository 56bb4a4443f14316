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


def test_bench_swingup_prints_each_target_met_or_missed_with_its_measurement():
    from bcr_torch.benchmarks import swingup as bench

    def entry(rate, on_solved, ratio):
        return {"success_rate": rate, "success_ci": (rate - 0.05, min(1.0, rate + 0.02)),
                "success_on_solved": on_solved, "success_on_solved_ci": (0.9, 1.0),
                "solved_runs": 98, "solved_by": "energy-oracle", "cost_reference": "oracle",
                "cost_over_oracle": ratio, "cost_over_oracle_ci": (ratio - 0.1, ratio + 0.1),
                "cost_compared_runs": 90}

    summary = {"energy-oracle": entry(0.98, 1.0, 0.9), "oracle": entry(0.94, 0.96, 1.0),
               "ce": entry(0.94, 0.959, 1.01), "bcr": entry(0.93, 0.94, 1.0),
               "bayes-mpc": entry(0.96, 0.98, 1.25)}
    lines = bench.target_lines(summary)
    assert len(lines) == 4
    assert "energy-oracle success 0.98 [0.93, 1.00] of all runs (>= 0.97): met" in lines[0]
    assert lines[1].startswith("  ce ") and "success on solved 0.96 [0.90, 1.00] of 98" in \
        lines[1] and "cost over oracle 1.010 [0.91, 1.11] on 90 runs" in lines[1]
    assert lines[1].endswith(": met")
    assert lines[2].endswith("NOT met")  # bcr: 0.94 of the solved runs
    assert lines[3].endswith("NOT met")  # bayes-mpc: 1.25x the oracle's cost
    summary["energy-oracle"]["success_rate"] = 0.96
    assert bench.target_lines(summary)[0].endswith("NOT met")
