"""MPC on sampled models: the folded multi-model plan is the single-model plan when the models
agree, plans are reproducible and leave torch's global generator alone, a checkpoint resumes
the same plan, and the oracle swings every pendulum of a small batch up."""

from __future__ import annotations

import pytest
import torch

from bcr_torch.controllers.mpc import MPPISettings, SampledModelMPC
from bcr_torch.errors import InputError
from bcr_torch.running.config import load_config
from bcr_torch.running.swingup import simulate_swingup
from bcr_torch.systems.swingup import pendulum_swingup

SMALL = MPPISettings(samples=32, horizon_s=0.5, draws=3)


def _posterior():
    return load_config("pendulum", []).posterior


def _started(mode, task, seed=0, settings=SMALL):
    controller = SampledModelMPC(mode, _posterior(), settings)
    controller.start(task, torch.Generator().manual_seed(seed))
    return controller


def test_a_plan_over_identical_models_is_the_single_model_plan(monkeypatch):
    """bayes-mpc folds S models into one state; with S copies of the true parameters its
    inputs are the oracle's (same perturbations, each copy's cost the single cost)."""
    task = pendulum_swingup(4, seed=1)
    oracle, folded = _started("oracle", task), _started("bayes-mpc", task)
    monkeypatch.setattr(folded, "_models", lambda: task.plant.theta.unsqueeze(1).expand(
        -1, SMALL.draws, -1))
    x = task.start.expand(4, 2).clone()
    for _ in range(5):
        u_single, _ = oracle.act(x)
        u_folded, _ = folded.act(x)
        torch.testing.assert_close(u_folded, u_single, rtol=0, atol=1e-12)
        x = task.plant.step(x, u_single, torch.zeros_like(x))


def test_plans_are_reproducible_and_leave_the_global_generator_alone():
    task = pendulum_swingup(3, seed=2)
    x = task.start.expand(3, 2).clone()
    before = torch.get_rng_state()
    first = [_started(mode, task, seed=5).act(x)[0] for mode in ("oracle", "bcr", "bayes-mpc")]
    assert torch.equal(torch.get_rng_state(), before)
    again = [_started(mode, task, seed=5).act(x)[0] for mode in ("oracle", "bcr", "bayes-mpc")]
    for a, b in zip(first, again, strict=True):
        assert torch.equal(a, b)
    assert bool((first[0].abs() <= task.plant.u_max).all())


def test_a_checkpoint_resumes_the_same_plan():
    task = pendulum_swingup(3, seed=3)
    straight, resumed = _started("bcr", task), _started("bcr", task)
    x = task.start.expand(3, 2).clone()
    gen = torch.Generator().manual_seed(9)
    noises = [0.01 * torch.randn(3, 2, generator=gen, dtype=torch.float64) for _ in range(8)]

    def step(controller, x, noise):
        u, _ = controller.act(x)
        x_next = task.plant.step(x, u, noise)
        controller.observe(x, u, x_next, task.cost(x, u), torch.ones(3, dtype=torch.bool))
        return u, x_next

    xs = x
    for noise in noises[:4]:
        _, xs = step(straight, xs, noise)
    state = straight.state_dict()
    resumed.load_state_dict(state)
    xr = xs.clone()
    for noise in noises[4:]:
        u_s, xs = step(straight, xs, noise)
        u_r, xr = step(resumed, xr, noise)
        assert torch.equal(u_s, u_r)


def test_the_oracle_swings_every_pendulum_of_a_batch_up():
    """With the true parameters, MPPI at the default settings brings each of 6 pendulums
    (m, l, b drawn around the nominal; torque below m g l) up and holds it (seed fixed)."""
    task = pendulum_swingup(6, seed=0)
    result = simulate_swingup(task, SampledModelMPC("oracle"), seed=0)
    assert bool(result.success.all()), result.success_step
    assert float(task.plant.u_max) < float((task.plant.theta[:, 0] * 9.81
                                            * task.plant.theta[:, 1]).min())


@pytest.mark.parametrize("kwargs, match", [
    ({"mode": "mean"}, "mode must be one of oracle, ce, bcr, ts, bayes-mpc"),
    ({"mode": "bcr", "posterior": None}, "needs a posterior"),
    ({"mode": "bcr", "temperature": -1.0}, "temperature must be a finite number >= 0"),
])
def test_bad_controller_arguments_name_them(kwargs, match):
    values = {"posterior": _posterior(), **kwargs}
    with pytest.raises(InputError, match=match):
        SampledModelMPC(**values)


@pytest.mark.parametrize("field, value", [("samples", 0), ("horizon_s", 0.0), ("draws", True),
                                          ("mppi_lambda", 0.0), ("noise_fraction", float("nan"))])
def test_bad_planner_settings_name_them(field, value):
    with pytest.raises(InputError, match=f"mpc.{field}"):
        MPPISettings(**{field: value})


def test_ts_keeps_its_draw_until_the_lazy_schedule_renews_it():
    """Without new data the posterior does not sharpen: a ts draw is renewed only at the start
    and every max_period steps, and held in between; a checkpoint carries the draw and the
    schedule (the resumed controller plans exactly as the uninterrupted one)."""
    task = pendulum_swingup(3, seed=4)
    controller = SampledModelMPC("ts", _posterior(), SMALL, max_period=3)
    controller.start(task, torch.Generator().manual_seed(0))
    x = task.start.expand(3, 2).clone()
    models, renewals = [], []
    for step in range(7):
        controller.act(x)
        models.append(controller._kept.clone())
        renewals.append(int(controller.new_models[0]))
        if step == 4:
            saved = controller.state_dict()
    assert renewals == [1, 1, 1, 2, 2, 2, 3]
    assert torch.equal(models[0], models[2]) and not torch.equal(models[2], models[3])
    assert torch.equal(models[3], models[5]) and not torch.equal(models[5], models[6])
    resumed = SampledModelMPC("ts", _posterior(), SMALL, max_period=3)
    resumed.start(task, torch.Generator().manual_seed(99))
    resumed.load_state_dict(saved)
    again = SampledModelMPC("ts", _posterior(), SMALL, max_period=3)
    again.start(task, torch.Generator().manual_seed(0))
    for _ in range(5):
        again.act(x)
    for _ in range(2):
        assert torch.equal(resumed.act(x)[0], again.act(x)[0])
