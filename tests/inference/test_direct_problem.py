"""Direct (nonlinear, d = 10) cost model on a fixed data set: backends vs a Pyro NUTS reference."""

from __future__ import annotations

import functools

import bcr_torch.inference as inf
import numpy as np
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


GAUSSIAN_BACKENDS = ["ngvi", "svi"]
# The issue's target for a Gaussian backend: its mean within 0.25 reference sd, its sd within
# 10%. A Gaussian cannot do better than the exact posterior's own departure from one, which the
# importance-sampling test above bounds (its mean 0.2 sd from its mode at most).
GAUSSIAN_MEAN_SD, GAUSSIAN_SD_RATIO = 0.25, 0.10


def test_pf_matches_importance_sampling():
    """The particle filter's moves target the exact full-history posterior (feature
    statistics, inference/history.py): its mean and sd within 4 Monte Carlo s.e. of the
    reference's."""
    ref_mean, ref_sd, ess, _, _ = _importance_sampling_reference()
    f = _run_reference_backend("pf")
    _assert_matches_to_monte_carlo_error("pf", f, ref_mean, ref_sd, ess)


def _assert_gaussian_fit(name, f, ref_mean, ref_sd, ref_ess, mode):
    """The Gaussian target, widened by the reference's own Monte Carlo error (4 s.e. at its
    effective sample size: 0.04 sd and 2.7% for importance sampling, ~0.19 sd and ~13% for
    NUTS's ~450)."""
    z = ((f.mean - ref_mean) / ref_sd).abs()
    sd_ratio = f.covariance.diagonal(dim1=-2, dim2=-1).sqrt() / ref_sd
    assert float(z.max()) < GAUSSIAN_MEAN_SD + 4 / ref_ess**0.5, (name, z)
    assert float((sd_ratio - 1).abs().max()) < GAUSSIAN_SD_RATIO + 4 / (2 * ref_ess)**0.5, \
        (name, sd_ratio)
    # What the error is: the backend sits at the exact posterior's mode (L-BFGS on the exact
    # log posterior, in the reference), 0.05 sd at most, not somewhere the updates stopped.
    assert float(((f.mean - mode) / ref_sd).abs().max()) < 0.05, (name, f.mean - mode)


@pytest.mark.parametrize("name", GAUSSIAN_BACKENDS)
def test_gaussian_backend_fits_the_exact_posterior(name):
    ref_mean, ref_sd, ess, mode, _ = _importance_sampling_reference()
    f = _run_reference_backend(name)
    assert f.history  # the full-history fit is what this test is about
    _assert_gaussian_fit(name, f, ref_mean, ref_sd, ess, mode)


def test_one_step_updates_are_what_the_full_history_fixes():
    """Without the statistics (``full_history=False``) ngvi chains one-step Gauss-Newton
    fits and misses by ~3 sd (the early updates start ~20 posterior sd from the prior and do
    not converge): the full-history fit is not a retuning of the same thing."""
    ref_mean, ref_sd, _, _, _ = _importance_sampling_reference()
    model, theta_true, contexts, costs = direct_data()
    prior_mean, prior_cov = theta_true + 0.3, 0.1 * torch.eye(10, dtype=torch.float64)
    f = run_backend("ngvi", model, prior_mean, prior_cov, contexts, costs, full_history=False)
    assert not f.history
    assert float(((f.mean - ref_mean) / ref_sd).abs().max()) > 1.0


# The UKF is a one-pass filter: every update fits the model by statistical linear regression
# on sigma points of the prediction and counts the fit's residual Lambda_t as extra
# observation noise. Measured (seed 0, against importance sampling): the paper's unweighted
# preset 1.25 sd at worst (0.74 on average), sd ratio 1.18-1.50; cubature 1.20 / 0.71,
# 1.17-1.49; with ``iterations=2`` (posterior linearisation) 1.08 / 0.45, 1.09-1.31.
UKF_BOUNDS = {  # (worst mean error in sd, worst sd ratio): the measurements, rounded up
    (("preset", "unweighted"),): (1.3, 1.55),
    (("preset", "cubature"),): (1.25, 1.55),
    (("preset", "unweighted"), ("iterations", 2)): (1.15, 1.35),
}


def _ukf_with_residuals(options: dict):
    """The UKF run over the data set, and the residual of each update's first linearisation
    in units of sigma^2: sigma points of the prediction through the model, Var(h) -
    Cov(h, theta) P^-1 Cov(theta, h), computed in numpy from the filter's public state."""
    model, theta_true, contexts, costs = direct_data()
    prior_mean, prior_cov = theta_true + 0.3, 0.1 * torch.eye(10, dtype=torch.float64)
    f = inf.make_filter("ukf", model, prior_mean, prior_cov, **options)
    inflation = []
    for t in range(STEPS):
        points = f.sigma_points(f.mean, f.covariance)
        pred = model.predict(points, contexts[t])[:, 0].numpy()
        wm, wc = f._wm.numpy(), f._wc.numpy()
        dx = points.numpy() - f.mean.numpy()
        dy = pred - wm @ pred
        p_xy = dx.T @ (wc * dy)
        var_h = float((wc * dy) @ dy)
        explained = float(p_xy @ np.linalg.solve(f.covariance.numpy(), p_xy))
        inflation.append((var_h - explained) / SIGMA**2)
        f.update(costs[t], contexts[t])
    return f, inflation


