"""Linear-Gaussian agreement with the exact (Kalman) posterior. Seeds, sizes, tolerances fixed."""

from __future__ import annotations

import bcr_torch.inference as inf
import numpy as np
import pytest
import torch

from tests.inference.helpers import (
    assert_matches_reference,
    information_form_posterior,
    random_linear_problem,
    textbook_kalman,
)

RUNS = 8


def _run(name, d, k, steps, noise, drift=False, **options):
    model, z, y = random_linear_problem(d, k, steps, (RUNS,), noise=noise, seed=1)
    make = lambda n, **o: inf.make_filter(  # noqa: E731
        n,
        model,
        torch.zeros(d, dtype=torch.float64),
        torch.eye(d, dtype=torch.float64),
        drift=inf.RobbinsMonroDrift(1e-4 * torch.eye(d, dtype=torch.float64)) if drift else None,
        batch_shape=(RUNS,),
        **o,
    )
    exact, approx = make("kalman"), make(name, **options)
    for t in range(steps):
        exact.update(y[t], z[t])
        approx.update(y[t], z[t])
    return exact, approx


@pytest.mark.parametrize("d,k", [(3, 1), (24, 4)])
@pytest.mark.parametrize("drift", [False, True])
def test_the_kalman_reference_is_the_closed_form_posterior(d, k, drift):
    """The ``exact`` filter every backend below is held to, against numpy: the information
    form from all 300 observations at once (no drift) or a textbook Kalman loop with the same
    Robbins-Monro drift (Omega_0 = 1e-4 I, alpha = 0.05). Round-off only: 1e-8 sd / 1e-8."""
    exact, _ = _run("kalman", d, k, 300, 0.5, drift=drift)
    model, z, y = random_linear_problem(d, k, 300, (RUNS,), noise=0.5, seed=1)
    args = (z.reshape(300, RUNS, k, d).numpy(), y.numpy(), 0.25 * np.eye(k), np.zeros(d),
            np.eye(d))
    if drift:
        mean, cov = textbook_kalman(*args, drift_cov=1e-4 * np.eye(d), rm_alpha=0.05)
    else:
        mean, cov = information_form_posterior(*args)
    assert_matches_reference(exact.mean.numpy(), exact.covariance.numpy(), mean, cov, 1e-8)


@pytest.mark.parametrize("d,k", [(3, 1), (24, 4)])
@pytest.mark.parametrize("preset", ["unweighted", "cubature"])
@pytest.mark.parametrize("drift", [False, True])
@pytest.mark.parametrize("iterations", [1, 3])
def test_ukf_equals_kalman(d, k, preset, drift, iterations):
    # The iterated (posterior-linearisation) update too: on a linear model every statistical
    # linear regression recovers H exactly with zero residual, whatever the sigma points.
    exact, ukf = _run("ukf", d, k, 300, 0.5, drift=drift, preset=preset, iterations=iterations)
    assert torch.allclose(ukf.mean, exact.mean, atol=1e-8, rtol=0)
    assert torch.allclose(ukf.covariance, exact.covariance, atol=1e-8, rtol=0)


def test_ukf_standard_preset_equals_kalman_loosely():
    # alpha = 1e-3 puts weight ~ -1e6 on the centre point: round-off grows accordingly.
    exact, ukf = _run("ukf", 3, 1, 300, 0.5, preset="standard")
    assert torch.allclose(ukf.mean, exact.mean, atol=1e-6, rtol=0)


@pytest.mark.parametrize("d,k", [(3, 1), (24, 4)])
@pytest.mark.parametrize("drift", [False, True])
def test_natural_gradient_filter_matches_kalman(d, k, drift):
    # One natural-gradient step with rho = 1 and antithetic draws is exact on a linear model.
    exact, ngvi = _run("ngvi", d, k, 300, 0.5, drift=drift, num_steps=1)
    assert torch.allclose(ngvi.mean, exact.mean, atol=1e-8, rtol=0)
    assert torch.allclose(ngvi.covariance, exact.covariance, atol=1e-8, rtol=0)


@pytest.mark.parametrize("name,expectation", [("ngvi", "mean"), ("ngvi", "samples"),
                                              ("svi", "mean")])
