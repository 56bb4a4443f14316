"""Swing-up tasks: the angle wrap, the periodic cost, the success rule (against a brute-force
scan) and input checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bcr_torch.errors import InputError
from bcr_torch.systems.swingup import SwingUpTask, pendulum_swingup, success_steps, wrap_angle


def test_wrap_angle_is_the_angle_of_the_unit_complex_number():
    angles = torch.linspace(-20, 20, 4001, dtype=torch.float64)
    wrapped = wrap_angle(angles).numpy()
    reference = np.angle(np.exp(1j * angles.numpy()))
    reference[np.isclose(reference, np.pi)] = -np.pi  # [-pi, pi): pi itself maps to -pi
    np.testing.assert_allclose(wrapped, reference, atol=1e-12)
    assert wrapped.min() >= -math.pi and wrapped.max() < math.pi


def test_the_cost_is_periodic_in_the_angle_and_zero_upright_at_rest():
    task = pendulum_swingup(3, seed=0)
    x = torch.tensor([[0.3, -0.5], [0.3 + 2 * math.pi, -0.5], [-0.3 - 4 * math.pi, -0.5]],
                     dtype=torch.float64)
    u = torch.full((3, 1), 0.7, dtype=torch.float64)
    cost = task.cost(x, u)
    w_angle, w_rate = task.state_weights
    expected = 0.3**2 * w_angle + 0.25 * w_rate + 0.49 * task.input_weight
    torch.testing.assert_close(cost, torch.full((3,), expected, dtype=torch.float64))
    assert float(task.cost(torch.zeros(1, 2, dtype=torch.float64),
                           torch.zeros(1, 1, dtype=torch.float64))) == 0.0
    assert task.upright(x).tolist() == [False, False, False]  # rate 0.5 ok, angle 0.3 > 0.2
    assert task.upright(torch.tensor([[2 * math.pi + 0.1, 0.9]], dtype=torch.float64)).item()


def _brute_force(upright: np.ndarray, time_limit: int, hold: int) -> np.ndarray:
    steps, runs = upright.shape
    out = np.full(runs, -1)
    for b in range(runs):
        for s in range(min(time_limit, steps - hold) + 1):
            if upright[s:s + hold, b].all():
                out[b] = s
                break
    return out


@pytest.mark.parametrize("time_limit,hold", [(10, 1), (10, 3), (5, 8), (20, 5)])
def test_success_steps_is_the_first_held_window(time_limit, hold):
    gen = np.random.default_rng(time_limit * 10 + hold)
    upright = gen.random((time_limit + hold, 400)) < gen.random(400)  # a rate per run
    got = success_steps(torch.from_numpy(upright), time_limit, hold).numpy()
    np.testing.assert_array_equal(got, _brute_force(upright, time_limit, hold))
    assert (got >= 0).any() and (got < 0).any()  # both outcomes occur


@pytest.mark.parametrize("change, match", [
    ({"time_limit": 0}, "time_limit must be an integer >= 1"),
    ({"hold": 1.5}, "hold must be an integer >= 1"),
    ({"angle_tol": math.nan}, "angle_tol must be a finite number >= 0"),
    ({"input_weight": -1.0}, "input_weight must be a finite number >= 0"),
    ({"state_weights": (1.0,)}, "state_weights must be 2 numbers"),
    ({"rate_index": 0}, "must be distinct state indices"),
    ({"dt": 0.0}, "dt must be a finite number > 0"),
    ({"start": [0.0, 1.0, 2.0]}, "start must be 2 finite numbers"),
])
def test_bad_task_settings_name_the_argument(change, match):
    task = pendulum_swingup(2, seed=0)
    values = {"plant": task.plant, "dt": task.dt, "time_limit": task.time_limit,
              "hold": task.hold, "start": task.start, **change}
    with pytest.raises(InputError, match=match):
        SwingUpTask(**values)
