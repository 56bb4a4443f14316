"""Kernels of the particle filter: the counting systematic resampler and the whitened MH move."""

from __future__ import annotations

import bcr_torch.inference as inf
import pytest
import torch
from bcr_torch.inference.particle import _log_ess, systematic_resample


def _searchsorted_reference(weights, uniform):
    num = weights.shape[-1]
    cdf = torch.cumsum(weights, dim=-1)
    cdf[..., -1] = 1.0
    positions = (uniform + torch.arange(num, dtype=weights.dtype)) / num
    return torch.searchsorted(cdf, positions).clamp_(max=num - 1)


@pytest.mark.parametrize("scale", [0.0, 1.0, 5.0, 30.0])
def test_systematic_resample_matches_search_and_counts(scale):
    gen = torch.Generator().manual_seed(4)
    runs, num = 50, 257
    weights = torch.softmax(scale * torch.randn(runs, num, generator=gen, dtype=torch.float64), -1)
    uniform = torch.rand(runs, 1, generator=gen, dtype=torch.float64)
    uniform[0] = 0.0
    index = systematic_resample(weights, uniform)
    assert index.shape == (runs, num) and index.dtype == torch.int64
    assert int(index.min()) >= 0 and int(index.max()) <= num - 1
    assert bool((index.diff(dim=-1) >= 0).all())
    assert torch.equal(index, _searchsorted_reference(weights, uniform))
    # Systematic resampling: each particle is copied floor(P w) or ceil(P w) times (up to
    # round-off in the CDF when P w is an integer).
    copies = torch.zeros(runs, num, dtype=torch.int64).scatter_add_(
        -1, index, torch.ones_like(index)
    )
    expected = weights * num
    assert bool((copies >= (expected - 1e-9).floor()).all())
    assert bool((copies <= (expected + 1e-9).ceil()).all())


def test_systematic_resample_one_heavy_particle_and_batch_shapes():
    weights = torch.zeros(2, 3, 10, dtype=torch.float64)
    weights[..., 7] = 1.0
    index = systematic_resample(weights, torch.full((2, 3, 1), 0.999, dtype=torch.float64))
    assert index.shape == (2, 3, 10)
    assert bool((index == 7).all())
    single = systematic_resample(torch.full((4,), 0.25, dtype=torch.float64),
                                 torch.tensor([0.5], dtype=torch.float64))
    assert single.tolist() == [0, 1, 2, 3]


def test_log_ess_matches_two_logsumexps():
    gen = torch.Generator().manual_seed(5)
    log_w = torch.log_softmax(3 * torch.randn(6, 500, generator=gen, dtype=torch.float64), -1)
    log_lik = 1e4 * torch.randn(6, 500, generator=gen, dtype=torch.float64)
    for power in (1e-12, 1e-4, 1.0):
        p = torch.full((6,), power, dtype=torch.float64)
        a = log_w + power * log_lik
        ref = 2 * torch.logsumexp(a, -1) - torch.logsumexp(2 * a, -1)
        assert torch.allclose(_log_ess(log_w, log_lik, p), ref, atol=1e-10, rtol=0)


