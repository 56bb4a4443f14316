"""Every inference backend drives the same controller; swapping is one argument."""

import pytest
import torch

from bcr_torch.controllers import BayesianControlRule, PosteriorSpec
from bcr_torch.running.simulate import simulate


def test_ukf_driven_bcr_reproduces_the_kalman_driven_run(scalar_task):
    kalman = simulate(scalar_task, BayesianControlRule(PosteriorSpec(backend="kalman")), 80, 5)
    ukf = simulate(scalar_task, BayesianControlRule(PosteriorSpec(backend="ukf")), 80, 5)
    assert torch.allclose(kalman.gain_first, ukf.gain_first, rtol=1e-6, atol=1e-8)
    assert torch.allclose(kalman.cost, ukf.cost, rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize("backend, options", [("pf", {"num_particles": 300}), ("svi", {}),
                                              ("ngvi", {})])
def test_other_backends_learn_the_gain(scalar_task, backend, options):
    spec = PosteriorSpec(backend=backend, drift="none", options=options)
    trace = simulate(scalar_task, BayesianControlRule(spec), 150, seed=0)
    kalman = simulate(scalar_task, BayesianControlRule(PosteriorSpec(drift="none")), 150, 0)
    late, ref = trace.gain_error[-50:].nanmean(), kalman.gain_error[-50:].nanmean()
    early = trace.gain_error[:10].nanmean()
    assert late < 0.3 * early
    assert late < 1.5 * ref + 0.02  # the issue's "within 1.5x of Kalman", with a floor


def test_particle_filter_diagnostics_reach_the_trace(scalar_task):
    """The trace carries the PF's ESS per step, within [1, P], and its resampling counts,
    which agree with the filter's own; other backends leave them NaN / 0."""
    spec = PosteriorSpec(backend="pf", drift="random_walk", options={"num_particles": 200})
    controller = BayesianControlRule(spec)
    trace = simulate(scalar_task, controller, 30, seed=0)
    assert bool(((trace.ess >= 1) & (trace.ess <= 200 + 1e-9)).all())
    assert torch.equal(trace.ess[-1], controller.filter.effective_sample_size)
    assert torch.equal(trace.resamples, controller.filter.resample_count)
    kalman = simulate(scalar_task, BayesianControlRule(PosteriorSpec()), 5, seed=0)
    assert bool(torch.isnan(kalman.ess).all()) and int(kalman.resamples.sum()) == 0