def test_one_gauss_newton_step_where_it_is_exact_else_all_of_them(name, expectation,
                                                                  monkeypatch):
    """On a linear model with full steps the natural-gradient filter (and SVI's start) takes
    one step of its three, and lands on the closed-form (Kalman) posterior to round-off;
    damped steps, or a model that declares no quadratic log-likelihood (the same linear
    observation written as a function), take all three."""
    from bcr_torch.inference.ngvi import NaturalGradientFilter

    calls = []
    grad = NaturalGradientFilter._log_joint_grad
    monkeypatch.setattr(NaturalGradientFilter, "_log_joint_grad",
                        lambda self, *a: calls.append(1) or grad(self, *a))
    steps = {"ngvi": "num_steps", "svi": "init_steps"}[name]
    exact, approx = _run(name, 3, 1, 5, 0.5, **{steps: 3}, expectation=expectation)
    assert len(calls) == 5
    if name == "ngvi":
        assert torch.allclose(approx.mean, exact.mean, atol=1e-8, rtol=0)
        assert torch.allclose(approx.covariance, exact.covariance, atol=1e-8, rtol=0)
    calls.clear()
    _run(name, 3, 1, 5, 0.5, **{steps: 3}, step_size=0.7, expectation=expectation)
    assert len(calls) == 15
    calls.clear()
    model, z, y = random_linear_problem(3, 1, 5, (RUNS,), noise=0.5, seed=1)
    as_function = inf.FunctionObservation(model.predict, 0.25 * torch.eye(1, dtype=torch.float64),
                                          param_dim=3, obs_dim=1, context_dim=3)
    f = inf.make_filter(name, as_function, torch.zeros(3, dtype=torch.float64),
                        torch.eye(3, dtype=torch.float64), batch_shape=(RUNS,), **{steps: 3},
                        expectation=expectation)
    for t in range(5):
        f.update(y[t], z[t])
    assert len(calls) == 15


@pytest.mark.parametrize("drift", [False, True])
def test_pyro_svi_stays_close_to_kalman(drift):
    """Pyro SVI (TraceMeanField_ELBO, Adam) after a Gauss-Newton start: on a linear model the
    start is exact and the ELBO steps add Monte Carlo noise (measured: mean error ~0.05 sd
    after 100 updates). Seeded, 8 runs."""
    exact, svi = _run("svi", 3, 1, 100, 0.5, drift=drift)
    sd = exact.covariance.diagonal(dim1=-2, dim2=-1).sqrt()
    assert float(((svi.mean - exact.mean).abs() / sd).mean()) < 0.15
    ratio = svi.covariance.diagonal(dim1=-2, dim2=-1).sqrt() / sd
    assert bool(((ratio - 1).abs() < 0.2).all())


def test_pyro_svi_leaves_the_users_param_store_and_rng_alone():
    import pyro

    pyro.get_param_store().clear()
    pyro.param("users_own", torch.ones(2))
    torch.manual_seed(123)
    expected_next = torch.rand(1)
    torch.manual_seed(123)
    _run("svi", 3, 1, 3, 0.5)
    assert torch.equal(torch.rand(1), expected_next)  # the global stream was not consumed
    assert set(pyro.get_param_store().keys()) == {"users_own"}
    pyro.get_param_store().clear()


def test_natural_gradient_filter_with_damped_steps_stays_close():
    exact, svi = _run("ngvi", 3, 1, 300, 0.5, num_steps=3, step_size=0.7)
    sd = exact.covariance.diagonal(dim1=-2, dim2=-1).sqrt()
    assert ((svi.mean - exact.mean).abs() / sd).max() < 0.05
    ratio = svi.covariance.diagonal(dim1=-2, dim2=-1) / sd**2
    assert bool(((ratio - 1).abs() < 0.05).all())


def _assert_within_monte_carlo_error(exact, pf):
    """The particle filter against the exact posterior, per run, to 4 Monte Carlo standard
    errors of a weighted cloud with effective sample size e (the filter's own, at the end):
    the mean of each coordinate has s.e. sd / sqrt(e), a variance the relative s.e.
    sqrt(2 / e). Every coordinate of every run must be inside."""
    sd = exact.covariance.diagonal(dim1=-2, dim2=-1).sqrt()
    ess = pf.effective_sample_size[..., None]
    z_score = (pf.mean - exact.mean).abs() / sd
    assert bool((z_score < 4 / ess.sqrt()).all()), float((z_score * ess.sqrt() / 4).max())
    var_ratio = pf.covariance.diagonal(dim1=-2, dim2=-1) / sd**2
    bound = 4 * (2 / ess).sqrt()
    assert bool(((var_ratio - 1).abs() < bound).all()), float(((var_ratio - 1).abs() / bound).max())