def test_mh_move_leaves_a_gaussian_target_invariant():
    # Start the cloud exactly at the target N(m, S) (drawn), run the move with a deliberately
    # mis-fitted proposal: the moved cloud must still have the target's moments.
    d, runs, num = 4, 200, 2000
    gen = torch.Generator().manual_seed(6)
    root = torch.randn(d, d, generator=gen, dtype=torch.float64)
    cov = root @ root.T + 0.5 * torch.eye(d, dtype=torch.float64)
    prec = torch.linalg.inv(cov)
    centre = torch.randn(d, generator=gen, dtype=torch.float64)
    model, _, _ = _linear_model(d)
    f = inf.ParticleFilter(model, torch.zeros(d, dtype=torch.float64),
                           torch.eye(d, dtype=torch.float64), batch_shape=(runs,),
                           num_particles=num, seed=7)
    draws = centre + torch.randn(runs, num, d, generator=gen, dtype=torch.float64) @ (
        torch.linalg.cholesky(cov).T
    )
    zeros = torch.zeros(runs, d, dtype=torch.float64)
    target = inf.GaussianTarget(prec.expand(runs, d, d), (prec @ centre).expand(runs, d),
                                torch.zeros(runs, d, d, dtype=torch.float64), zeros)
    proposal_mean = (centre + 0.3).expand(runs, d)
    proposal_tril = torch.linalg.cholesky(1.5 * cov).expand(runs, d, d)
    assert isinstance(f.move, inf.ExactGaussianMH)
    moved = f.move(draws, proposal_mean, proposal_tril, target,
                   torch.ones(runs, dtype=torch.float64), torch.Generator().manual_seed(8))
    assert bool((moved != draws).any(-1).float().mean() > 0.3)  # it does move
    flat = moved.reshape(-1, d)
    sd = cov.diagonal().sqrt()
    se = sd / (runs * num) ** 0.5
    assert bool(((flat.mean(0) - centre).abs() < 6 * se).all())
    assert torch.allclose(torch.cov(flat.T), cov, rtol=0.03, atol=0.03 * float(sd.max() ** 2))


def test_the_mh_move_writes_into_out_the_numbers_it_returns_otherwise():
    """``out=`` (the filter passes its own resampled copy, the input itself) changes where the
    result goes, not what it is: the same draws give bit-identical particles, written into
    the input, and no cloud-sized tensor of the caller's is left changed without ``out``."""
    d, runs, num = 5, 7, 300
    gen = torch.Generator().manual_seed(9)
    root = torch.randn(d, d, generator=gen, dtype=torch.float64)
    prec = root @ root.T + torch.eye(d, dtype=torch.float64)
    zeros = torch.zeros(runs, d, dtype=torch.float64)
    target = inf.GaussianTarget(prec.expand(runs, d, d), torch.ones(runs, d, dtype=torch.float64),
                                torch.zeros(runs, d, d, dtype=torch.float64), zeros)
    cloud = torch.randn(runs, num, d, generator=gen, dtype=torch.float64)
    tril = torch.eye(d, dtype=torch.float64).expand(runs, d, d)
    power = torch.ones(runs, dtype=torch.float64)
    move = inf.ExactGaussianMH(2)
    assert move.writes_out and not inf.LiuWest().writes_out
    given = cloud.clone()
    plain = move(given, zeros, tril, target, power, torch.Generator().manual_seed(3))
    assert torch.equal(given, cloud) and plain is not given  # without out: input untouched
    into = cloud.clone()
    written = move(into, zeros, tril, target, power, torch.Generator().manual_seed(3), out=into)
    assert written is into and torch.equal(into, plain)
    assert bool((plain != cloud).any(-1).float().mean() > 0.3)  # it did move particles


def _linear_model(d):
    from tests.inference.helpers import random_linear_problem

    return random_linear_problem(d, 1, 1, (), seed=0)


def test_liu_west_move_keeps_the_clouds_mean_and_covariance():
    """Moment preservation (Liu & West 2001): after resampling a weighted cloud and the
    shrink-and-jitter move, mean and covariance equal the weighted ones before (up to Monte
    Carlo error). Seeded, 400 runs x 2000 particles, d = 5."""
    d, runs, num = 5, 400, 2000
    gen = torch.Generator().manual_seed(9)
    root = torch.randn(d, d, generator=gen, dtype=torch.float64)
    cov = root @ root.T + 0.2 * torch.eye(d, dtype=torch.float64)
    mean = torch.randn(d, generator=gen, dtype=torch.float64)
    chosen = mean + torch.randn(runs, num, d, generator=gen, dtype=torch.float64) @ (
        torch.linalg.cholesky(cov).T)  # an equally weighted cloud with these moments
    move = inf.LiuWest(discount=0.8)
    moved = move(chosen, mean.expand(runs, d), torch.linalg.cholesky(cov).expand(runs, d, d),
                 None, None, torch.Generator().manual_seed(10))
    flat = moved.reshape(-1, d)
    sd = cov.diagonal().sqrt()
    assert bool(((flat.mean(0) - mean).abs() < 6 * sd / (runs * num) ** 0.5).all())
    assert torch.allclose(torch.cov(flat.T), cov, rtol=0.03, atol=0.03 * float(sd.max() ** 2))
    assert not torch.equal(moved, chosen)  # it jittered: the particles are distinct again
    assert float((moved - chosen).norm()) > 0


