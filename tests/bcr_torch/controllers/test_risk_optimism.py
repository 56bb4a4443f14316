"""``ofu-auto``: its temperature is the posterior probability that CE's gain is unstable, its
model follows the posterior every step, and where no draw is at risk it is CE.

References: scipy's DARE and numpy's eigenvalues on the same posterior draws (replayed from
the controller's generator state), not the controller's own solver.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import torch

from bcr_torch.controllers import build_controller
from bcr_torch.controllers.indirect import chi2_upper_quantile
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


def _dare_or_none(F, G, Q, R):
    try:
        X = scipy.linalg.solve_discrete_are(F, G, Q, R)
    except (np.linalg.LinAlgError, ValueError):
        return None
    K = np.linalg.solve(R + G.T @ X @ G, G.T @ X @ F)
    return X if np.abs(np.linalg.eigvals(F - G @ K)).max() < 1 else None


def test_the_optimistic_draw_is_the_cheapest_tempered_draw_in_the_credible_ellipsoid():
    """An independent replay of a renewal: the same normals, numpy's Cholesky factor, the
    draws tempered by T, scipy's chi-square quantile and DARE, the argmin of trace(X W)."""
    from scipy.stats import chi2

    cfg, task, controller = _setup()
    _feed(controller, task, 25)
    state = controller.generator.get_state()
    mean = controller.filter.mean.numpy()
    cov = controller.filter.covariance.numpy()
    controller.act(torch.ones(task.num_runs, task.state_dim, dtype=torch.float64))
    replay = torch.Generator()
    replay.set_state(state)
    B, n, m = task.num_runs, task.state_dim, task.control_dim
    d = n * (n + m)
    N = controller.num_samples
    noise = torch.randn(N, B, d, generator=replay, dtype=torch.float64).numpy()
    Q, R, W = task.Q.numpy(), task.R.numpy(), task.plant.noise_cov.numpy()
    radius = chi2.ppf(1 - controller.delta, d)
    adopted = 0
    for b in range(B):
        L = np.linalg.cholesky(cov[b])
        T = controller.risk[b].item()
        white = np.sqrt(T) * noise[:, b]  # L^-1 (tempered - mean) of each draw
        tempered = mean[b] + white @ L.T
        costs = np.full(N, np.inf)
        for i in range(N):
            if white[i] @ white[i] <= radius:
                model = tempered[i].reshape(n, n + m)
                X = _dare_or_none(model[:, :n], model[:, n:], Q, R)
                costs[i] = np.inf if X is None else np.trace(X @ W)
        if T > 0 and np.isfinite(costs).any():
            adopted += 1
            assert controller.optimistic[b]
            np.testing.assert_allclose(controller.direction[b].numpy(),
                                       white[np.argmin(costs)], rtol=1e-9, atol=1e-12)
        else:
            assert not controller.optimistic[b]
            assert not controller.direction[b].any()
    assert adopted >= 2  # the case is one where the choice is made


def test_the_optimistic_model_follows_the_posterior_between_renewals():
    # Small inputs keep the posterior wide (so that runs explore) and one more transition
    # does not double the precision's determinant (so that no run renews): the gain must be
    # the LQR gain of mean_t + L_t z at the new posterior, not the model of the renewal.
    cfg, task, controller = _setup()
    _feed(controller, task, 100, scale=0.05)
    x = torch.ones(task.num_runs, task.state_dim, dtype=torch.float64)
    controller.act(x)
    runs = np.flatnonzero(controller.optimistic.numpy())
    assert len(runs) >= 2
    n, m = task.state_dim, task.control_dim
    Q, R = task.Q.numpy(), task.R.numpy()

    def model_gains():
        L = np.linalg.cholesky(controller.filter.covariance.numpy())
        models = controller.filter.mean.numpy() + np.einsum(
            "bij,bj->bi", L, controller.direction.numpy())
        return {b: _lqr(models[b].reshape(n, n + m)[:, :n], models[b].reshape(n, n + m)[:, n:],
                        Q, R) for b in runs}

    frozen = model_gains()
    direction = controller.direction.clone()
    _feed(controller, task, 1, seed=1, scale=0.05)
    logdet = torch.linalg.slogdet(controller.filter.covariance)[1].neg()
    assert not bool(controller.schedule.due(logdet).any())
    controller.act(x)
    assert torch.equal(controller.direction, direction)  # no renewal happened
    for b, K in model_gains().items():
        np.testing.assert_allclose(controller.gain[b].numpy(), K, rtol=1e-7, atol=1e-9)
        assert np.abs(K - frozen[b]).max() > 1e-6  # the posterior moved the model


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


@pytest.mark.parametrize("dof", [1, 2, 18, 88, 140, 1000])
@pytest.mark.parametrize("tail", [0.5, 0.05, 1e-6, 1e-12])
def test_the_ellipsoid_radius_is_scipys_chi_square_quantile(dof, tail):
    from scipy.stats import chi2

    assert chi2_upper_quantile(dof, tail) == pytest.approx(chi2.isf(tail, dof), rel=1e-9)


@pytest.mark.parametrize("tail", [0.0, 1.0, -0.1])
def test_the_ellipsoid_tail_must_be_a_probability(tail):
    with pytest.raises(InputError, match="tail"):
        chi2_upper_quantile(3, tail)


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


def test_an_optimistic_model_without_a_solution_falls_back_to_the_mean_gain():
    # Run 0's offset is made non-finite, so its model has no solution: that run must act with
    # the LQR gain of the posterior mean (scipy), the other runs with their own models.
    cfg, task, controller = _setup()
    _feed(controller, task, 100, scale=0.05)
    x = torch.ones(task.num_runs, task.state_dim, dtype=torch.float64)
    controller.act(x)
    controller.direction[0] = math.inf
    controller.optimistic[0] = True
    failed = controller.failed_solves.clone()
    controller.act(x)
    n, m = task.state_dim, task.control_dim
    model = controller.filter.mean.numpy()[0].reshape(n, n + m)
    K = _lqr(model[:, :n], model[:, n:], task.Q.numpy(), task.R.numpy())
    np.testing.assert_allclose(controller.gain[0].numpy(), K, rtol=1e-7, atol=1e-9)
    assert torch.equal(controller.failed_solves, failed)