def test_particle_filter_matches_kalman_d3():
    exact, pf = _run("pf", 3, 1, 300, 0.5, num_particles=2000, seed=3)
    _assert_within_monte_carlo_error(exact, pf)
    rel = torch.linalg.matrix_norm(pf.covariance - exact.covariance) / torch.linalg.matrix_norm(
        exact.covariance
    )
    assert float(rel.mean()) < 0.2


def test_particle_filter_matches_kalman_d24():
    # Tempering + resample-move with exact (sufficient-statistic) MH moves, 1000 particles.
    exact, pf = _run("pf", 24, 4, 300, 1.0, num_particles=1000)
    assert isinstance(pf.move, inf.ExactGaussianMH)
    _assert_within_monte_carlo_error(exact, pf)
    # Whole matrix: the Monte Carlo floor of a 24-d sample covariance with ESS ~ 700 is
    # ~ sqrt(d / ESS) ~ 0.19 in relative Frobenius norm; measured 0.16-0.22.
    rel = torch.linalg.matrix_norm(pf.covariance - exact.covariance) / torch.linalg.matrix_norm(
        exact.covariance
    )
    assert float(rel.max()) < 0.3


@pytest.mark.parametrize("drift", ["random_walk", "robbins_monro"])
def test_particle_filter_with_drift_matches_kalman_d24(drift):
    """Locally optimal proposal plus tempered resample-move, d = 24, under a drift. Seeded,
    8 runs x 150 steps, 1000 particles. Random walk (the same Omega for both filters):
    measured mean error 0.038 sd. Robbins-Monro: the PF adapts Omega on the exact change of
    the posterior mean its sufficient statistics carry, the Kalman filter's own K nu, so
    both adapt the same Omega and only the cloud's Monte Carlo error remains (measured
    0.040 sd; 0.15 when the PF adapted on its cloud's innovations)."""
    model, z, y = random_linear_problem(24, 4, 150, (RUNS,), noise=1.0, seed=1)
    eye = torch.eye(24, dtype=torch.float64)
    make_drift = {"random_walk": lambda: inf.RandomWalkDrift(1e-4 * eye),
                  "robbins_monro": lambda: inf.RobbinsMonroDrift(1e-4 * eye)}[drift]
    filters = [inf.make_filter(name, model, torch.zeros(24, dtype=torch.float64), eye,
                               drift=make_drift(), batch_shape=(RUNS,), **options)
               for name, options in (("kalman", {}), ("pf", {"num_particles": 1000}))]
    for t in range(150):
        for f in filters:
            f.update(y[t], z[t])
    exact, pf = filters
    assert pf.proposal == "locally-optimal"
    sd = exact.covariance.diagonal(dim1=-2, dim2=-1).sqrt()
    z_score = (pf.mean - exact.mean).abs() / sd
    ratio = pf.covariance.diagonal(dim1=-2, dim2=-1).sqrt() / sd
    assert float(z_score.mean()) < 0.1
    assert abs(float(ratio.mean()) - 1) < 0.1
    assert int(pf.resample_count.min()) > 0  # the early, informative steps resampled
    assert pf.effective_sample_size.shape == (RUNS,)


def _long_kalman_run(steps, drift_var):
    """4 runs, d = 3, k = 1, noise sd 0.1: the Kalman filter and the independent numpy
    reference (information form without drift, the textbook Kalman loop with it)."""
    model, z, y = random_linear_problem(3, 1, steps, (4,), noise=0.1, seed=2)
    eye = torch.eye(3, dtype=torch.float64)
    drift = inf.RandomWalkDrift(drift_var * eye) if drift_var else None
    f = inf.KalmanFilter(model, torch.zeros(3, dtype=torch.float64), eye, drift=drift,
                         batch_shape=(4,))
    for t in range(steps):
        f.update(y[t], z[t])
    h = z.reshape(steps, 4, 1, 3).numpy()  # H(z) = z.view(k, d), written out here
    args = (h, y.numpy(), 0.01 * np.eye(1), np.zeros(3), np.eye(3))
    if drift_var:
        ref_mean, ref_cov = textbook_kalman(*args, drift_cov=drift_var * np.eye(3))
    else:
        ref_mean, ref_cov = information_form_posterior(*args)
    return f, ref_mean, ref_cov