def test_moves_are_objects_and_names_map_to_them():
    model, _, _ = _linear_model(3)
    zero, eye = torch.zeros(3, dtype=torch.float64), torch.eye(3, dtype=torch.float64)
    assert isinstance(inf.ParticleFilter(model, zero, eye).move, inf.ExactGaussianMH)
    assert isinstance(inf.ParticleFilter(model, zero, eye, move="liu-west").move, inf.LiuWest)
    custom = inf.LiuWest(0.9)
    assert inf.ParticleFilter(model, zero, eye, move=custom).move is custom
    with pytest.raises(inf.InferenceInputError, match="move: expected 'auto'"):
        inf.ParticleFilter(model, zero, eye, move="jiggle")


def test_one_locally_optimal_step_has_the_closed_form_moments_and_weights():
    """From particles theta_i, one update under a random-walk drift Omega: every particle is
    drawn from N(theta + K (y - H theta), Omega - K S K^T) and weighted by N(y; H theta, S),
    S = H Omega H^T + R, K = Omega H^T S^-1 (closed form, numpy). Seeded; 4 runs x 20000
    particles; moments within 5 standard errors / 3%, weights to round-off."""
    import numpy as np

    d, k, runs, num = 3, 2, 4, 20000
    model, contexts, observations = _linear_model_k(d, k)
    omega = 0.2 * torch.eye(d, dtype=torch.float64) + 0.05
    f = inf.ParticleFilter(model, torch.zeros(d, dtype=torch.float64),
                           torch.eye(d, dtype=torch.float64), inf.RandomWalkDrift(omega),
                           (runs,), num_particles=num, seed=3)
    assert f.proposal == "locally-optimal"
    state = f.state_dict()
    theta0 = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
    spread = 0.05 * torch.randn(runs, num, d, generator=torch.Generator().manual_seed(4),
                                dtype=torch.float64)
    state["state"]["particles"] = theta0 + spread
    f.load_state_dict(state)
    before = f.particles.clone()
    y, z = observations[0].expand(runs, k), contexts[0].expand(runs, -1)
    f.update(y, z)
    H = model.matrix(z)[0].numpy()
    R = model.noise_cov.numpy()
    Om = omega.numpy()
    S = H @ Om @ H.T + R
    K = Om @ H.T @ np.linalg.inv(S)
    Sigma = Om - K @ S @ K.T
    # Weights: N(y; H theta_i, S), normalised.
    resid = y[0].numpy() - before[0].numpy() @ H.T
    logw = -0.5 * np.einsum("pi,ij,pj->p", resid, np.linalg.inv(S), resid)
    logw -= logw.max()
    w = np.exp(logw) / np.exp(logw).sum()
    assert np.allclose(f.weights[0].numpy(), w, rtol=1e-8, atol=1e-14)
    # Moments of the moved particles given where they came from: mean theta + K (y - H theta).
    centre = before.numpy() + (y.numpy()[:, None, :] - before.numpy() @ H.T) @ K.T
    noise = (f.particles.numpy() - centre).reshape(-1, d)
    se = np.sqrt(np.diag(Sigma) / noise.shape[0])
    assert (np.abs(noise.mean(0)) < 5 * se).all()
    assert np.allclose(np.cov(noise.T), Sigma, rtol=0.03, atol=0.03 * Sigma.diagonal().max())


def _linear_model_k(d, k):
    from tests.inference.helpers import random_linear_problem

    model, contexts, observations = random_linear_problem(d, k, 1, (), seed=5, noise=1.0)
    return model, contexts, observations


