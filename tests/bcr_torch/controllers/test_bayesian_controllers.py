"""Temperatures, lazy CE, bayes-lqr and the recommended controller on the Laplacian."""

from __future__ import annotations

import math

import pytest
import torch

from bcr_torch.control.metrics import stationary_cost
from bcr_torch.controllers import BayesLQR, build_controller
from bcr_torch.running.config import ConfigError, load_config
from bcr_torch.running.experiment import build_task
from bcr_torch.running.simulate import simulate
from bcr_torch.systems.observation_models import unpack_dynamics


def _laplacian(*over):
    cfg = load_config("laplacian", ["runs=4", "steps=30", "task.prime_steps=20", *over])
    return cfg, build_task(cfg)


def _cost(cfg, task, key):
    return simulate(task, build_controller(key, cfg), cfg.steps, cfg.seed).cost


@pytest.mark.parametrize("backend", ["kalman", "ukf", "pf"])
def test_bcr_at_temperature_zero_is_ce_exactly(backend):
    # Each controller's particle filter has its own stream (bcr_torch.running.streams): one
    # explicit pf seed gives ce and bcr the same particle clouds, as the claim needs.
    over = [f"posterior.backend={backend}", "posterior.options.pf.num_particles=200",
            "posterior.options.pf.seed=0"]
    cfg, task = _laplacian(*over)
    ce = _cost(cfg, task, "ce")
    cold, _ = _laplacian(*over, "bcr.temperature=0.0")
    assert torch.equal(_cost(cold, task, "bcr"), ce)
    warm, _ = _laplacian(*over, "bcr.temperature=1.0")
    assert not torch.equal(_cost(warm, task, "bcr"), ce)


def test_lazy_samplers_at_temperature_zero_are_lazy_ce():
    cfg, task = _laplacian("ce.lazy=true", "ts.temperature=0.0", "ofu.temperature=0.0")
    lazy_ce = _cost(cfg, task, "ce")
    assert torch.equal(_cost(cfg, task, "ts"), lazy_ce)
    assert torch.equal(_cost(cfg, task, "ofu"), lazy_ce)
    every_step, _ = _laplacian()
    assert not torch.equal(_cost(every_step, task, "ce"), lazy_ce)


def test_lazy_ce_renews_on_the_schedule():
    cfg, task = _laplacian("ce.lazy=true", "ts.max_period=7")
    controller = build_controller("ce", cfg)
    simulate(task, controller, cfg.steps, cfg.seed)
    assert bool((controller.new_models < cfg.steps).all())
    assert bool((controller.new_models >= math.ceil(cfg.steps / 7)).all())


@pytest.mark.parametrize("value", ["-1.0", "\"hot\"", "nan"])
def test_bad_temperature_is_a_config_error(value):
    with pytest.raises(ConfigError, match="bcr.temperature"):
        _laplacian(f"bcr.temperature={value}")


def test_information_temperature_is_one_at_the_prior_and_falls_with_data():
    cfg, task = _laplacian("task.prime_steps=0")
    controller = build_controller("ofu-anneal", cfg)
    controller.start(task, torch.Generator().manual_seed(0))
    assert torch.allclose(controller.draw_temperature(), torch.ones(cfg.runs, dtype=torch.float64))
    simulate(task, controller, cfg.steps, cfg.seed)
    T = controller.draw_temperature()
    # Closed form: det Cov_t / det Cov_0 of the Kalman posterior, to the power 1/d.
    d = controller.filter.param_dim
    ratio = torch.linalg.slogdet(controller.filter.covariance)[1] - d * math.log(1.0)
    torch.testing.assert_close(T, torch.exp(ratio / d).clamp(max=1))
    assert bool((T < 0.1).all())


def test_bayes_lqr_never_prices_worse_than_ce_on_its_draws():
    """On the draws of a renewal, the chosen gain's capped mean cost (recomputed here with the
    compiled stationary-cost kernel, a separate code path) is at most CE's gain's."""
    cfg, task = _laplacian()
    controller = BayesLQR(cfg.posterior, num_samples=32, lazy=False)
    simulate(task, controller, 5, cfg.seed)
    gen_state = controller.generator.get_state()
    n, m = task.state_dim, task.control_dim
    draws = controller._draws(None)
    controller.generator.set_state(gen_state)
    gain, ok = controller._new_gains(None)
    assert bool(ok.all())
    F, G = unpack_dynamics(draws, n, m)
    optimal = (controller._gains(draws).X * task.plant.noise_cov).sum((-2, -1))
    ce_gain = controller._gains(controller.filter.mean).K

    def capped(K):
        J = stationary_cost(F, G, task.Q, task.R, K.expand(F.shape[0], *K.shape),
                            task.plant.noise_cov)
        return torch.minimum(J, 10 * optimal).mean(0)

    assert bool((capped(gain) <= capped(ce_gain) * (1 + 1e-9)).all())
    torch.testing.assert_close(capped(gain), controller.last_result.objective)


def test_bayes_lqr_checkpoint_resume_is_exact(tmp_path):
    cfg, task = _laplacian()
    full = simulate(task, build_controller("bayes-lqr", cfg), cfg.steps, cfg.seed)
    folder = tmp_path / "ck"
    first = build_controller("bayes-lqr", cfg)
    simulate(task, first, 10, cfg.seed, str(folder), checkpoint_every=5)
    resumed = simulate(task, build_controller("bayes-lqr", cfg), cfg.steps, cfg.seed, str(folder),
                       checkpoint_every=5)
    assert torch.equal(resumed.cost, full.cost)


@pytest.mark.parametrize("kwargs, name", [({"num_samples": 1}, "num_samples"),
                                          ({"cap": 1.0}, "cap"), ({"max_iter": -1}, "max_iter"),
                                          ({"lazy": "yes"}, "lazy")])
def test_bayes_lqr_bad_arguments_name_themselves(kwargs, name):
    cfg, _ = _laplacian()
    with pytest.raises(ValueError, match=name):
        BayesLQR(cfg.posterior, **kwargs)
