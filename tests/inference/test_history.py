"""The exact full-history posterior of a model with feature statistics (inference/history.py):
the direct cost model's features against the paper's formula, the statistics against the
summed log-likelihoods, the Gauss-Newton MAP against scipy, the history move's invariance, and
the protocol (shapes, masks, resume) of every backend that carries the statistics."""

from __future__ import annotations

import math

import bcr_torch.inference as inf
import numpy as np
import pytest
import scipy.optimize
import scipy.stats
import torch
from bcr_torch.inference import InferenceInputError
from bcr_torch.inference.history import HistoryTarget, gauss_newton_map, initial_history
from bcr_torch.inference.models import FunctionObservation, ObservationModel
from bcr_torch.inference.particle_moves import HistoryMH

from bcr_torch.systems.observation_models import direct_cost_observation_model

N, M, SIGMA = 2, 2, 0.3
HISTORY_BACKENDS = ["pf", "ngvi", "svi"]


def _factor_numpy(theta):
    """Upper m with exp diagonal from theta (row-major upper triangle), numpy."""
    k = N + M
    m = np.zeros((k, k))
    rows, cols = np.triu_indices(k)
    values = np.where(rows == cols, np.exp(theta), theta)
    m[rows, cols] = values
    return m


def _paper_prediction(theta, context):
    """c_hat = z^T M z - z'^T M z', z' = (x', -M22^-1 M21 x') (paper section 3.2), numpy."""
    m = _factor_numpy(theta)
    q = m.T @ m
    z, x_next = context[: N + M], context[N + M:]
    gain = np.linalg.solve(q[N:, N:], q[N:, :N])
    z_next = np.concatenate([x_next, -gain @ x_next])
    return z @ q @ z - z_next @ q @ z_next


def _data(steps=40, seed=0):
    gen = np.random.default_rng(seed)
    theta = 0.3 * gen.standard_normal(10)
    contexts = gen.standard_normal((steps, 2 * N + M))
    costs = np.array([_paper_prediction(theta, c) for c in contexts])
    costs = costs + SIGMA * gen.standard_normal(steps)
    return theta, contexts, costs


def test_features_reproduce_the_papers_prediction():
    model = direct_cost_observation_model(N, M, SIGMA)
    _, contexts, _ = _data()
    thetas = np.random.default_rng(1).standard_normal((5, 10))
    phi = model.features(torch.as_tensor(thetas))
    for i, theta in enumerate(thetas):
        for context in contexts[:5]:
            psi = model.feature_regressor(torch.as_tensor(context))
            assert float(psi @ phi[i]) == pytest.approx(_paper_prediction(theta, context),
                                                        abs=1e-10)


def test_closed_form_feature_jacobian_matches_finite_differences():
    model = direct_cost_observation_model(N, M, SIGMA)
    theta = torch.as_tensor(np.random.default_rng(2).standard_normal((3, 10)))
    phi, jac = model.feature_jacobian(theta)
    assert torch.allclose(phi, model.features(theta), atol=1e-12)
    eps = 1e-6
    for j in range(10):
        step = torch.zeros(10, dtype=torch.float64)
        step[j] = eps
        numeric = (model.features(theta + step) - model.features(theta - step)) / (2 * eps)
        assert torch.allclose(jac[..., j], numeric, atol=1e-7)
    # and the generic autograd default of the base class agrees to round-off
    assert torch.allclose(ObservationModel.feature_jacobian(model, theta)[1], jac, atol=1e-12)


def test_summed_statistics_are_the_history_log_likelihood():
    """-phi^T A phi / 2 + b^T phi with A, b summed over 40 observations equals the sum of
    scipy's normal log densities, up to a constant that cannot depend on theta."""
    model = direct_cost_observation_model(N, M, SIGMA)
    theta_true, contexts, costs = _data()
    a, b = model.feature_log_likelihood(torch.as_tensor(costs)[:, None],
                                        torch.as_tensor(contexts))
    a, b = a.sum(0), b.sum(0)
    differences = []
    for theta in [theta_true, theta_true + 0.05, theta_true - 0.1]:
        phi = model.features(torch.as_tensor(theta))
        quadratic = float(-0.5 * phi @ a @ phi + b @ phi)
        exact = sum(scipy.stats.norm.logpdf(c, _paper_prediction(theta, x), SIGMA)
                    for x, c in zip(contexts, costs, strict=True))
        differences.append(quadratic - exact)
    assert np.ptp(differences) < 1e-8