def _assert_matches_reference(f, ref_mean, ref_cov):
    """The two computations differ by round-off only: mean within 1e-6 posterior sd and the
    covariance within 1e-6 relative (Frobenius). A modelling slip (drift applied at the
    wrong time, a dropped term) is orders of magnitude larger: the 1e-8 drift alone is ~1%
    of the posterior variance after 10^4 steps. PSD is checked on the filter's own matrix."""
    sd = np.sqrt(np.diagonal(ref_cov, axis1=-2, axis2=-1))
    assert float(np.abs((f.mean.numpy() - ref_mean) / sd).max()) < 1e-6
    rel = np.linalg.norm(f.covariance.numpy() - ref_cov, axis=(-2, -1)) / np.linalg.norm(
        ref_cov, axis=(-2, -1))
    assert float(rel.max()) < 1e-6
    assert bool((torch.linalg.eigvalsh(f.covariance) > 0).all())


@pytest.mark.parametrize("drift_var", [0.0, 1e-8], ids=["static", "random_walk"])
def test_kalman_long_run_matches_the_closed_form_posterior(drift_var):
    f, ref_mean, ref_cov = _long_kalman_run(10_000, drift_var)
    _assert_matches_reference(f, ref_mean, ref_cov)


@pytest.mark.slow  # ~40 s on the shared 2-core machine (10^5 Python-level updates)
def test_kalman_1e5_steps_matches_the_information_form_posterior():
    f, ref_mean, ref_cov = _long_kalman_run(100_000, 0.0)
    _assert_matches_reference(f, ref_mean, ref_cov)


def test_linearized_proposal_is_exact_on_a_linear_model_seen_as_nonlinear():
    """A linear model wrapped as a FunctionObservation: the PF cannot know it is linear, so it
    linearises (at the cloud mean, which is exact here) and moves by conditional MH; it must
    match the Kalman filter. Seeded, 8 runs x 100 steps, d = 6, 2000 particles, random-walk
    drift; measured mean error 0.056 sd, sd ratio 0.99."""
    d, k, steps = 6, 2, 100
    model, z, y = random_linear_problem(d, k, steps, (RUNS,), noise=0.5, seed=1)

    def predict(theta, context):  # theta (*b, [P,] d), context (*b, [1,] c)
        h = model.matrix(context)
        return (h @ theta.unsqueeze(-1)).squeeze(-1)

    wrapped = inf.FunctionObservation(predict, model.noise_cov, d, k)
    eye = torch.eye(d, dtype=torch.float64)
    zero = torch.zeros(d, dtype=torch.float64)
    exact = inf.KalmanFilter(model, zero, eye, inf.RandomWalkDrift(1e-3 * eye), (RUNS,))
    pf = inf.ParticleFilter(wrapped, zero, eye, inf.RandomWalkDrift(1e-3 * eye), (RUNS,),
                            num_particles=2000, proposal="linearized")
    assert pf.proposal == "linearized" and isinstance(pf.move, inf.LiuWest)
    for t in range(steps):
        exact.update(y[t], z[t])
        pf.update(y[t], z[t])
    sd = exact.covariance.diagonal(dim1=-2, dim2=-1).sqrt()
    assert float(((pf.mean - exact.mean).abs() / sd).mean()) < 0.15
    ratio = pf.covariance.diagonal(dim1=-2, dim2=-1).sqrt() / sd
    assert abs(float(ratio.mean()) - 1) < 0.1
    assert int(pf.last_stages.max()) == 0  # late updates take the adapted step


def test_particle_filter_adapts_the_robbins_monro_drift_as_the_kalman_filter():
    """Under a quadratic likelihood the PF's drift adapts on the exact change of the posterior
    mean (its sufficient statistics), so its Omega is the Kalman filter's to round-off: the
    cloud's Monte Carlo error never feeds back into the drift."""
    model, z, y = random_linear_problem(24, 4, 40, (RUNS,), noise=1.0, seed=2)
    eye = torch.eye(24, dtype=torch.float64)
    filters = [inf.make_filter(name, model, torch.zeros(24, dtype=torch.float64), eye,
                               drift=inf.RobbinsMonroDrift(1e-4 * eye), batch_shape=(RUNS,),
                               **options)
               for name, options in (("kalman", {}), ("pf", {"num_particles": 200}))]
    for t in range(40):
        for f in filters:
            f.update(y[t], z[t])
    exact, pf = filters
    omega_kalman, omega_pf = exact._state["drift_cov"], pf._state["drift_cov"]
    scale = omega_kalman.abs().amax(dim=(-2, -1), keepdim=True)
    assert float(((omega_pf - omega_kalman).abs() / scale).max()) < 1e-8
