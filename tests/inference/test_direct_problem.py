"""Direct (nonlinear, d = 10) cost model on a fixed data set: backends vs a Pyro NUTS reference."""

from __future__ import annotations

import functools

import bcr_torch.inference as inf
import pytest
import scipy.linalg
import torch

from bcr_torch.systems.observation_models import direct_cost_observation_model, q_matrix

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
def test_direct_backends_learn(name):
    model, theta_true, contexts, costs = direct_data()
    prior_mean, prior_cov = theta_true + 0.3, 0.1 * torch.eye(10, dtype=torch.float64)
    f = run_backend(name, model, prior_mean, prior_cov, contexts, costs)
    assert bool(torch.isfinite(f.mean).all())
    residual = (model.predict(f.mean, contexts) - costs).pow(2).mean()
    prior_residual = (model.predict(prior_mean, contexts) - costs).pow(2).mean()
    assert residual < 0.5 * prior_residual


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


BACKENDS = ["ukf", "pf", "ngvi", "svi"]
PF_PARTICLES, IS_DRAWS = 4000, 20000


def _run_reference_backend(name):
    model, theta_true, contexts, costs = direct_data()
    prior_mean, prior_cov = theta_true + 0.3, 0.1 * torch.eye(10, dtype=torch.float64)
    options = {"num_particles": PF_PARTICLES} if name == "pf" else {}
    return run_backend(name, model, prior_mean, prior_cov, contexts, costs, **options)


def _assert_matches_to_monte_carlo_error(name, f, ref_mean, ref_sd, ref_ess):
    """The backend's posterior mean and sd against an exact reference, to within what Monte
    Carlo error explains. With ESS e the reference mean of coordinate i has s.e. sd_i /
    sqrt(e) and its sd a relative s.e. sqrt(1 / (2 e)); the particle filter adds its own
    (its ESS, optimistic for a resampled cloud); the other backends are deterministic given
    their seed. Bound: every one of the 10 coordinates within 4 combined s.e. (a false alarm
    for an exact backend has probability ~ 10 x 6e-5)."""
    inv_ess = 1.0 / ref_ess
    if name == "pf":
        inv_ess = inv_ess + 1.0 / f.effective_sample_size.reshape(-1)[0].item()
    z = ((f.mean - ref_mean) / ref_sd).abs()
    sd_ratio = f.covariance.diagonal(dim1=-2, dim2=-1).sqrt() / ref_sd
    mean_bound, sd_bound = 4 * inv_ess**0.5, 4 * (inv_ess / 2) ** 0.5
    assert float(z.max()) < mean_bound, (name, float(z.max()), mean_bound)
    assert float((sd_ratio - 1).abs().max()) < sd_bound, (name, sd_ratio, sd_bound)


@functools.lru_cache(maxsize=1)
def _importance_sampling_reference():
    model, theta_true, contexts, costs = direct_data()
    prior_mean, prior_cov = theta_true + 0.3, 0.1 * torch.eye(10, dtype=torch.float64)
    log_posterior = exact_log_posterior(model, prior_mean, prior_cov, contexts, costs)
    return importance_reference(log_posterior, prior_mean, draws=IS_DRAWS)


def test_importance_sampling_reference_is_reliable():
    ref_mean, ref_sd, ess, mode, _ = _importance_sampling_reference()
    assert ess > 0.3 * IS_DRAWS  # the posterior is close to Gaussian: the proposal fits it
    # A near-Gaussian posterior has its mean close to its mode (a priori bound, 0.2 sd).
    assert float(((ref_mean - mode).abs() / ref_sd).max()) < 0.2