@pytest.mark.parametrize("options", list(UKF_BOUNDS), ids=lambda o: "-".join(
    f"{k}={v}" for k, v in o))
def test_ukf_error_is_bounded_and_explained(options):
    """The UKF misses the Gaussian target; this asserts its measured bound and computes the
    reason: the linearisation residual it adds as noise, summed over the updates, is of the
    order of the cost noise itself early on, so the posterior is too wide and its mean lags,
    while the exact posterior's best Gaussian (its Laplace fit, in ngvi above) is within
    0.25 sd. A UKF whose residuals vanished would be the Kalman filter's update (exact)."""
    ref_mean, ref_sd, _, _, _ = _importance_sampling_reference()
    f, inflation = _ukf_with_residuals(dict(options))
    worst_mean, worst_sd = UKF_BOUNDS[options]
    z = ((f.mean - ref_mean) / ref_sd).abs()
    sd_ratio = f.covariance.diagonal().sqrt() / ref_sd
    assert float(z.max()) < worst_mean and float(sd_ratio.max()) < worst_sd
    assert float(z.max()) > GAUSSIAN_MEAN_SD or float((sd_ratio - 1).abs().max()) > \
        GAUSSIAN_SD_RATIO  # still a miss: when this fails the UKF has met the target
    # The reason: the early updates' residual is hundreds of times the cost noise (measured,
    # unweighted: ~3200 sigma^2 on the first update from the broad prior, ~410 on average
    # over the first 10, ~0.002 over the last 20), so the UKF keeps a small part of what
    # those observations say, and the later, well-linearised updates cannot make it up.
    assert np.mean(inflation[:10]) > 100.0 and np.mean(inflation[-20:]) < 0.01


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
@pytest.mark.parametrize("name", ["pf", *GAUSSIAN_BACKENDS])
def test_direct_backend_matches_nuts(name):
    ref_mean, ref_sd, nuts_ess = _nuts_reference()
    f = _run_reference_backend(name)
    if name == "pf":
        _assert_matches_to_monte_carlo_error(name, f, ref_mean, ref_sd, nuts_ess)
    else:
        _, _, _, mode, _ = _importance_sampling_reference()
        _assert_gaussian_fit(name, f, ref_mean, ref_sd, nuts_ess, mode)


def _print_errors() -> None:
    """The numbers docs/inference.md quotes: ``python -m tests.inference.test_direct_problem``
    prints each backend's worst and average error of the mean (reference sd) and its sd ratio
    range against the importance-sampling reference of the tests above."""
    ref_mean, ref_sd, ess, mode, _ = _importance_sampling_reference()
    print(f"importance sampling: ESS {ess:.0f} of {IS_DRAWS}; "
          f"|mode - mean| / sd at most {float(((mode - ref_mean) / ref_sd).abs().max()):.3f}")
    model, theta_true, contexts, costs = direct_data()
    prior_mean, prior_cov = theta_true + 0.3, 0.1 * torch.eye(10, dtype=torch.float64)
    runs = [("pf", {"num_particles": PF_PARTICLES}), ("ngvi", {}), ("svi", {}),
            ("ngvi", {"full_history": False}), ("ukf", {"preset": "unweighted"}),
            ("ukf", {"preset": "cubature"}), ("ukf", {"preset": "standard"}),
            ("ukf", {"preset": "unweighted", "iterations": 2})]
    for name, options in runs:
        f = run_backend(name, model, prior_mean, prior_cov, contexts, costs, **options)
        z = ((f.mean - ref_mean) / ref_sd).abs()
        ratio = f.covariance.diagonal().sqrt() / ref_sd
        extra = f", ESS {float(f.effective_sample_size):.0f}" if name == "pf" else ""
        print(f"{name:<5} {str(options):<45} mean error {float(z.max()):.3f} at worst, "
              f"{float(z.mean()):.3f} on average; sd ratio {float(ratio.min()):.3f}-"
              f"{float(ratio.max()):.3f}{extra}")


    _, inflation = _ukf_with_residuals({"preset": "unweighted"})
    print(f"ukf unweighted, linearisation residual / sigma^2: first update {inflation[0]:.0f}, "
          f"first 10 on average {np.mean(inflation[:10]):.0f}, last 20 on average "
          f"{np.mean(inflation[-20:]):.4f}")


if __name__ == "__main__":
    _print_errors()
