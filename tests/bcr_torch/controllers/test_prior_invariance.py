"""Prior-scale invariance (issue 32's property): a controller whose exploration is a function of
the current posterior and the task must act the same, given the same posterior, whatever prior
it started from.

Two copies of a controller start from priors of standard deviation 1 and 10 (or 0.1); the first
learns from a stretch of data, and the second is handed that posterior (the filter's state) and
the same random stream. From there both drive the same plant on the same noise: their inputs
must agree to round-off. The reference is the first copy's own closed loop.
"""

from __future__ import annotations

import pytest
import torch

from bcr_torch.controllers import build_controller
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import build_task

STEPS = 40


def _controller(key: str, prior_std: float, task):
    cfg = load_config("laplacian", ["runs=6", f"steps={STEPS}", "task.prime_steps=0",
                                    f"posterior.prior_std={prior_std}"])
    controller = build_controller(key, cfg)
    controller.start(task, torch.Generator().manual_seed(5))
    return controller


def _transition(task, x, u, gen):
    noise = torch.randn(x.shape, generator=gen, dtype=x.dtype) * 0.1
    return x @ task.plant.F.mT + u @ task.plant.G.mT + noise


def _inputs(key: str, other_std: float) -> tuple[torch.Tensor, torch.Tensor]:
    """`(STEPS, B, m)` inputs of the copy that learned and of the copy handed its posterior."""
    task = build_task(load_config("laplacian", ["runs=6", f"steps={STEPS}",
                                                "task.prime_steps=0"]))
    learned, handed = _controller(key, 1.0, task), _controller(key, other_std, task)
    B, n, m = task.num_runs, task.state_dim, task.control_dim
    gen = torch.Generator().manual_seed(0)
    x = torch.zeros(B, n, dtype=torch.float64)
    alive, cost = torch.ones(B, dtype=torch.bool), torch.zeros(B, dtype=torch.float64)
    for _ in range(30):  # data through a random input
        u = torch.randn(B, m, generator=gen, dtype=torch.float64)
        x_next = _transition(task, x, u, gen)
        learned.prime(x, u, x_next, cost, alive)
        x = x_next
    handed.filter.load_state_dict(learned.filter.state_dict())
    handed.generator.set_state(learned.generator.get_state())
    inputs = ([], [])
    for _ in range(STEPS):
        u_learned, _ = learned.act(x)
        u_handed, _ = handed.act(x)
        inputs[0].append(u_learned)
        inputs[1].append(u_handed)
        x_next = _transition(task, x, u_learned, gen)
        learned.observe(x, u_learned, x_next, cost, alive)
        handed.observe(x, u_learned, x_next, cost, alive)
        x = x_next
    return torch.stack(inputs[0]), torch.stack(inputs[1])


@pytest.mark.parametrize("other_std", [10.0, 0.1])
@pytest.mark.parametrize("key", ["ce", "ts", "bcr", "ofu", "ofu-auto"])
def test_the_same_posterior_gives_the_same_actions_whatever_the_prior(key, other_std):
    learned, handed = _inputs(key, other_std)
    assert float(learned.abs().max()) > 0.1  # it acted
    torch.testing.assert_close(handed, learned, rtol=1e-8, atol=1e-8)


def test_the_information_temperature_depends_on_the_prior():
    """ofu-anneal's temperature is det(Cov_t / Cov_0)^(1/d): the prior it started from enters
    every draw. A measured defect (docs/regret.md), kept for comparison."""
    learned, handed = _inputs("ofu-anneal", 10.0)
    assert float((handed - learned).abs().max()) > 1e-3
