"""Output-feedback controllers on the RBPF posterior (issue 37): with the parameters known
(a prior of sd 1e-9 at the truth) every controller is the true model's LQG controller up to
its filter's start, so its cost comes to the oracle's; and they run on common random
numbers through the output-feedback simulator."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bcr_torch.controllers.output_feedback import (
    OutputBayesianControlRule,
    OutputCertaintyEquivalent,
    OutputThompsonSampling,
)
from bcr_torch.running.output_feedback import OracleLQG, simulate_output_feedback
from bcr_torch.systems.plants import LinearGaussianPlant
from bcr_torch.systems.tasks import LQTask

F = np.array([[0.9, 0.2], [-0.1, 0.8]])
G = np.array([[0.5], [1.0]])


def _task(runs=4):
    plant = LinearGaussianPlant(F, G, 0.1 * np.eye(2), C=np.array([[1.0, 0.0]]),
                                obs_noise_cov=np.array([[0.1]]))
    return LQTask(plant, np.eye(2), np.eye(1), num_runs=runs)


class _Known:
    """A controller whose RBPF prior is the truth with sd 1e-9."""

    def __init__(self, cls):
        self.controller = cls(num_particles=16, prior_std=1.0)
        self.key = self.controller.key

    def start(self, task, generator):
        from bcr_torch.inference.rbpf import RaoBlackwellizedParticleFilter

        self.controller.start(task, generator)
        plant = task.plant
        truth = torch.from_numpy(np.concatenate([F, G], axis=1).reshape(-1))
        self.controller.filter = RaoBlackwellizedParticleFilter(
            2, 1, plant.C, plant.noise_cov, plant.obs_noise_cov, truth, 1e-18 * torch.eye(6),
            runs=task.num_runs, num_particles=16, seed=0)

    def act(self, y):
        return self.controller.act(y)

    def observe(self, y, u, y_next):
        self.controller.observe(y, u, y_next)


@pytest.mark.parametrize("cls", [OutputBayesianControlRule, OutputCertaintyEquivalent,
                                 OutputThompsonSampling])
def test_with_the_parameters_known_each_controller_is_the_oracle(cls):
    task = _task()
    oracle = simulate_output_feedback(task, OracleLQG(), 300, seed=3)
    mine = simulate_output_feedback(task, _Known(cls), 300, seed=3, stream="oracle")
    # the same plant noise: the same start and outputs until the inputs differ
    torch.testing.assert_close(mine.outputs[0], oracle.outputs[0])
    # the time-varying filter from N(0, I) meets the steady one: the inputs converge
    gap = (mine.inputs - oracle.inputs).abs().max(-1).values.max(-1).values
    assert float(gap[200:].max()) < 1e-6 * float(oracle.inputs.abs().max())


def test_the_learning_controllers_run_and_stay_finite():
    task = _task(runs=3)
    for cls in (OutputBayesianControlRule, OutputCertaintyEquivalent, OutputThompsonSampling):
        trace = simulate_output_feedback(task, cls(num_particles=64), 60, seed=0)
        assert bool(torch.isfinite(trace.cost).all())


def test_bad_arguments_are_named_at_construction_and_at_simulate():
    from bcr_torch.controllers import Oracle
    from bcr_torch.errors import InputError

    for kwargs, name in ((dict(num_particles=0), "num_particles"), (dict(prior_std=-1.0),
                         "prior_std"), (dict(prior_std=float("nan")), "prior_std"),
                         (dict(mh_sweeps=-1), "mh_sweeps")):
        with pytest.raises(ValueError, match=name):
            OutputBayesianControlRule(**kwargs)
    task = _task(runs=2)
    with pytest.raises(InputError, match="the class OracleLQG"):
        simulate_output_feedback(task, OracleLQG, 5, seed=0)
    with pytest.raises(InputError, match="expected an output-feedback controller"):
        simulate_output_feedback(task, Oracle(), 5, seed=0)
