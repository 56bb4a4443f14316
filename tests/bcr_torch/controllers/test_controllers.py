"""Controllers on small problems: each learns what it should, fallbacks are counted."""

import numpy as np
import pytest
import scipy.linalg
import torch

from bcr_torch.controllers import (
    BayesianControlRule,
    CertaintyEquivalent,
    DirectBayesianControlRule,
    Oracle,
    PolicyIteration,
    PosteriorSpec,
)
from bcr_torch.controllers.direct import quadratic_features, symmetric_from_upper
from bcr_torch.running.simulate import simulate
from bcr_torch.systems.plants import massless_particle
from bcr_torch.systems.tasks import LQTask

F64 = torch.float64


def test_bcr_indirect_converges_to_the_optimal_gain(scalar_task):
    trace = simulate(scalar_task, BayesianControlRule(PosteriorSpec(drift="none")), 300,
                     seed=0)
    early = trace.gain_error[:20].nanmean()
    late = trace.gain_error[-50:].nanmean()
    # Seeded run, 8 runs x 300 steps; the posterior tightens, so late errors are small.
    assert late < 0.05 and late < 0.2 * early


def test_ce_keeps_the_last_gain_when_the_mean_model_is_unstabilizable(scalar_task):
    # Prior mean b = 0 with a near 1: the mean model has no stabilizing solution at t = 0.
    ce = CertaintyEquivalent(PosteriorSpec(prior_mean=[1.2, 0.0], prior_std=1.0, drift="none"))
    trace = simulate(scalar_task, ce, 5, seed=0)
    assert int(trace.failed_solves[0]) == 8
    assert float(trace.gain_first[0].abs().max()) == 0.0


def test_oracle_gain_is_the_dare_gain(scalar_task):
    """Reference: scipy's DARE of each true plant, K = (R + B'XB)^-1 B'XA, computed here."""
    oracle = Oracle()
    oracle.start(scalar_task, torch.Generator().manual_seed(0))
    x = torch.linspace(-2.0, 3.0, 8, dtype=F64)[:, None]
    u, gain = oracle.act(x)
    plant = scalar_task.plant
    for run in range(8):
        A = plant.F.expand(8, 1, 1)[run].numpy()
        B = plant.G.expand(8, 1, 1)[run].numpy()
        Q, R = scalar_task.Q.numpy(), scalar_task.R.numpy()
        X = scipy.linalg.solve_discrete_are(A, B, Q, R)
        K = np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A)
        np.testing.assert_allclose(gain[run].numpy(), K, rtol=1e-10)
        np.testing.assert_allclose(u[run].numpy(), -K @ x[run].numpy(), rtol=1e-10)


def test_quadratic_features_reproduce_the_quadratic_form():
    g = torch.Generator().manual_seed(0)
    z = torch.randn(5, 4, generator=g, dtype=F64)
    theta = torch.randn(5, 10, generator=g, dtype=F64)
    # Reference H built by hand: row-major upper triangle, mirrored below the diagonal.
    H = torch.zeros(5, 4, 4, dtype=F64)
    index = 0
    for i in range(4):
        for j in range(i, 4):
            H[:, i, j] = H[:, j, i] = theta[:, index]
            index += 1
    assert torch.equal(symmetric_from_upper(theta, 4), H)
    direct = torch.einsum("bi,bij,bj->b", z, H, z)
    assert torch.allclose((quadratic_features(z) * theta).sum(-1), direct, rtol=1e-12)


def massless_task(runs=6):
    eye = torch.eye(2, dtype=F64)
    return LQTask(massless_particle(), eye, eye, num_runs=runs, trial_length=50,
                  start="sphere", cost_noise_std=0.316, reset_bound=10.0)


def test_policy_iteration_improves_on_its_initial_policy():
    task = massless_task()
    trace = simulate(task, PolicyIteration(improve_every=100, exploration_std=0.2), 600,
                     seed=0)
    first = trace.gain_error[:100].nanmean()
    last = trace.gain_error[-100:].nanmean()
    # Exploration and cost noise keep policy iteration off the optimum (the paper's point),
    # but five improvements must beat the cautious initial policy.
    assert last < 0.85 * first