def test_the_particle_filter_takes_a_per_run_noise_covariance():
    """R of shape (*batch, k, k): each run is weighted by its own noise (as the Kalman
    filter is); measured against Kalman per run."""
    d, k, runs = 3, 1, 4
    from tests.inference.helpers import random_linear_problem

    base, z, y = random_linear_problem(d, k, 60, (runs,), seed=6, noise=0.5)
    noise = torch.tensor([0.1, 0.5, 1.0, 2.0], dtype=torch.float64)[:, None, None]
    model = inf.LinearObservation(base.matrix_fn, noise, d)
    eye, zero = torch.eye(d, dtype=torch.float64), torch.zeros(d, dtype=torch.float64)
    for drift in (None, inf.RandomWalkDrift(1e-3 * eye)):
        exact = inf.KalmanFilter(model, zero, eye, drift, (runs,))
        pf = inf.ParticleFilter(model, zero, eye, drift, (runs,), num_particles=2000)
        for t in range(60):
            exact.update(y[t], z[t])
            pf.update(y[t], z[t])
        sd = exact.covariance.diagonal(dim1=-2, dim2=-1).sqrt()
        assert float(((pf.mean - exact.mean).abs() / sd).mean()) < 0.2


def test_a_gross_outlier_is_rejected_and_flagged_for_its_run_only():
    from tests.inference.helpers import random_linear_problem

    d, k, runs = 4, 1, 3
    model, z, y = random_linear_problem(d, k, 20, (runs,), seed=7, noise=0.5)
    eye, zero = torch.eye(d, dtype=torch.float64), torch.zeros(d, dtype=torch.float64)
    pf = inf.ParticleFilter(model, zero, eye, inf.RandomWalkDrift(1e-3 * eye), (runs,),
                            num_particles=500)
    exact = inf.KalmanFilter(model, zero, eye, inf.RandomWalkDrift(1e-3 * eye), (runs,))
    for t in range(19):
        pf.update(y[t], z[t])
        exact.update(y[t], z[t])
    before = pf.state_dict()["state"]["particles"].clone()
    bad = y[19].clone()
    bad[1] = 1e6  # needs more than max_stages tempering stages
    pf.update(bad, z[19])
    assert pf.ok.tolist() == [True, False, True]
    assert torch.equal(pf.particles[1], before[1])  # the outlier's run kept its state


@pytest.mark.parametrize("drift", ["random-walk", "none"])
def test_an_update_never_writes_into_a_cloud_the_caller_holds(drift):
    """The step works in place on its own temporaries only: the particles, weights and
    statistics a caller took before an update (tempered, resampled and moved ones among
    them) keep their values. Seeded, 3 runs x 500 particles, 12 updates."""
    d, k, runs = 3, 2, 3
    model, contexts, observations = _linear_model_k(d, k)
    omega = inf.RandomWalkDrift(1e-3 * torch.eye(d, dtype=torch.float64)) \
        if drift == "random-walk" else None
    f = inf.ParticleFilter(model, torch.zeros(d, dtype=torch.float64),
                           torch.eye(d, dtype=torch.float64), omega, (runs,),
                           num_particles=500, seed=1)
    y, z = observations[0].expand(runs, k), contexts[0].expand(runs, -1)
    held = []
    for step in range(12):
        # The live tensors (state_dict would clone them), as a caller's f.particles is.
        assert f.particles is f._state["particles"]
        held.append({key: (value, value.clone()) for key, value in f._state.items()
                     if isinstance(value, torch.Tensor)})
        f.update(y + 0.1 * step, z)
    assert int(f.resample_count.sum()) > 0  # resample-move steps were taken
    for tensors in held:
        for key, (value, copy) in tensors.items():
            assert torch.equal(value, copy), key


