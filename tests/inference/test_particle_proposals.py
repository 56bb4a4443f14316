"""The particle filter's proposals as strategy objects (inference/particle_proposals.py): the
registry, each proposal's applicability check, ``"auto"``, and the filter's step against the
strategy called directly."""

from __future__ import annotations

import bcr_torch.inference as inf
import pytest
import torch
from bcr_torch.inference import InferenceInputError
from bcr_torch.inference.particle_proposals import PROPOSALS, Proposal

from tests.inference.helpers import random_linear_problem

F64 = torch.float64
D, K, RUNS = 3, 2, 4


def _linear():
    return random_linear_problem(D, K, 8, (RUNS,), seed=5, noise=0.5)


def _nonlinear():
    """``y = tanh(theta_1:k * z_1:k) + noise``, Gaussian noise (the default observe)."""
    def fn(theta, z):
        return torch.tanh(theta[..., :K] * z[..., :K])

    model = inf.FunctionObservation(fn, 0.09 * torch.eye(K, dtype=F64), D, K, K)
    gen = torch.Generator().manual_seed(6)
    truth = 0.5 * torch.randn(RUNS, D, generator=gen, dtype=F64)
    z = torch.randn(8, RUNS, K, generator=gen, dtype=F64)
    y = model.predict(truth.expand(8, RUNS, D), z) + 0.3 * torch.randn(8, RUNS, K, generator=gen,
                                                                        dtype=F64)
    return model, z, y


class _OwnObserve(inf.LinearObservation):
    """A model with its own (here: the same) likelihood: not Gaussian-noise as far as the
    filter knows."""

    def observe(self, theta, context, observation=None):
        return super().observe(theta, context, observation)


def _drift():
    return inf.RandomWalkDrift(1e-2 * torch.eye(D, dtype=F64))


def _filter(model, drift=None, **options):
    return inf.ParticleFilter(model, torch.zeros(D, dtype=F64), torch.eye(D, dtype=F64), drift,
                              (RUNS,), num_particles=200, seed=4, **options)


def test_the_registry_lists_the_three_proposals():
    assert PROPOSALS.names() == ("locally-optimal", "linearized", "bootstrap")
    assert inf.PROPOSALS is PROPOSALS
    for name, cls in PROPOSALS.items():
        assert issubclass(cls, Proposal) and cls.name == name
    assert PROPOSALS["bootstrap"].adapts is False
    assert PROPOSALS["locally-optimal"].adapts and PROPOSALS["linearized"].adapts
    with pytest.raises(InferenceInputError, match="did you mean 'linearized'"):
        PROPOSALS.lookup("linearised")
    # The option accepts "auto" and the registry's names, in that order in its message.
    with pytest.raises(InferenceInputError,
                       match=r"\['auto', 'locally-optimal', 'linearized', 'bootstrap'\]"):
        _filter(_linear()[0], _drift(), proposal="optimal")


def test_each_proposal_checks_the_model_and_the_drift_it_needs():
    linear, own, nonlinear = _linear()[0], _OwnObserve(_linear()[0].matrix_fn,
                                                       0.25 * torch.eye(K, dtype=F64), D, K,
                                                       K * D), _nonlinear()[0]
    lo = "'locally-optimal' needs a LinearObservation model and a drift"
    lin = r"'linearized' needs a Gaussian-noise model \(the default observe\) and a drift"
    for model, drift in ((nonlinear, _drift()), (linear, None)):
        assert not inf.LocallyOptimal.applies(model, drift)
        with pytest.raises(InferenceInputError, match=lo):
            inf.LocallyOptimal.check(model, drift)
        with pytest.raises(InferenceInputError, match=lo):  # the filter raises the same
            _filter(model, drift, proposal="locally-optimal")
    for model, drift in ((own, _drift()), (linear, None)):
        assert not inf.Linearized.applies(model, drift)
        with pytest.raises(InferenceInputError, match=lin):
            inf.Linearized.check(model, drift)
        with pytest.raises(InferenceInputError, match=lin):
            _filter(model, drift, proposal="linearized")
    inf.LocallyOptimal.check(own, _drift())  # a LinearObservation: its own observe is fine
    inf.Linearized.check(nonlinear, _drift())
    for model, drift in ((linear, None), (own, None), (nonlinear, _drift())):
        inf.Bootstrap.check(model, drift)  # applies to everything
        assert _filter(model, drift, proposal="bootstrap").proposal == "bootstrap"


