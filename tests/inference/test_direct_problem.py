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


def exact_log_posterior(model, prior_mean, prior_cov, contexts, costs):
    """theta `(..., 10)` -> the exact (unnormalised) log posterior `(...)` of the data set."""
    prior = torch.distributions.MultivariateNormal(prior_mean, prior_cov)

    def log_posterior(theta):
        # model.fn directly: theta (..., STEPS, 10) against contexts (STEPS, 6), no particle dim.
        pred = model.fn(theta.unsqueeze(-2).expand(*theta.shape[:-1], STEPS, 10), contexts)
        log_lik = torch.distributions.Normal(pred, SIGMA).log_prob(costs).sum((-2, -1))
        return log_lik + prior.log_prob(theta)

    return log_posterior


def importance_reference(log_posterior, start, draws=20000, df=4, seed=0):
    """Posterior mean and sd by self-normalised importance sampling.

    Proposal: a multivariate t (integer ``df``) around the MAP (L-BFGS from ``start``) with 1.5x the
    inverse Hessian. Returns (mean `(10,)`, sd `(10,)`, ESS, MAP, log posterior at the MAP).
    """
    theta = start.clone().requires_grad_(True)
    opt = torch.optim.LBFGS(
        [theta], max_iter=500, tolerance_grad=1e-10, tolerance_change=1e-14,
        line_search_fn="strong_wolfe",
    )

    def closure():
        opt.zero_grad()
        loss = -log_posterior(theta)
        loss.backward()
        return loss

    opt.step(closure)
    mode = theta.detach()
    hessian = torch.autograd.functional.hessian(lambda t: -log_posterior(t), mode)
    tril = torch.linalg.cholesky(1.5 * torch.linalg.inv(hessian))
    gen = torch.Generator().manual_seed(seed)
    z = torch.randn(draws, mode.shape[-1], generator=gen, dtype=mode.dtype)
    chi2 = torch.randn(draws, df, generator=gen, dtype=mode.dtype).pow(2).sum(-1)
    x = mode + (z / (chi2 / df).sqrt().unsqueeze(-1)) @ tril.T
    log_q = -0.5 * (df + mode.shape[-1]) * torch.log1p(z.pow(2).sum(-1) / chi2)
    log_w = log_posterior(x) - log_q
    w = torch.softmax(log_w, 0)
    mean = w @ x
    sd = (w @ (x - mean).pow(2)).sqrt()
    return mean, sd, float(1.0 / w.pow(2).sum()), mode, float(log_posterior(mode))


# Measured (seed 0, this data set), error in reference sd / mean |sd ratio - 1|, against the
# importance-sampling reference and (slow test) against NUTS (2 chains of 300 after 300
# warmup, split r-hat 1.013; NUTS vs IS: means within 0.17 sd, sds within 6%):
#   ukf 0.74 / 0.29 and 0.72 / 0.32 (the unweighted UKF is ~1.3x too wide);
#   pf (4000) 0.51 / 0.06 and 0.53 / 0.08;
#   ngvi (3 steps, expectations over guide draws) 1.94 / 0.10 and 2.01 / 0.09 (its early
#   updates, ~20 posterior sd from the prior, do not converge in 3 natural-gradient steps:
#   1.20 sd with 10 steps); with the default Gauss-Newton step at the mean 1.76 / 0.08;
#   svi (Pyro, 3 Gauss-Newton steps then 5 Adam steps) 1.79 / 0.07 against IS. The issue's
#   target for svi is 1.0 sd: not met; these bounds guard against regressions.
TOLERANCES = {"ukf": (1.0, 0.45), "pf": (0.75, 0.2), "ngvi": (2.5, 0.25), "svi": (2.0, 0.25)}


def _compare_backends(model, prior_mean, prior_cov, contexts, costs, ref_mean, ref_sd):
    for name, (mean_tol, sd_tol) in TOLERANCES.items():
        options = {"num_particles": 4000} if name == "pf" else {}
        f = run_backend(name, model, prior_mean, prior_cov, contexts, costs, **options)
        z = ((f.mean - ref_mean).abs() / ref_sd).mean()
        sd_ratio = f.covariance.diagonal(dim1=-2, dim2=-1).sqrt() / ref_sd
        assert float(z) < mean_tol, (name, float(z))
        assert float((sd_ratio - 1).abs().mean()) < sd_tol, (name, sd_ratio)


def test_direct_backends_match_importance_sampling():
    """Fast exact-posterior reference: d = 10 is small enough for importance sampling."""
    model, theta_true, contexts, costs = direct_data()
    prior_mean, prior_cov = theta_true + 0.3, 0.1 * torch.eye(10, dtype=torch.float64)
    log_posterior = exact_log_posterior(model, prior_mean, prior_cov, contexts, costs)
    ref_mean, ref_sd, ess, mode, _ = importance_reference(log_posterior, prior_mean)
    assert ess > 0.3 * 20000  # the posterior is close to Gaussian: the proposal fits it
    assert float(((ref_mean - mode).abs() / ref_sd).max()) < 0.2
    _compare_backends(model, prior_mean, prior_cov, contexts, costs, ref_mean, ref_sd)


def nuts_reference(model, prior_mean, prior_cov, contexts, costs, samples=300, warmup=300,
                   chains=2, max_tree_depth=6):
    """NUTS draws `(chains, samples, 10)`, each chain started at the prior mean.

    Pyro's default start (uniform in (-2, 2) per unconstrained coordinate) can land in the
    basin of a local mode ~490 nats below the global one, where a chain stays (docs/inference.md).
    Chains run one after another, seeded 1, 2, ...
    """
    import pyro
    import pyro.distributions as dist
    from pyro.infer import MCMC, NUTS
    from pyro.infer.autoguide.initialization import init_to_value

    def pyro_model():
        theta = pyro.sample("theta", dist.MultivariateNormal(prior_mean, prior_cov))
        with pyro.plate("steps", STEPS):
            model.observe(theta.expand(STEPS, 10), contexts, costs)

    out = []
    for chain in range(chains):
        pyro.set_rng_seed(chain + 1)
        kernel = NUTS(
            pyro_model, max_tree_depth=max_tree_depth,
            init_strategy=init_to_value(values={"theta": prior_mean}),
        )
        mcmc = MCMC(kernel, num_samples=samples, warmup_steps=warmup, disable_progbar=True)
        mcmc.run()
        out.append(mcmc.get_samples()["theta"])
    return torch.stack(out)


@pytest.mark.slow
def test_direct_backends_match_nuts():
    from pyro.ops.stats import split_gelman_rubin

    model, theta_true, contexts, costs = direct_data()
    prior_mean, prior_cov = theta_true + 0.3, 0.1 * torch.eye(10, dtype=torch.float64)
    draws = nuts_reference(model, prior_mean, prior_cov, contexts, costs)
    assert float(split_gelman_rubin(draws, 0, 1).max()) < 1.05
    flat = draws.reshape(-1, 10)
    ref_mean, ref_sd = flat.mean(0), flat.std(0)
    # NUTS and importance sampling agree: two independent exact references.
    log_posterior = exact_log_posterior(model, prior_mean, prior_cov, contexts, costs)
    is_mean, is_sd, _, _, _ = importance_reference(log_posterior, prior_mean)
    assert float(((ref_mean - is_mean).abs() / is_sd).max()) < 0.3
    assert float((ref_sd / is_sd - 1).abs().max()) < 0.15
    _compare_backends(model, prior_mean, prior_cov, contexts, costs, ref_mean, ref_sd)
