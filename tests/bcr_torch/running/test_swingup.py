"""Swing-up episodes: common random numbers (a controller's states against a hand-written loop
over the same noise stream), the success rule on the states, and the summary's interval."""

from __future__ import annotations

import math

import numpy as np
import torch

from bcr_torch.controllers.base import Controller
from bcr_torch.running.simulate import PLANT_STREAM
from bcr_torch.running.swingup import simulate_swingup, summarise_swingup, wilson_interval
from bcr_torch.systems.swingup import pendulum_swingup


class ConstantTorque(Controller):
    key = "constant"

    def __init__(self, torque):
        self.torque = torque

    def act(self, x):
        return torch.full((x.shape[0], 1), self.torque, dtype=x.dtype), self.gain


def _by_hand(task, torque, seed):
    """The episode written out: numpy pendulum, noise from the plant stream in step order."""
    gen = torch.Generator().manual_seed(seed + PLANT_STREAM)
    theta = task.plant.theta.numpy()
    mass, length, damping = theta.T
    chol = np.linalg.cholesky(task.plant.noise_cov.numpy())
    x = np.tile(task.start.numpy(), (task.num_runs, 1))
    u = np.clip(torque, -task.plant.u_max, task.plant.u_max)
    dt, states = 0.05, []
    for _ in range(task.steps):
        z = torch.randn(task.num_runs, 2, generator=gen, dtype=torch.float64).numpy()
        inertia = mass * length**2
        rate = x[:, 1] + dt * (9.81 / length * np.sin(x[:, 0]) - damping / inertia * x[:, 1]
                               + u / inertia)
        x = np.stack([x[:, 0] + dt * rate, rate], axis=1) + z @ chol.T
        states.append(x)
    return np.stack(states)


def test_every_controller_meets_the_same_noise():
    task = pendulum_swingup(5, seed=4)
    for torque in (0.0, 10.0):  # 10 is clipped to u_max
        result = simulate_swingup(task, ConstantTorque(torque), seed=7)
        np.testing.assert_allclose(result.states.numpy(), _by_hand(task, torque, 7),
                                   rtol=0, atol=1e-12)
        assert bool((result.inputs.abs() <= task.plant.u_max).all())


def test_a_hanging_pendulum_never_succeeds_and_its_cost_is_the_stage_costs_summed():
    task = pendulum_swingup(4, seed=0)
    result = simulate_swingup(task, ConstantTorque(0.0), seed=0)
    assert not bool(result.success.any()) and not bool(result.diverged.any())
    x = torch.cat([task.start.expand(1, 4, 2), result.states[:-1]])
    torch.testing.assert_close(result.cost, task.cost(x, result.inputs))
    summary = summarise_swingup({"constant": result}, dt=0.05)["constant"]
    assert summary["success_rate"] == 0.0 and math.isnan(summary["time_to_success_median"])
    assert summary["cost_mean"] == float(result.cost.sum(0).mean())


def test_the_wilson_interval_is_the_closed_form():
    for wins, n in ((0, 10), (7, 10), (95, 100), (100, 100)):
        z = 1.959963984540054
        p = wins / n
        centre = (p + z * z / (2 * n)) / (1 + z * z / n)
        half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
        low, high = wilson_interval(wins, n)
        assert math.isclose(low, max(0.0, centre - half), abs_tol=1e-12)
        assert math.isclose(high, min(1.0, centre + half), abs_tol=1e-12)