@pytest.mark.parametrize("drift", ["robbins-monro", "random-walk"])
def test_scratch_buffers_kept_between_updates_change_no_number(drift):
    """The step's temporaries live in buffers kept from one update to the next: a filter that
    keeps them and one whose buffers are dropped before every update (each temporary fresh,
    as before they were kept) give bit-identical clouds, weights and statistics. Seeded,
    4 runs x 400 particles, 15 updates (resample-move steps among them)."""
    d, k, runs = 3, 2, 4
    model, contexts, observations = _linear_model_k(d, k)

    def make():
        omega = inf.RobbinsMonroDrift(1e-3 * torch.eye(d, dtype=torch.float64)) \
            if drift == "robbins-monro" else inf.RandomWalkDrift(
                1e-3 * torch.eye(d, dtype=torch.float64))
        return inf.ParticleFilter(model, torch.zeros(d, dtype=torch.float64),
                                  torch.eye(d, dtype=torch.float64), omega, (runs,),
                                  num_particles=400, seed=3)

    kept, fresh = make(), make()
    for step in range(15):
        y, z = observations[0].expand(runs, k) + 0.1 * step, contexts[0].expand(runs, -1)
        fresh._scratch.clear()
        fresh.move._workspace().clear()
        kept.update(y, z)
        fresh.update(y, z)
    assert int(kept.resample_count.sum()) > 0
    assert kept._scratch._buffers and kept.move._workspace()._buffers  # they were used
    for key, value in kept._state.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, fresh._state[key]), key


def test_a_workspace_reuses_its_buffer_grows_it_and_is_never_saved():
    import copy
    import pickle

    from bcr_torch.inference._workspace import Workspace

    w = Workspace()
    a = w.take("x", (2, 3), torch.float32)
    b = w.take("x", (3,), torch.float32)  # smaller: the same memory
    assert a.shape == (2, 3) and b.shape == (3,) and b.data_ptr() == a.data_ptr()
    c = w.take("x", (4, 4), torch.float32)  # larger: a new buffer
    assert c.shape == (4, 4) and c.is_contiguous()
    assert w.take("x", (2,), torch.float64).dtype == torch.float64  # another dtype: new
    assert w.take("y", (2,), torch.float64).data_ptr() != w.take("x", (2,), torch.float64) \
        .data_ptr()
    assert not pickle.loads(pickle.dumps(w))._buffers
    assert not copy.deepcopy(w)._buffers


def test_an_update_that_tempers_one_run_and_adapts_the_others_matches_kalman():
    """One run's observation is 100 noise sds off (its adapted step would leave too few
    particles, so it alone is tempered, on its own sub-batch, from the cloud it had), the
    others take the adapted step in the same update: every run's posterior mean and sds
    match the exact (Kalman) ones, and the cloud the caller held before the update is
    unchanged. Seeded, 4 runs x 2000 particles, 30 updates; measured errors 0.021-0.044
    posterior sd (7.2 for the outlier's run when it is tempered from its adapted cloud
    instead), tolerance 0.1; sd ratios 0.996-1.013."""
    from tests.inference.helpers import random_linear_problem

    d, k, runs = 4, 1, 4
    model, z, y = random_linear_problem(d, k, 30, (runs,), seed=7, noise=0.5)
    eye, zero = torch.eye(d, dtype=torch.float64), torch.zeros(d, dtype=torch.float64)
    pf = inf.ParticleFilter(model, zero, eye, inf.RandomWalkDrift(1e-2 * eye), (runs,),
                            num_particles=2000, seed=2)
    exact = inf.KalmanFilter(model, zero, eye, inf.RandomWalkDrift(1e-2 * eye), (runs,))
    for t in range(29):
        pf.update(y[t], z[t])
        exact.update(y[t], z[t])
    held, copy = pf.particles, pf.particles.clone()
    outlier = y[29].clone()
    outlier[1] += 50.0
    pf.update(outlier, z[29])
    exact.update(outlier, z[29])
    assert pf.ok.all()
    assert int(pf.last_stages[1]) > 1 and pf.last_stages[[0, 2, 3]].tolist() == [0, 0, 0]
    sd = exact.covariance.diagonal(dim1=-2, dim2=-1).sqrt()
    error = ((pf.mean - exact.mean).abs() / sd).mean(-1)
    assert bool((error < 0.1).all()), error
    ratio = (pf.covariance.diagonal(dim1=-2, dim2=-1).sqrt() / sd).mean(-1)
    assert bool(((ratio > 0.9) & (ratio < 1.1)).all()), ratio
    assert torch.equal(held, copy)


