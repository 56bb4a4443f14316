"""Nonlinear plants: Jacobians, positivity, and BCR near the oracle on a small pendulum task."""

import re
from pathlib import Path

import torch

from bcr_torch.running.config import PlantConfig, load_config
from bcr_torch.running.experiment import build_controller, build_task
from bcr_torch.running.simulate import simulate
from bcr_torch.systems.nonlinear import GRAVITY, linearize, pendulum_dynamics
from bcr_torch.systems.plant_types import PLANT_TYPES

F64 = torch.float64


def test_pendulum_linearization_matches_the_analytic_jacobian():
    dt = 0.05
    theta = torch.tensor([[2.0, 0.5, 0.3]], dtype=F64)  # m, l, b
    A, B = linearize(pendulum_dynamics(dt), theta, 2, 1)
    m, l, b = 2.0, 0.5, 0.3
    inertia = m * l * l
    a21, a22 = dt * GRAVITY / l, 1 - dt * b / inertia
    A_ref = torch.tensor([[1 + dt * a21, dt * a22], [a21, a22]], dtype=F64)
    B_ref = torch.tensor([[dt * dt / inertia], [dt / inertia]], dtype=F64)
    assert torch.allclose(A[0], A_ref, rtol=1e-12) and torch.allclose(B[0], B_ref, rtol=1e-12)


def test_true_parameters_are_positive_and_frozen_by_seed():
    p = PlantConfig(type="cartpole", dt=0.02, u_max=20.0, noise_std=0.01, prior_log_std=0.5)
    a = PLANT_TYPES["cartpole"].build(p, 50, torch.Generator().manual_seed(1))
    b = PLANT_TYPES["cartpole"].build(p, 50, torch.Generator().manual_seed(1))
    assert bool((a.theta > 0).all()) and torch.equal(a.theta, b.theta)


def test_bcr_reaches_the_oracle_cost_on_the_pendulum():
    cfg = load_config("pendulum", ["runs=8", "steps=400"])
    task = build_task(cfg)
    cost = {}
    for key in ("oracle", "bcr"):
        trace = simulate(task, build_controller(key, cfg), cfg.steps, cfg.seed)
        cost[key] = float(trace.cost[-cfg.window:].nanmean())
        assert not bool(trace.diverged.any())
    # Seeded, 8 runs x 400 steps; the aim is "within 20% of the oracle".
    assert cost["bcr"] < 1.2 * cost["oracle"]


def test_readme_custom_plant_example_runs():
    text = Path(__file__).resolve().parents[3].joinpath("docs", "library.md").read_text()
    block = re.search(r"<!-- custom-plant-example -->\n```python\n(.*?)```", text, re.S)
    assert block, "docs/library.md lost its custom-plant example"
    code = block.group(1).replace("runs = 50", "runs = 4").replace("steps=1000", "steps=120")
    assert len(block.group(1).strip().splitlines()) < 30
    exec(compile(code, "docs/library.md example", "exec"), {})


def test_nonlinear_ce_acts_on_the_posterior_median_as_documented():
    """``ce``'s theta is exp(E[log theta]): the median of the posterior over theta (checked
    against the median of 20000 posterior draws), below its mean, and so described."""
    from bcr_torch.controllers import CONTROLLERS

    cfg = load_config("pendulum", ["runs=3", "steps=5"])
    task = build_task(cfg)
    ce = build_controller("ce", cfg)
    ce.start(task, torch.Generator().manual_seed(0))
    theta = ce._theta()
    draws = torch.exp(ce.filter.sample(torch.Generator().manual_seed(1), (20000,)))
    torch.testing.assert_close(theta, draws.median(0).values, rtol=0.02, atol=0)
    assert bool((theta < draws.mean(0)).all())
    assert "median" in CONTROLLERS["nonlinear"].lookup("ce").description


def test_step_names_an_input_of_the_wrong_shape():
    """The dynamics read u[..., 0]: a wrong u used to be taken silently."""
    import pytest

    from bcr_torch.errors import InputError
    from bcr_torch.systems.nonlinear import log_normal_plant

    plant = log_normal_plant(pendulum_dynamics(0.05), (1.0, 1.0, 0.1), ("m", "l", "b"), 2, 3,
                             torch.Generator().manual_seed(0), 5.0, 0.01, 0.3)
    x = torch.zeros(3, 2, dtype=torch.float64)
    with pytest.raises(InputError, match=r"u: expected shape \(\*batch, 1\) for this plant "
                                         r"\(n = 2, m = 1\), got \(3, 2\)"):
        plant.step(x, torch.zeros(3, 2, dtype=torch.float64), x)
    assert plant.step(x, torch.zeros(3, 1, dtype=torch.float64), x).shape == (3, 2)