def test_direct_bcr_learns_the_q_function_gain():
    task = massless_task()
    spec = PosteriorSpec(backend="ukf", drift="robbins_monro", drift_std=1e-3,
                         options={"preset": "unweighted"})
    trace = simulate(task, DirectBayesianControlRule(spec, 0.316), 400, seed=0)
    first = trace.gain_error[:50].nanmean()
    last = trace.gain_error[-100:].nanmean()
    # Seeded, 6 runs x 400 steps (8 trials): measured 0.44 -> 0.35 (0.80x) on seed 0's
    # controller stream; 0.70-0.85x on seeds 0-7 but for seed 6 (1.96x).
    assert last < 0.9 * first


def test_posterior_spec_names_a_bad_drift_or_backend_at_construction():
    """Not at simulate time, where the drift used to be a KeyError."""
    import pytest

    from bcr_torch.errors import InputError

    with pytest.raises(InputError, match="posterior.drift must be one of robbins_monro.*'bogus'"):
        PosteriorSpec(drift="bogus")
    with pytest.raises(InputError, match="posterior.backend must be one of kalman.*'bogus'"):
        PosteriorSpec(backend="bogus")
    with pytest.raises(InputError, match="posterior.drift must be one of"):
        PosteriorSpec(drift=["none"])


def test_bcr_names_a_bad_max_resamples_or_noise_floor_at_construction():
    """A NaN or negative noise floor used to be blamed on noise_cov at start; a NaN, negative
    or string max_resamples was accepted."""
    import pytest

    from bcr_torch.errors import InputError

    for bad in (float("nan"), -1, "x", 1.5, True):
        with pytest.raises(InputError, match=f"max_resamples: expected an int >= 0, got "
                                             f"{bad!r}"):
            BayesianControlRule(PosteriorSpec(), max_resamples=bad)
    for bad in (float("nan"), -1, float("inf"), "x"):
        with pytest.raises(InputError, match=r"noise_floor: expected a number in \[0, inf\)"):
            BayesianControlRule(PosteriorSpec(), noise_floor=bad)
    controller = BayesianControlRule(PosteriorSpec(), noise_floor=0, max_resamples=0)
    assert controller.noise_floor == 0.0 and controller.max_resamples == 0


def _drive(controller, steps, data_seed, start_step=0):
    """Closed loop on the mass-less particle by hand, with one data stream fixed by
    ``data_seed`` and the step index (so a resumed controller sees the same data)."""
    plant = massless_particle()
    gains = []
    for t in range(start_step, start_step + steps):
        g = torch.Generator().manual_seed(data_seed * 100_000 + t)
        x = torch.randn(4, 2, generator=g, dtype=F64)
        u, gain = controller.act(x)
        x_next = x @ plant.F.mT + u @ plant.G.mT + 0.1 * torch.randn(4, 2, generator=g,
                                                                   dtype=F64)
        cost = (x * x).sum(-1) + (u * u).sum(-1) + 0.3 * torch.randn(4, generator=g, dtype=F64)
        controller.observe(x, u, x_next, cost, torch.ones(4, dtype=torch.bool))
        gains.append(gain.clone())
    return torch.stack(gains)


