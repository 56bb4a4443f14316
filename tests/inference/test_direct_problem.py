"""Direct (nonlinear, d = 10) cost model on a fixed data set: backends vs a Pyro NUTS reference."""

from __future__ import annotations

import pytest
import scipy.linalg
import torch

import inference as inf
from bcr_torch.observation_models import direct_cost_observation_model, q_matrix

STEPS, SIGMA = 60, 0.1**0.5


def direct_data(seed=0):
    """Mass-less particle (F = G = Q = R = I); returns model, theta_true, contexts, costs."""
    n = m = 2
    eye = torch.eye(2, dtype=torch.float64)
    v = torch.as_tensor(
        scipy.linalg.solve_discrete_are(eye.numpy(), eye.numpy(), eye.numpy(), eye.numpy())
    )
    q_true = q_matrix(eye, eye, eye, eye, v)
    model = direct_cost_observation_model(n, m, SIGMA)
    factor = torch.linalg.cholesky(q_true).mT  # upper, M = m^T m
    theta_true = model.transform.from_factor(factor)
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(STEPS, n, generator=gen, dtype=torch.float64)
    u = torch.randn(STEPS, m, generator=gen, dtype=torch.float64)
    x_next = x + u
    cost = (x**2).sum(-1, keepdim=True) + (u**2).sum(-1, keepdim=True)
    cost = cost + SIGMA * torch.randn(STEPS, 1, generator=gen, dtype=torch.float64)
    return model, theta_true, torch.cat([x, u, x_next], -1), cost


def run_backend(name, model, prior_mean, prior_cov, contexts, costs, **options):
    f = inf.make_filter(name, model, prior_mean, prior_cov, **options)
    for t in range(STEPS):
        f.update(costs[t], contexts[t])
    return f


@pytest.mark.parametrize("name", ["ukf", "pf", "svi"])
def test_direct_backends_learn_and_keep_positive_diagonal(name):
    model, theta_true, contexts, costs = direct_data()
    prior_mean, prior_cov = theta_true + 0.3, 0.1 * torch.eye(10, dtype=torch.float64)
    f = run_backend(name, model, prior_mean, prior_cov, contexts, costs)
    assert bool(torch.isfinite(f.mean).all())
    residual = (model.predict(f.mean, contexts) - costs).pow(2).mean()
    prior_residual = (model.predict(prior_mean, contexts) - costs).pow(2).mean()
    assert residual < 0.5 * prior_residual
    draws = f.sample(torch.Generator().manual_seed(0), (200,))
    assert bool((model.transform.to_factor(draws).diagonal(dim1=-2, dim2=-1) > 0).all())
    if name == "pf":
        diag = model.transform.to_factor(f.particles).diagonal(dim1=-2, dim2=-1)
        assert bool((diag > 0).all())


def nuts_reference(model, prior_mean, prior_cov, contexts, costs, samples=300, warmup=200):
    import pyro
    import pyro.distributions as dist
    from pyro.infer import MCMC, NUTS

    def pyro_model():
        theta = pyro.sample("theta", dist.MultivariateNormal(prior_mean, prior_cov))
        with pyro.plate("steps", STEPS):
            model.observe(theta.expand(STEPS, 10), contexts, costs)

    pyro.set_rng_seed(0)
    kernel = NUTS(pyro_model, max_tree_depth=5)
    mcmc = MCMC(kernel, num_samples=samples, warmup_steps=warmup, disable_progbar=True)
    mcmc.run()
    draws = mcmc.get_samples()["theta"]
    return draws.mean(0), draws.std(0)


@pytest.mark.slow
@pytest.mark.xfail(
    reason="measured (NUTS 300/200, tree depth 5, ~6 min on 2 loaded cores): ukf, pf and svi "
    "agree with each other but sit ~14 NUTS sd from the NUTS mean with 0.36-0.47 of its sd; "
    "the cost model leaves directions of M unidentified, so the posterior is not locally "
    "Gaussian there (or NUTS is unconverged): unresolved",
    strict=False,
)
def test_direct_backends_match_nuts():
    model, theta_true, contexts, costs = direct_data()
    prior_mean, prior_cov = theta_true + 0.3, 0.1 * torch.eye(10, dtype=torch.float64)
    ref_mean, ref_sd = nuts_reference(model, prior_mean, prior_cov, contexts, costs)
    tolerances = {"ukf": (1.0, 0.5), "pf": (0.5, 0.3), "svi": (0.5, 0.3)}
    for name, (mean_tol, sd_tol) in tolerances.items():
        options = {"num_particles": 4000} if name == "pf" else {}
        f = run_backend(name, model, prior_mean, prior_cov, contexts, costs, **options)
        z = ((f.mean - ref_mean).abs() / ref_sd).mean()
        sd_ratio = f.covariance.diagonal(dim1=-2, dim2=-1).sqrt() / ref_sd
        assert float(z) < mean_tol, (name, float(z))
        assert float((sd_ratio - 1).abs().mean()) < sd_tol, (name, sd_ratio)