def _history_target(costs, contexts, prior_mean, prior_cov):
    model = direct_cost_observation_model(N, M, SIGMA)
    state = initial_history(model, prior_mean[None], prior_cov[None])
    a, b = model.feature_log_likelihood(torch.as_tensor(costs)[:, None],
                                        torch.as_tensor(contexts))
    return model, HistoryTarget.from_state(model, state, a.sum(0), b.sum(0))


def test_gauss_newton_map_is_scipys_map():
    theta_true, contexts, costs = _data()
    prior_mean, prior_cov = torch.zeros(10, dtype=torch.float64), torch.eye(10,
                                                                            dtype=torch.float64)
    _, target = _history_target(costs, contexts, prior_mean, prior_cov)
    found, _ = gauss_newton_map(target, torch.as_tensor(theta_true)[None] + 0.1, 100,
                                tolerance=1e-10)

    def negative_log_posterior(theta):
        log_lik = sum(scipy.stats.norm.logpdf(c, _paper_prediction(theta, x), SIGMA)
                      for x, c in zip(contexts, costs, strict=True))
        return -(log_lik - 0.5 * theta @ theta)

    reference = scipy.optimize.minimize(negative_log_posterior, theta_true + 0.1,
                                        method="BFGS", options={"gtol": 1e-9})
    assert np.allclose(found[0].numpy(), reference.x, atol=1e-5)


class _Quadratic(FunctionObservation):
    """y = theta_1 + noise, declared through features phi = theta (not as a linear model), so
    that its full-history posterior is a known Gaussian."""

    def __init__(self):
        super().__init__(lambda theta, context: theta[..., :1] * context[..., :1],
                         torch.full((1, 1), 0.25, dtype=torch.float64), 2, 1, 1)

    def features(self, theta):
        return theta

    def feature_log_likelihood(self, observation, context):
        h = torch.cat([context[..., :1], torch.zeros_like(context[..., :1])], -1)
        return 4.0 * h.unsqueeze(-1) * h.unsqueeze(-2), 4.0 * h * observation


def test_history_move_leaves_its_target_invariant():
    """Particles drawn from the exact (Gaussian) target, moved with a badly fitted proposal
    (shifted by 1 sd, 2x too wide): their mean and covariance stay the target's, to 4 Monte
    Carlo s.e. (20000 particles, seed 0)."""
    model = _Quadratic()
    prior_cov = torch.eye(2, dtype=torch.float64)
    state = initial_history(model, torch.zeros(1, 2, dtype=torch.float64), prior_cov[None])
    y, z = torch.tensor([[0.8]], dtype=torch.float64), torch.tensor([[1.0]], dtype=torch.float64)
    target = HistoryTarget.from_state(model, state, *model.feature_log_likelihood(y, z))
    precision = target.prior_precision[0] + target.lik_a[0]
    cov = torch.linalg.inv(precision)
    mean = cov @ (target.prior_linear[0] + target.lik_b[0])
    gen = torch.Generator().manual_seed(0)
    num = 20000
    tril = torch.linalg.cholesky(cov)
    draws = mean + torch.randn(num, 2, generator=gen, dtype=torch.float64) @ tril.T
    moved = HistoryMH(steps=3)(draws[None], (mean + tril @ torch.ones(2, dtype=torch.float64)
                                             )[None], 2.0 * tril[None], target,
                               torch.ones(1, dtype=torch.float64), gen)[0]
    sd = cov.diagonal().sqrt()
    assert float(((moved.mean(0) - mean) / sd).abs().max()) < 4 / math.sqrt(num)
    assert float((moved.std(0) / sd - 1).abs().max()) < 4 / math.sqrt(2 * num)
    assert float((moved != draws).any(-1).double().mean()) > 0.3  # it did move


