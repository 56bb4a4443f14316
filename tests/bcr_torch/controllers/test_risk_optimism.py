"""``ofu-auto``: its temperature is the posterior probability that CE's gain is unstable, its
model follows the posterior every step, and where no draw is at risk it is CE.

References: scipy's DARE and numpy's eigenvalues on the same posterior draws (replayed from
the controller's generator state), not the controller's own solver.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch

from bcr_torch.controllers import build_controller
from bcr_torch.controllers.risk_optimism import RiskTemperedOptimism
from bcr_torch.errors import InputError
from bcr_torch.running.config import ConfigError, load_config
from bcr_torch.running.experiment import build_task
from bcr_torch.running.simulate import simulate


def _setup(*over, runs=6):
    cfg = load_config("laplacian", [f"runs={runs}", "steps=40", *over])
    task = build_task(cfg)
    controller = build_controller("ofu-auto", cfg)
    controller.start(task, torch.Generator().manual_seed(3))
    return cfg, task, controller


def _feed(controller, task, steps, seed=0, scale=1.0):
    """Random-input transitions of the true plant into the controller's posterior."""
    gen = torch.Generator().manual_seed(seed)
    F, G = task.plant.F, task.plant.G
    B, n, m = task.num_runs, task.state_dim, task.control_dim
    x = torch.zeros(B, n, dtype=torch.float64)
    alive = torch.ones(B, dtype=torch.bool)
    for _ in range(steps):
        u = scale * torch.randn(B, m, generator=gen, dtype=torch.float64)
        x_next = x @ F.mT + u @ G.mT + 0.1 * torch.randn(B, n, generator=gen,
                                                         dtype=torch.float64)
        controller.prime(x, u, x_next, torch.zeros(B, dtype=torch.float64), alive)
        x = x_next


def _lqr(F, G, Q, R):
    X = scipy.linalg.solve_discrete_are(F, G, Q, R)
    return np.linalg.solve(R + G.T @ X @ G, G.T @ X @ F)


def test_the_temperature_is_the_share_of_draws_the_ce_gain_leaves_unstable():
    cfg, task, controller = _setup()
    _feed(controller, task, 25)  # a posterior that is neither the prior nor sharp
    state = controller.generator.get_state()
    mean = controller.filter.mean.numpy()
    x = torch.ones(task.num_runs, task.state_dim, dtype=torch.float64)
    controller.act(x)  # the first act renews every run
    replay = torch.Generator()
    replay.set_state(state)
    draws = controller.filter.sample(replay, (controller.num_samples,)).numpy()
    n, m = task.state_dim, task.control_dim
    Q, R = task.Q.numpy(), task.R.numpy()
    expected = []
    for b in range(task.num_runs):
        model = mean[b].reshape(n, n + m)
        K = _lqr(model[:, :n], model[:, n:], Q, R)
        unstable = [np.abs(np.linalg.eigvals(w.reshape(n, n + m)[:, :n]
                                             - w.reshape(n, n + m)[:, n:] @ K)).max() >= 1
                    for w in draws[:, b]]
        expected.append(np.mean(unstable))
    np.testing.assert_allclose(controller.risk.numpy(), expected, atol=0)
    assert 0 < max(expected) < 1  # the test case is one where the rule decides something


def test_the_optimistic_model_follows_the_posterior_every_step():
    cfg, task, controller = _setup()
    _feed(controller, task, 25)
    x = torch.ones(task.num_runs, task.state_dim, dtype=torch.float64)
    controller.act(x)
    assert bool(controller.optimistic.any())
    _feed(controller, task, 3, seed=1)  # the posterior moves; no renewal is due yet
    due = controller.schedule.due(torch.full((task.num_runs,), -1e300, dtype=torch.float64))
    assert not bool(due.any())
    controller.act(x)
    n, m = task.state_dim, task.control_dim
    L = np.linalg.cholesky(controller.filter.covariance.numpy())
    models = controller.filter.mean.numpy() + np.einsum("bij,bj->bi", L,
                                                        controller.direction.numpy())
    for b in np.flatnonzero(controller.optimistic.numpy()):
        model = models[b].reshape(n, n + m)
        K = _lqr(model[:, :n], model[:, n:], task.Q.numpy(), task.R.numpy())
        np.testing.assert_allclose(controller.gain[b].numpy(), K, rtol=1e-7, atol=1e-9)


def test_unprimed_from_a_mean_without_a_solution_it_is_optimistic_at_the_prior_risk():
    # The prior N(0, I) with mean G = 0: CE has no gain, so T is the prior probability that the
    # zero gain (u = 0) leaves F unstable, P(rho(F) >= 1) for a 3 x 3 matrix of independent
    # standard normals: here by numpy Monte Carlo (200000 draws, seed 0), against the
    # controller's 6 runs x 64 draws pooled, within 4 binomial standard errors.
    cfg, task, controller = _setup("task.prime_steps=0")
    controller.act(torch.ones(task.num_runs, task.state_dim, dtype=torch.float64))
    F = np.random.default_rng(0).standard_normal((200_000, 3, 3))
    p = float((np.abs(np.linalg.eigvals(F)).max(-1) >= 1).mean())
    pooled = controller.num_samples * task.num_runs
    assert abs(float(controller.risk.mean()) - p) <= 4 * np.sqrt(p * (1 - p) / pooled)
    assert bool(controller.optimistic.all())  # every run explores


def test_where_no_draw_is_at_risk_it_is_every_step_ce():
    cfg, task, controller = _setup()
    _feed(controller, task, 3000)  # a sharp posterior: no draw near the CE gain's boundary
    x = torch.ones(task.num_runs, task.state_dim, dtype=torch.float64)
    n, m = task.state_dim, task.control_dim
    for step in range(3):
        controller.act(x)
        assert bool((controller.risk == 0).all()) and not bool(controller.optimistic.any())
        for b, w in enumerate(controller.filter.mean.numpy()):
            model = w.reshape(n, n + m)
            K = _lqr(model[:, :n], model[:, n:], task.Q.numpy(), task.R.numpy())
            np.testing.assert_allclose(controller.gain[b].numpy(), K, rtol=1e-7, atol=1e-9)
        _feed(controller, task, 1, seed=10 + step)


def test_checkpoint_resume_is_exact(tmp_path):
    cfg = load_config("laplacian", ["runs=3", "steps=40", "task.prime_steps=10"])
    task = build_task(cfg)
    full = simulate(task, build_controller("ofu-auto", cfg), cfg.steps, cfg.seed,
                    progress=False)
    folder = tmp_path / "ckpt"
    simulate(task, build_controller("ofu-auto", cfg), 17, cfg.seed, str(folder),
             checkpoint_every=17, progress=False)
    resumed = simulate(task, build_controller("ofu-auto", cfg), cfg.steps, cfg.seed,
                       str(folder), checkpoint_every=17, progress=False)
    assert torch.equal(full.cost, resumed.cost)


@pytest.mark.parametrize("kwargs, name", [({"num_samples": 0}, "num_samples"),
                                          ({"delta": 1.5}, "delta")])
def test_bad_arguments_name_themselves(kwargs, name):
    cfg = load_config("laplacian", [])
    with pytest.raises(InputError, match=name):
        RiskTemperedOptimism(cfg.posterior, **kwargs)


def test_a_bad_config_value_names_its_field():
    with pytest.raises(ConfigError, match="ofu_auto.delta"):
        load_config("laplacian", ["ofu_auto.delta=0"])
    with pytest.raises(ConfigError, match="ofu_auto.num_samples"):
        load_config("laplacian", ["ofu_auto.num_samples=0"])
