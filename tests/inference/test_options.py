"""Backend options: every bad value raises one InferenceInputError naming the option."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from bcr_torch.inference import (
    BACKENDS,
    BackendOptions,
    InferenceInputError,
    LiuWest,
    ParticleOptions,
    RandomWalkDrift,
    RobbinsMonroDrift,
    UKFOptions,
    make_filter,
)

from tests.inference.helpers import random_linear_problem

BAD = {
    "pf": {"num_particles": [1, True, 2.5, "10"], "ess_threshold": [0.0, 1.0, math.nan, "x"],
           "max_stages": [0, True], "ess_floor": [0.0, 1.5, math.nan], "proposal": ["nope"],
           "generator": [3]},
    "svi": {"elbo_draws": [0, False], "lr": [0.0, -1.0, math.nan, "fast"],
            "elbo": ["nope"], "init": ["nope"], "init_steps": [0]},
    "ngvi": {"num_steps": [0, True], "num_samples": [3, 0, 2.0], "step_size": [0.0, 1.5, math.nan],
             "expectation": ["median"], "generator": ["seed"]},
}


@pytest.mark.parametrize("backend, option, value",
                         [(b, o, v) for b, opts in BAD.items() for o, vs in opts.items()
                          for v in vs])
def test_bad_option_raises_naming_it(backend, option, value):
    model, _, _ = random_linear_problem(3, 2, 1)
    drift = RobbinsMonroDrift(1e-3 * torch.eye(3, dtype=torch.float64))
    with pytest.raises(InferenceInputError, match=f"^{option}: expected"):
        make_filter(backend, model, torch.zeros(3, dtype=torch.float64),
                    torch.eye(3, dtype=torch.float64), drift, **{option: value})


@pytest.mark.parametrize("value", [1.0 / 3.0, 1.2, math.nan, "0.8"])
def test_liu_west_discount_range(value):
    with pytest.raises(InferenceInputError, match="discount: expected a number in \\(1/3, 1\\]"):
        LiuWest(value)


@pytest.mark.parametrize("alpha", [0.0, 1.5, math.nan, True])
def test_robbins_monro_alpha_range(alpha):
    with pytest.raises(InferenceInputError, match="alpha"):
        RobbinsMonroDrift(torch.eye(2), alpha)


@pytest.mark.parametrize("backend", ["kalman", "ukf", "pf", "svi", "ngvi"])
def test_an_option_the_backend_does_not_declare_is_an_error_naming_both(backend):
    """A particle count written for the particle filter is not silently another backend's
    setting: only the fields of the backend's own Options dataclass are accepted."""
    model, _, _ = random_linear_problem(3, 2, 1)
    options = BACKENDS[backend].Options
    assert dataclasses.is_dataclass(options) and issubclass(options, BackendOptions)
    foreign = "num_particles" if backend != "pf" else "elbo_draws"
    assert foreign not in options.names()
    with pytest.raises(InferenceInputError, match=f"^{foreign}: backend '{backend}' has no "
                                                  "such option"):
        make_filter(backend, model, torch.zeros(3, dtype=torch.float64),
                    torch.eye(3, dtype=torch.float64), **{foreign: 10})


@pytest.mark.parametrize("backend", ["kalman", "ukf", "pf", "svi", "ngvi"])
def test_a_bad_kernel_choice_fails_at_construction(backend):
    model, _, _ = random_linear_problem(3, 2, 1)
    with pytest.raises(InferenceInputError, match="^kernel: expected one of auto, cpp, torch"):
        make_filter(backend, model, torch.zeros(3, dtype=torch.float64),
                    torch.eye(3, dtype=torch.float64), kernel="fortran")


def test_an_options_object_is_the_keywords():
    """``options=ParticleOptions(...)`` and the same keywords build the same filter: the same
    particles on the same seed."""
    model, _, _ = random_linear_problem(3, 2, 1)
    prior = (torch.zeros(3, dtype=torch.float64), torch.eye(3, dtype=torch.float64))
    drift = RobbinsMonroDrift(1e-3 * torch.eye(3, dtype=torch.float64))
    by_object = make_filter("pf", model, *prior, drift,
                            options=ParticleOptions(num_particles=50, seed=3))
    by_keywords = make_filter("pf", model, *prior, drift, num_particles=50, seed=3)
    assert by_object.particles.shape[-2] == 50
    assert torch.equal(by_object.particles, by_keywords.particles)
    with pytest.raises(InferenceInputError, match="^options: give a ParticleOptions or keyword"):
        make_filter("pf", model, *prior, drift, options=ParticleOptions(), seed=3)
    with pytest.raises(InferenceInputError, match="^options: expected a UKFOptions"):
        make_filter("ukf", model, *prior, options=ParticleOptions())


@pytest.mark.parametrize("name", ["alpha", "beta", "kappa"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, "1"])
def test_ukf_weights_must_be_finite_numbers(name, value):
    """A NaN or infinite sigma-point parameter would make every update fail (ok False
    forever); it is refused where it is given."""
    with pytest.raises(InferenceInputError, match=f"^{name}: expected a number"):
        UKFOptions(**{name: value})


def test_ngvi_at_the_mean_draws_no_random_numbers():
    """``expectation="mean"`` evaluates at the guide's mean: its stream is not consumed."""
    model, _, _ = random_linear_problem(3, 2, 1)
    f = make_filter("ngvi", model, torch.zeros(3, dtype=torch.float64),
                    torch.eye(3, dtype=torch.float64), batch_shape=(2,), expectation="mean")
    before = f.generator.get_state()
    f.update(torch.ones(2, 2, dtype=torch.float64), torch.ones(2, 6, dtype=torch.float64))
    assert bool(f.ok.all()) and torch.equal(f.generator.get_state(), before)


def test_a_particle_update_that_raises_leaves_the_filter_as_it_was(monkeypatch):
    """The step draws random numbers as it goes; an error inside it (here: in the move)
    must leave the generator, the diagnostics and the cloud exactly as before."""
    from bcr_torch.inference import ParticleFilter

    model, z, y = random_linear_problem(3, 2, 2, batch=(2,))
    drift = RandomWalkDrift(1e-3 * torch.eye(3, dtype=torch.float64))  # draws every step
    f = make_filter("pf", model, torch.zeros(3, dtype=torch.float64),
                    torch.eye(3, dtype=torch.float64), drift, batch_shape=(2,),
                    num_particles=64, proposal="bootstrap")
    f.update(y[0], z[0])
    generator, stages = f.generator.get_state(), f.last_stages.clone()
    particles = f.particles.clone()

    def broken(*args, **kwargs):
        raise RuntimeError("a move that fails")

    monkeypatch.setattr(ParticleFilter, "_resample_move_subset", broken)
    with pytest.raises(RuntimeError, match="a move that fails"):
        f.update(1e3 * y[1], z[1])  # far off: tempering stages and a resample-move
    assert torch.equal(f.generator.get_state(), generator)
    assert torch.equal(f.last_stages, stages) and torch.equal(f.particles, particles)
