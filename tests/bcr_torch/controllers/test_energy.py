"""energy-oracle: the energy-pumping swing-up with a saturated LQR catch on the true
parameters. It swings noiseless pendulums and cart-poles up within the limit; the catch gain
is scipy's DARE gain of the linearisation; the regulated energy is the one the pendulum's
step conserves, and it rises at every full-torque step but those in which the swing turns;
the cart-pole's force gives the acceleration the law asks for; bad input fails in one line."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import torch

from bcr_torch.cli import main
from bcr_torch.controllers import energy
from bcr_torch.controllers.energy import EnergySwingUp
from bcr_torch.controllers.registry import build_controller
from bcr_torch.errors import InputError
from bcr_torch.running.config import load_config
from bcr_torch.running.swingup import simulate_swingup
from bcr_torch.systems.nonlinear import (
    GRAVITY,
    NonlinearPlant,
    cartpole_dynamics,
    pendulum_dynamics,
)
from bcr_torch.systems.swingup import swingup_task

DT = 0.05
# Nominal, a heavy long one (m g l 19.6), a light short one, and the benchmark's heaviest
# kind (m g l 34.5, more than 11 times the torque limit: it takes longer than 12 s).
PENDULUMS = [[1.0, 1.0, 0.1], [1.5, 1.34, 0.07], [0.6, 0.8, 0.15], [2.2, 1.57, 0.1]]


def _pendulum_task(theta, steps=260, noise_std=1e-12):
    theta = torch.tensor(theta, dtype=torch.float64)
    plant = NonlinearPlant(pendulum_dynamics(DT), theta,
                           noise_std**2 * torch.eye(2, dtype=torch.float64), 3.0,
                           ("mass", "length", "damping"), control_dim=1)
    return swingup_task(plant, "pendulum", DT, steps, hold_s=1.0)


class Recording(EnergySwingUp):
    """Records the regulated and the physical energy and the catch flag before each act."""

    def _start(self):
        super()._start()
        self.log = []

    def act(self, x):
        self.log.append((self.energy(x), self.physical_energy(x), x.clone()))
        return super().act(x)


def test_it_swings_noiseless_pendulums_up_within_the_limit_and_holds_them():
    task = _pendulum_task(PENDULUMS[:3])
    result = simulate_swingup(task, EnergySwingUp("pendulum"), seed=0)
    times = (result.success_step + 1) * DT
    assert bool(result.success.all()), times
    assert float(times.max()) <= 12.0
    # Upright at the end of the episode too: the catch holds it.
    assert bool(task.upright(result.states[-1]).all())


def test_the_catch_gain_is_scipys_dare_gain_of_the_linearisation():
    task = _pendulum_task(PENDULUMS)
    controller = EnergySwingUp("pendulum")
    controller.start(task, torch.Generator().manual_seed(0))
    A, B = task.plant.linearization()
    Q, R = controller.catch_weights()
    assert torch.allclose(torch.diag(Q), torch.tensor([1 / 0.2**2, 1.0], dtype=torch.float64))
    assert float(R) == pytest.approx(1 / 9)
    for run in range(len(PENDULUMS)):
        a, b = A[run].numpy(), B[run].numpy()
        X = scipy.linalg.solve_discrete_are(a, b, Q.numpy(), R.numpy())
        K = np.linalg.solve(R.numpy() + b.T @ X @ b, b.T @ X @ a)
        np.testing.assert_allclose(controller.catch_gain[run].numpy(), K, rtol=1e-8)
        np.testing.assert_allclose(controller.cost_to_go[run].numpy(), X, rtol=1e-8)
    assert bool(controller.catch_ok.all())


def test_the_regulated_energy_is_the_one_the_pendulums_step_conserves():
    """Undamped, unforced, from 0.05 rad off upright: a near-homoclinic swing, along which the
    physical energy moves by 0.2 m g l and the modified energy by under 4e-4 m g l."""
    theta = [[1.5, 1.34, 0.0]]
    task = _pendulum_task(theta, steps=400)
    controller = EnergySwingUp("pendulum")
    controller.start(task, torch.Generator().manual_seed(0))
    weight = 1.5 * GRAVITY * 1.34
    x = torch.tensor([[0.05, 0.0]], dtype=torch.float64)
    modified, physical = [], []
    for _ in range(400):
        modified.append(float(controller.energy(x)) / weight)
        physical.append(float(controller.physical_energy(x)) / weight)
        x = task.plant.dynamics(x, torch.zeros(1, 1, dtype=torch.float64), task.plant.theta)
    assert max(physical) - min(physical) > 0.2
    assert max(modified) - min(modified) < 4e-4
    upright = torch.zeros(1, 2, dtype=torch.float64)
    assert float(controller.energy(upright)) == 0.0 == float(controller.physical_energy(upright))
    hanging = torch.tensor([[math.pi, 0.0]], dtype=torch.float64)
    assert float(controller.energy(hanging)) / weight == pytest.approx(-2.0)


def test_the_energy_rises_at_every_full_torque_step_but_where_the_swing_turns():
    """While the energy is below the proportional zone (more than m g l / k_E short), the
    law applies the full torque in the direction of the rate: the modified energy rises at
    every step in which the rate keeps its sign; in a step where it turns (the torque's sign
    is the old rate's) it may fall, by under 2e-3 m g l."""
    task = _pendulum_task(PENDULUMS)
    controller = Recording("pendulum")
    simulate_swingup(task, controller, seed=0)
    theta = task.plant.theta
    weight = theta[:, 0] * GRAVITY * theta[:, 1]
    modified = torch.stack([entry[0] for entry in controller.log]) / weight  # (T, B)
    states = torch.stack([entry[2] for entry in controller.log])  # (T, B, n), before each act
    for run in range(len(PENDULUMS)):
        pumping = modified[:, run] < -1.0 / energy.PUMP_GAIN
        last = min(int(torch.nonzero(pumping).max()), len(pumping) - 2)  # full torque to here
        assert bool(pumping[: last + 1].all())  # never back: the energy did not fall out of it
        rise = modified[1: last + 2, run] - modified[: last + 1, run]
        rate = states[: last + 2, run, 1]
        keeps = rate[:-1] * rate[1:] > 0
        assert bool((rise[keeps] > 0).all()), float(rise[keeps].min())
        assert bool((rise[~keeps] > -2e-3).all())
        # The first three come within m g l / k_E of upright; the heaviest is still pumping.
        assert (last < len(pumping) - 2) == (run < 3)


def _cartpole_task(theta, steps=650, noise_std=1e-12):
    theta = torch.tensor(theta, dtype=torch.float64)
    plant = NonlinearPlant(cartpole_dynamics(0.02), theta,
                           noise_std**2 * torch.eye(4, dtype=torch.float64), 10.0,
                           ("cart_mass", "pole_mass", "half_length"), control_dim=1)
    return swingup_task(plant, "cartpole", 0.02, steps, hold_s=1.0, track_limit=2.4)


def test_it_swings_noiseless_cartpoles_up_on_the_track():
    task = _cartpole_task([[1.0, 0.1, 0.5], [2.0, 0.15, 0.7], [0.6, 0.07, 0.35]])
    result = simulate_swingup(task, EnergySwingUp("cartpole"), seed=0)
    assert bool(result.success.all()) and not bool(result.off_track.any())
    assert float(result.states[..., 0].abs().max()) < 2.4
    assert float(((result.success_step + 1) * 0.02).max()) <= 12.0


def test_the_cartpole_force_gives_the_acceleration_asked_for():
    task = _cartpole_task([[1.0, 0.1, 0.5], [2.0, 0.15, 0.7]])
    controller = EnergySwingUp("cartpole")
    controller.start(task, torch.Generator().manual_seed(0))
    x = torch.tensor([[0.3, -0.5, 2.0, 1.5], [-1.0, 0.2, -0.4, -3.0]], dtype=torch.float64)
    accel = torch.tensor([1.5, -2.0], dtype=torch.float64)
    force = controller._force(x, accel)
    after = task.plant.dynamics(x, force[:, None], task.plant.theta)
    torch.testing.assert_close((after[:, 1] - x[:, 1]) / 0.02, accel)


def test_it_is_built_from_a_swingup_config_and_acts_on_the_true_parameters():
    cfg = load_config("pendulum-swingup", ["runs=3"])
    controller = build_controller("energy-oracle", cfg)
    assert isinstance(controller, EnergySwingUp) and controller.plant_type == "pendulum"
    assert "energy-oracle" in cfg.controllers


def test_bad_input_is_refused_in_one_line():
    with pytest.raises(InputError, match="no swing-up law for plant type 'acrobot'"):
        EnergySwingUp("acrobot")
    with pytest.raises(InputError, match="pump_gain must be a finite number > 0"):
        EnergySwingUp("pendulum", pump_gain=0.0)
    with pytest.raises(InputError, match="leave_factor must be >= 1"):
        EnergySwingUp("pendulum", leave_factor=0.5)
    with pytest.raises(InputError, match="the task is not a cartpole swing-up"):
        EnergySwingUp("cartpole").start(_pendulum_task(PENDULUMS[:1]), torch.Generator())


@pytest.mark.parametrize("argv, match", [
    # A swing-up plant it has no energy law for (a plant type it is not told about).
    (["run", "cartpole-swingup", "--controllers", "energy-oracle"],
     "energy-oracle: no swing-up law for plant type 'cartpole'"),
    # A task that is no swing-up at all: the balancing cart-pole has no such controller.
    (["run", "cartpole", "--controllers", "energy-oracle"], "got 'energy-oracle'"),
])
def test_a_reference_asked_of_a_task_it_does_not_support_exits_2_in_one_line(
        argv, match, monkeypatch, capsys):
    monkeypatch.setattr(energy, "ENERGY_PLANTS", ("pendulum",))
    assert main([*argv, "--runs", "2", "--steps", "60", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err