def test_a_model_with_its_own_likelihood_and_per_run_noise_tempers_over_the_whole_batch():
    """A model that overrides ``observe`` (its likelihood goes through its Pyro trace) and holds
    a per-run noise covariance: a mixed update (one run tempered, the others adapted) cannot
    hand its likelihood a sub-batch of runs, so its stages run over the whole batch; every run
    is updated and matches the exact (Kalman) posterior of the default model. Seeded, 4 runs
    x 2000 particles, 20 updates, the last with one run 40 noise sds off; tolerance 0.15
    posterior sd."""
    from tests.inference.helpers import random_linear_problem

    d, k, runs = 3, 2, 4
    base, z, y = random_linear_problem(d, k, 20, (runs,), seed=3, noise=0.5)
    noise = (0.25 * torch.linspace(0.5, 2.0, runs, dtype=torch.float64))[:, None, None] \
        * torch.eye(k, dtype=torch.float64)

    class OwnLikelihood(inf.LinearObservation):
        def observe(self, theta, context, observation=None):
            return super().observe(theta, context, observation)

    model = OwnLikelihood(base.matrix_fn, noise, d, k, k * d)
    eye, zero = torch.eye(d, dtype=torch.float64), torch.zeros(d, dtype=torch.float64)
    drift = inf.RandomWalkDrift(1e-2 * eye)
    pf = inf.ParticleFilter(model, zero, 4 * eye, drift, (runs,), num_particles=2000, seed=1)
    exact = inf.KalmanFilter(inf.LinearObservation(base.matrix_fn, noise, d, k, k * d), zero,
                             4 * eye, drift, (runs,))
    for t in range(19):
        pf.update(y[t], z[t])
        exact.update(y[t], z[t])
    outlier = y[19].clone()
    outlier[1] += 20.0
    pf.update(outlier, z[19])
    exact.update(outlier, z[19])
    assert pf.ok.all()
    assert int(pf.last_stages[1]) > 0 and pf.last_stages[[0, 2, 3]].tolist() == [0, 0, 0]
    sd = exact.covariance.diagonal(dim1=-2, dim2=-1).sqrt()
    error = ((pf.mean - exact.mean).abs() / sd).mean(-1)
    assert bool((error < 0.15).all()), error


def test_a_subclass_that_overrides_the_moves_call_is_not_passed_out():
    """``writes_out`` is read from the class that defines ``__call__``: a subclass of the exact
    MH move with its own ``__call__`` (the old signature) keeps working, and one that declares
    ``writes_out`` itself is passed the filter's copy."""
    from tests.inference.helpers import random_linear_problem

    d, k, runs = 3, 2, 4
    model, z, y = random_linear_problem(d, k, 6, (runs,), seed=3, noise=0.5)
    eye, zero = torch.eye(d, dtype=torch.float64), torch.zeros(d, dtype=torch.float64)
    seen = []

    class Counting(inf.ExactGaussianMH):
        def __call__(self, particles, mean, tril, target, power, generator):
            seen.append("plain")
            return super().__call__(particles, mean, tril, target, power, generator)

    class CountingInto(inf.ExactGaussianMH):
        writes_out = True

        def __call__(self, particles, mean, tril, target, power, generator, out=None):
            seen.append("out" if out is particles else "other")
            return super().__call__(particles, mean, tril, target, power, generator, out=out)

    for move in (Counting(2), CountingInto(2)):
        f = inf.ParticleFilter(model, zero, 4 * eye, inf.RandomWalkDrift(1e-2 * eye), (runs,),
                               num_particles=300, move=move)
        for t in range(6):
            f.update(y[t], z[t])
        assert f.ok.all()
    assert "plain" in seen and "out" in seen and "other" not in seen