def test_history_move_needs_a_static_feature_model():
    model = direct_cost_observation_model(N, M, SIGMA)
    drift = inf.RandomWalkDrift(1e-4 * torch.eye(10, dtype=torch.float64))
    args = (model, torch.zeros(10, dtype=torch.float64), torch.eye(10, dtype=torch.float64))
    with pytest.raises(InferenceInputError, match="history-mh"):
        inf.make_filter("pf", *args, drift=drift, move="history-mh")
    assert not inf.make_filter("pf", *args, drift=drift).history
    assert inf.make_filter("pf", *args).history
    with pytest.raises(InferenceInputError, match="full_history"):
        inf.make_filter("ngvi", *args, full_history="yes")


SMALL = {"pf": {"num_particles": 64}, "ngvi": {}, "svi": {"num_steps": 2, "elbo_draws": 2}}


def _filter(name, batch):
    model = direct_cost_observation_model(N, M, SIGMA)
    return inf.make_filter(name, model, torch.zeros(10, dtype=torch.float64),
                           0.1 * torch.eye(10, dtype=torch.float64), batch_shape=batch,
                           **SMALL[name])


@pytest.mark.parametrize("name", HISTORY_BACKENDS)
@pytest.mark.parametrize("batch", [(3,), (2, 3)], ids=["batch(3)", "batch(2,3)"])
def test_history_backends_keep_the_protocol(name, batch):
    """Shapes, a masked run left untouched (statistics included), and an exact resume."""
    _, contexts, costs = _data(steps=8)
    context = torch.as_tensor(contexts).expand(*batch, 8, 6)
    cost = torch.as_tensor(costs)[:, None].expand(*batch, 8, 1)
    f = _filter(name, batch)
    mask = torch.ones(batch, dtype=torch.bool)
    mask.view(-1)[0] = False
    before = {k: v.clone() for k, v in f._state.items()}
    f.update(cost[..., 0, :], context[..., 0, :], mask=mask)
    for key, value in f._state.items():
        assert torch.equal(value.reshape(-1, *value.shape[len(batch):])[0],
                           before[key].reshape(-1, *value.shape[len(batch):])[0]), key
    assert f.mean.shape == (*batch, 10) and f.covariance.shape == (*batch, 10, 10)
    for t in range(1, 4):
        f.update(cost[..., t, :], context[..., t, :])
    saved = f.state_dict()
    copy = _filter(name, batch)
    copy.load_state_dict(saved)
    for t in range(4, 8):
        f.update(cost[..., t, :], context[..., t, :])
        copy.update(cost[..., t, :], context[..., t, :])
    assert torch.equal(f.mean, copy.mean) and bool(f.ok.all())
    assert torch.isfinite(f.mean).all()


def test_a_particle_whose_m22_is_singular_gets_nan_features_not_an_error():
    """A far-out particle (its m's lower diagonal underflows, so M22 is singular) must not
    stop the filter: its features and log density are NaN (no weight), the others finite."""
    model = direct_cost_observation_model(N, M, SIGMA)
    theta = torch.zeros(3, 10, dtype=torch.float64)
    diag = torch.tensor([0, 4, 7, 9])  # the diagonal's positions in the upper triangle
    theta[1, diag[2:]] = -800.0  # exp(-800) = 0: m22 = 0, M22 = m12^T m12 of rank <= n
    theta[1, 5:7] = 0.0
    phi = model.features(theta)
    assert torch.isnan(phi[1]).any() and torch.isfinite(phi[[0, 2]]).all()
    _, jac = model.feature_jacobian(theta)
    assert torch.isfinite(jac[[0, 2]]).all()


def test_a_move_object_for_the_other_target_is_refused_at_construction():
    model = direct_cost_observation_model(N, M, SIGMA)
    args = (model, torch.zeros(10, dtype=torch.float64), torch.eye(10, dtype=torch.float64))
    from bcr_torch.inference import ExactGaussianMH

    with pytest.raises(InferenceInputError, match="HistoryMH"):
        inf.make_filter("pf", *args, move=ExactGaussianMH())
    assert isinstance(inf.make_filter("pf", *args, move=HistoryMH()).move, HistoryMH)