@pytest.mark.parametrize(("case", "expected"), [
    ("linear, drift", "locally-optimal"), ("linear, no drift", "bootstrap"),
    ("nonlinear, drift", "bootstrap"), ("own observe, drift", "locally-optimal"),
])
def test_auto_resolves_as_before(case, expected):
    linear = _linear()[0]
    model = {"linear": linear, "nonlinear": _nonlinear()[0],
             "own observe": _OwnObserve(linear.matrix_fn, 0.25 * torch.eye(K, dtype=F64), D, K,
                                        K * D)}[case.split(",")[0]]
    drift = _drift() if case.endswith(" drift") and "no drift" not in case else None
    f = _filter(model, drift)  # proposal="auto", the default
    assert f.proposal == expected  # the resolved name, a string
    assert type(f._proposal) is PROPOSALS[expected]


@pytest.mark.parametrize("name", ["locally-optimal", "linearized"])
def test_the_filters_adapted_step_is_the_strategy_called_directly(name):
    """Two filters on the same seed and data; on the last update one is updated and the other's
    proposal is called directly on its state (the same random stream): with every run taking
    the adapted step, the filter's new cloud and weights are exactly the proposal's, and the
    stream has advanced by the same draws."""
    model, z, y = _linear() if name == "locally-optimal" else _nonlinear()
    stepped, direct = _filter(model, _drift(), proposal=name), _filter(model, _drift(),
                                                                       proposal=name)
    for t in range(6):
        stepped.update(y[t], z[t])
        direct.update(y[t], z[t])
    particles, log_weights = direct.particles, direct._state["log_weights"]
    omega = direct._drift_covariance({}).expand(RUNS, D, D)
    target, exact_mean = direct._step_target(direct._state, y[6], z[6], omega)
    threshold = direct.ess_threshold * direct.num_particles
    moved, log_w, adapted, resampled, shift = PROPOSALS[name]()(
        direct, particles, log_weights, y[6], z[6], omega, target, threshold,
        cloud_shift=exact_mean is None)
    stepped.update(y[6], z[6])
    assert bool(adapted.all()) and stepped.last_stages.tolist() == [0] * RUNS
    assert shift is None  # a fixed drift adapts on nothing
    assert torch.equal(stepped.particles, moved)
    assert torch.equal(stepped._state["log_weights"], log_w)
    assert torch.equal(stepped.resample_count - direct.resample_count, resampled)
    assert 0 < int(resampled.sum()) < RUNS  # some runs resampled and moved, some not
    assert torch.equal(stepped.generator.get_state(), direct.generator.get_state())
    assert not torch.equal(moved, particles)  # the step did move the cloud


def test_the_strategy_object_drives_the_step():
    """A locally optimal filter whose strategy object is swapped for :class:`Bootstrap`
    takes the bootstrap filter's steps exactly (every run tempered); the bootstrap strategy
    called directly adapts no run and leaves the cloud as it is."""
    model, z, y = _linear()
    boot = _filter(model, _drift(), proposal="bootstrap")
    swapped = _filter(model, _drift())
    assert swapped.proposal == "locally-optimal"
    swapped._proposal = inf.Bootstrap()
    for t in range(5):
        boot.update(y[t], z[t])
        swapped.update(y[t], z[t])
        assert bool((boot.last_stages > 0).all())
    for key, value in boot._state.items():
        assert torch.equal(value, swapped._state[key]), key
    particles, log_weights = boot.particles, boot._state["log_weights"]
    out = inf.Bootstrap()(boot, particles, log_weights, y[5], z[5], None, None, 100.0)
    assert out[0] is particles and out[1] is log_weights and out[4] is None
    assert not bool(out[2].any()) and out[3].tolist() == [0] * RUNS