def test_whitened_direct_bcr_rebuilds_its_prior_and_resumes_record_for_record():
    """After ``whiten_steps`` steps the prior over theta is the whitened one for the scales
    d = sqrt(diag M(posterior mean)), and a controller stopped before (its held steps in the
    checkpoint) or after whitening continues with the same gains as one never stopped."""
    task = massless_task(runs=4)
    spec = PosteriorSpec(backend="ukf", drift="none", options={"preset": "cubature"})

    def fresh():
        controller = DirectBayesianControlRule(spec, 0.316, whiten_steps=20)
        controller.start(task, torch.Generator().manual_seed(5))
        return controller

    straight = fresh()
    reference = _drive(straight, 60, data_seed=1)
    assert straight.scale.shape == (4, 4) and bool((straight.scale > 0).all())
    assert straight.held == []
    assert bool((straight.residual_std >= 0.316).all()) and straight.residual_std.shape == (4,)
    plain = DirectBayesianControlRule(spec, 0.316)
    plain.start(task, torch.Generator().manual_seed(5))
    unwhitened = _drive(plain, 60, data_seed=1)
    torch.testing.assert_close(unwhitened[:20], reference[:20], rtol=0, atol=0)
    assert not torch.allclose(unwhitened[20:], reference[20:])  # the prior did change
    for stop in (12, 35):
        first = fresh()
        head = _drive(first, stop, data_seed=1)
        state = first.state_dict()
        second = fresh()
        second.load_state_dict(state)
        tail = _drive(second, 60 - stop, data_seed=1, start_step=stop)
        torch.testing.assert_close(torch.cat([head, tail]), reference, rtol=0, atol=0)
    with pytest.raises(ValueError, match="whiten_steps"):
        DirectBayesianControlRule(spec, 0.316, whiten_steps=-1)


def test_posterior_spec_checks_every_option_value_at_construction():
    from bcr_torch.errors import InputError

    with pytest.raises(InputError, match=r"has no option 'num_particle' \(did you mean "
                                         r"'num_particles'\?\)"):
        PosteriorSpec(backend="pf", options={"num_particle": 3})
    with pytest.raises(InputError, match="posterior.options.pf.num_particles: expected an int"):
        PosteriorSpec(backend="pf", options={"num_particles": -3})
    with pytest.raises(InputError, match="posterior.options.ukf.preset"):
        PosteriorSpec(options={"ukf": {"preset": "bogus"}})  # another backend's table too
    for name, value in (("drift_std", -1.0), ("alpha", 0.0), ("alpha", float("nan"))):
        with pytest.raises(InputError, match=f"posterior.{name} must be a finite number"):
            PosteriorSpec(**{name: value})


NEW_CONTROLLER = """
from dataclasses import dataclass
from typing import ClassVar

from bcr_torch.controllers.indirect import CertaintyEquivalent
from bcr_torch.controllers.options import ControllerOptions, register_table
from bcr_torch.controllers.registry import register_controller

@register_table("mine")
@dataclass(frozen=True)
class MineOptions(ControllerOptions):
    RANGES: ClassVar[dict] = {"num_samples": (1, True)}
    num_samples: int = 4

register_controller("indirect", "mine", "CE under another name",
                    lambda cfg: CertaintyEquivalent(cfg.posterior), table="mine",
                    name="mine", color="teal",
                    models=lambda cfg: ("mine.num_samples", cfg.mine.num_samples))

from bcr_torch.errors import ConfigError
from bcr_torch.running.config import load_config
from bcr_torch.running.plots import color_of
from bcr_torch.running.resources import _models

cfg = load_config("laplacian", ['controllers=["mine(num_samples=9)", "ce"]', "mine.num_samples=5"])
assert cfg.mine.num_samples == 5
assert _models(cfg) == ("mine.num_samples", 9), _models(cfg)
assert color_of("mine") == "teal"
try:
    load_config("laplacian", ["mine.num_samples=0"])
except ConfigError as error:
    assert "mine.num_samples must be >= 1" in str(error), error
else:
    raise SystemExit("accepted mine.num_samples=0")
print("ok")
"""


def test_a_new_controller_is_one_registration_and_its_options_class():
    """In a fresh interpreter: the table and the registration alone make the controller's
    TOML table, its label parameters, its checks, its colour and its memory size work."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", NEW_CONTROLLER], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stdout + done.stderr


def test_posterior_spec_checks_its_prior_std_at_construction():
    from bcr_torch.errors import InputError

    for value in (-1.0, float("nan"), 0.0, [1.0, -2.0], [], [[1.0, 2.0], [3.0]], "wide"):
        with pytest.raises(InputError, match="posterior.prior_std must be"):
            PosteriorSpec(prior_std=value)
    PosteriorSpec(prior_std=[[1.0, 2.0]])  # a matrix of positive entries is fine