# Measured (seed 0, this data set, against importance sampling with ESS 10632 of 20000):
# max (and mean) over the 10 coordinates of |mean - reference| / reference sd, and the range
# of the sd ratio. The 4-s.e. bounds are 0.039 sd for the mean and 0.027 for the sd ratio
# (the PF: 0.082 and 0.058 with its ESS of 3095). Before, the bounds were set just above these
# numbers (ukf 1.0, pf 0.75, ngvi 2.5, svi 2.0 sd on the mean over coordinates).
_MEASURED = {
    "ukf": "measured: mean 1.25 sd off at worst (0.74 on average), sd ratio 1.18-1.50 "
           "(bounds 0.039 sd / 0.027): the unweighted UKF is a Gaussian approximation and "
           "about 1.3x too wide",
    "pf": "measured: mean 1.37 sd off at worst (0.51 on average), sd ratio 0.99-1.24 with "
          "4000 particles, ESS 3095 (bounds 0.082 sd / 0.058): a bias, not Monte Carlo error",
    "ngvi": "measured: mean 2.99 sd off at worst (1.76 on average), sd ratio 0.77-0.99 "
            "(bounds 0.039 sd / 0.027): one Gauss-Newton step per update does not converge "
            "on the early updates, ~20 posterior sd from the prior",
    "svi": "measured: mean 3.32 sd off at worst (1.79 on average), sd ratio 0.70-1.06 "
           "(bounds 0.039 sd / 0.027); the issue's own target, 1.0 sd, is not met either",
}


@pytest.mark.parametrize("name", [
    pytest.param(name, marks=pytest.mark.xfail(strict=True, reason=_MEASURED[name]))
    for name in BACKENDS
])
def test_direct_backend_matches_importance_sampling(name):
    """Fast exact-posterior reference: d = 10 is small enough for importance sampling
    (20000 draws, seed 0)."""
    ref_mean, ref_sd, ess, _, _ = _importance_sampling_reference()
    f = _run_reference_backend(name)
    _assert_matches_to_monte_carlo_error(name, f, ref_mean, ref_sd, ess)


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


@functools.lru_cache(maxsize=1)
def _nuts_reference():
    """NUTS moments (mean, sd, smallest ESS), checked against importance sampling."""
    from pyro.ops.stats import effective_sample_size, split_gelman_rubin

    model, theta_true, contexts, costs = direct_data()
    prior_mean, prior_cov = theta_true + 0.3, 0.1 * torch.eye(10, dtype=torch.float64)
    draws = nuts_reference(model, prior_mean, prior_cov, contexts, costs)
    assert float(split_gelman_rubin(draws, 0, 1).max()) < 1.05
    flat = draws.reshape(-1, 10)
    ref_mean, ref_sd = flat.mean(0), flat.std(0)
    # NUTS and importance sampling agree: two independent exact references, to 4 combined
    # Monte Carlo s.e. (NUTS: its effective sample size per coordinate, the smallest one).
    nuts_ess = float(effective_sample_size(draws, 0, 1).min())
    is_mean, is_sd, is_ess, _, _ = _importance_sampling_reference()
    inv_ess = 1.0 / nuts_ess + 1.0 / is_ess
    assert float(((ref_mean - is_mean).abs() / is_sd).max()) < 4 * inv_ess**0.5
    assert float((ref_sd / is_sd - 1).abs().max()) < 4 * (inv_ess / 2) ** 0.5
    return ref_mean, ref_sd, nuts_ess


@pytest.mark.slow  # ~60 s on the shared 2-core machine: NUTS, 2 chains of 300 + 300 warmup
def test_nuts_and_importance_sampling_agree():
    _nuts_reference()


@pytest.mark.slow
@pytest.mark.parametrize("name", [
    pytest.param(name, marks=pytest.mark.xfail(strict=True, reason=(
        "fails as against importance sampling, which NUTS agrees with to Monte Carlo error "
        "(numbers there, not re-measured against NUTS): " + _MEASURED[name])))
    for name in BACKENDS
])
def test_direct_backend_matches_nuts(name):
    ref_mean, ref_sd, nuts_ess = _nuts_reference()
    f = _run_reference_backend(name)
    _assert_matches_to_monte_carlo_error(name, f, ref_mean, ref_sd, nuts_ess)
