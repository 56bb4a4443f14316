"""A plant whose G changes mid-run (``task.switch_step``): the oracle follows with the new
plant's gain (scipy's DARE as reference), J* is per step, the learners are not told, and a
resume across the switch is exact."""

from __future__ import annotations

import signal

import numpy as np
import pytest
import scipy.linalg
import torch

from bcr_torch import LinearGaussianPlant, LQTask, simulate
from bcr_torch.controllers import CertaintyEquivalent, Oracle, PosteriorSpec
from bcr_torch.errors import ConfigError, InputError
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import build_task

F64 = torch.float64


def _scalar_task(b_after: float, switch: int = 30) -> LQTask:
    plant = LinearGaussianPlant([[0.95]], [[1.0]], [[0.1]])
    after = LinearGaussianPlant([[0.95]], [[b_after]], [[0.1]])
    return LQTask(plant, [[1.0]], [[1.0]], num_runs=3, trial_length=0, start="zero",
                  switch_step=switch, switch_plant=after)


def _dare(a, b):
    X = scipy.linalg.solve_discrete_are(np.array([[a]]), np.array([[b]]), np.eye(1), np.eye(1))
    return float(X[0, 0]), float(b * X[0, 0] * a / (1 + b * b * X[0, 0]))


def test_the_oracle_takes_the_new_plants_gain_and_j_star_is_per_step():
    task = _scalar_task(b_after=-2.0)
    trace = simulate(task, Oracle(), steps=60, seed=0, progress=False)
    (X0, K0), (X1, K1) = _dare(0.95, 1.0), _dare(0.95, -2.0)
    np.testing.assert_allclose(trace.gain_first[:30].numpy(), K0, rtol=1e-12)
    np.testing.assert_allclose(trace.gain_first[30:].numpy(), K1, rtol=1e-12)
    assert float(trace.gain_error.abs().max()) == 0.0  # always the gain of the plant in force
    J = task.optimal_cost_per_step(60).numpy()
    np.testing.assert_allclose(J[:30], 0.1 * X0, rtol=1e-12)
    np.testing.assert_allclose(J[30:], 0.1 * X1, rtol=1e-12)
    np.testing.assert_allclose(trace.expected_cost.numpy(), J, rtol=1e-10)  # J(L*) = J*


def test_the_states_follow_the_new_plant():
    """Replayed by hand with the simulator's noise (u = 0 and the oracle's gain are not needed:
    a CE learner's own inputs, recorded through a wrapper, drive x+ = a x + b_t u + xi)."""
    task = _scalar_task(b_after=-1.0, switch=5)
    inputs = []

    class Recording(CertaintyEquivalent):
        def act(self, x):
            u, gain = super().act(x)
            inputs.append(u.clone())
            return u, gain

    prior = PosteriorSpec(drift="none")
    trace = simulate(task, Recording(prior), steps=10, seed=1, progress=False)
    gen = torch.Generator().manual_seed(1)  # the plant stream (PLANT_STREAM = 0)
    x = task.initial_states(gen)
    for t in range(10):
        noise = task.plant.sample_noise((3,), gen)
        torch.randn(3, generator=gen, dtype=F64)
        u = inputs[t]
        b = 1.0 if t < 5 else -1.0
        cost = (x * x + u * u).sum(-1)
        np.testing.assert_allclose(trace.cost[t].numpy(), cost.numpy(), rtol=1e-12)
        x = 0.95 * x + b * u + noise
        task.draw_starts(gen)


def test_a_resume_across_the_switch_gives_the_uninterrupted_numbers(tmp_path):
    task = _scalar_task(b_after=-1.0, switch=20)
    prior = PosteriorSpec(drift="robbins_monro")
    reference = simulate(task, CertaintyEquivalent(prior), steps=50, seed=2, progress=False)

    class StopAt(CertaintyEquivalent):
        steps_done = 0

        def act(self, x):
            StopAt.steps_done += 1
            if StopAt.steps_done == 35:  # past the switch: Ctrl-C, as a user would
                signal.raise_signal(signal.SIGINT)
            return super().act(x)

    from bcr_torch.running.simulate import Interrupted

    folder = str(tmp_path / "ck")
    with pytest.raises(Interrupted):
        simulate(task, StopAt(prior), steps=50, seed=2, checkpoint_path=folder,
                 checkpoint_every=10, progress=False)
    resumed = simulate(task, CertaintyEquivalent(prior), steps=50, seed=2,
                       checkpoint_path=folder, checkpoint_every=10, progress=False)
    for name in ("cost", "gain_first", "expected_cost"):
        torch.testing.assert_close(getattr(resumed, name), getattr(reference, name),
                                   rtol=0, atol=0, equal_nan=True)


def test_config_switch_flips_the_first_input_and_checks_its_values():
    cfg = load_config("laplacian", ["runs=2", "steps=40", "task.switch_step=20"])
    task = build_task(cfg)
    G = task.switch_plant.G
    assert torch.equal(G[..., :, 0], -task.plant.G[..., :, 0])
    assert torch.equal(G[..., :, 1:], task.plant.G[..., :, 1:])
    with pytest.raises(ConfigError, match=r"task.switch_step \(40\) must be below steps"):
        load_config("laplacian", ["runs=2", "steps=40", "task.switch_step=40"])
    with pytest.raises(ConfigError, match="a plant switch needs a linear plant"):
        load_config("pendulum", ["task.switch_step=5"])
    with pytest.raises(InputError, match="switch_step > 0 and switch_plant go together"):
        LQTask(task.plant, task.Q, task.R, num_runs=2, trial_length=0, switch_step=3)
