"""Closed-loop simulation: frozen noise, per-run divergence, exact resume from checkpoints."""

import pytest
import torch

from bcr_torch import LinearGaussianPlant
from bcr_torch.controllers import BayesianControlRule, Oracle, PosteriorSpec
from bcr_torch.running.simulate import simulate
from bcr_torch.systems.tasks import LQTask

F64 = torch.float64


def test_oracle_has_zero_gain_error_and_identical_noise(scalar_task):
    a = simulate(scalar_task, Oracle(), 40, seed=3)
    b = simulate(scalar_task, Oracle(), 40, seed=3)
    assert torch.equal(a.cost, b.cost)
    assert float(a.gain_error.abs().max()) == 0.0
    c = simulate(scalar_task, Oracle(), 40, seed=4)
    assert not torch.equal(a.cost, c.cost)


def test_learning_controller_meets_the_same_starts(scalar_task):
    # The plant's stream must not depend on the controller: the first state of every trial is
    # the same for the oracle and for BCR.
    oracle = simulate(scalar_task, Oracle(), 60, seed=1)
    bcr = simulate(scalar_task, BayesianControlRule(PosteriorSpec(drift="none")), 60, seed=1)
    starts = torch.arange(0, 60, scalar_task.trial_length)
    assert torch.equal(oracle.states[starts], bcr.states[starts])


def test_divergent_run_is_flagged_and_others_are_untouched():
    F = torch.tensor([1.0, 1.0, 3.0], dtype=F64)[:, None, None]
    G = torch.tensor([1.0, 1.0, 0.0], dtype=F64)[:, None, None]  # run 2: unstable, no input
    plant = LinearGaussianPlant(F, G, 0.01 * torch.eye(1, dtype=F64))
    eye = torch.eye(1, dtype=F64)
    task = LQTask(plant, eye, eye, num_runs=3, trial_length=1000, start="sphere",
                  divergence_bound=1e3)
    task._optimal = type(task.optimal)(**{**task.optimal.__dict__,
                                          "K": torch.zeros(3, 1, 1, dtype=F64)})
    trace = simulate(task, Oracle(), 30, seed=0)
    assert trace.diverged.tolist() == [False, False, True]
    assert bool(torch.isfinite(trace.cost[:, :2]).all())
    assert bool(torch.isnan(trace.cost[-1, 2]))


def test_resume_from_checkpoint_is_exact(scalar_task, tmp_path):
    spec = PosteriorSpec(backend="kalman", drift="robbins_monro", drift_std=1e-2)
    full = simulate(scalar_task, BayesianControlRule(spec), 50, seed=7)

    ckpt = str(tmp_path / "ckpt.pt")
    calls = {"n": 0}

    def crash_after_25(k):
        calls["n"] += k
        if calls["n"] == 25:
            raise RuntimeError("simulated crash")

    with pytest.raises(RuntimeError, match="simulated crash"):
        simulate(scalar_task, BayesianControlRule(spec), 50, seed=7, checkpoint_path=ckpt,
                 checkpoint_every=10, progress=crash_after_25)
    resumed = simulate(scalar_task, BayesianControlRule(spec), 50, seed=7,
                       checkpoint_path=ckpt, checkpoint_every=10)
    for name, value in full.as_dict().items():
        assert torch.equal(value.nan_to_num(-1.0) if value.is_floating_point() else value,
                           getattr(resumed, name).nan_to_num(-1.0)
                           if value.is_floating_point() else getattr(resumed, name)), name


def test_bad_steps_and_task_arguments_raise_naming_them(scalar_task):
    from bcr_torch.errors import InputError

    with pytest.raises(InputError, match="steps must be an integer >= 0"):
        simulate(scalar_task, Oracle(), -1, seed=0)
    with pytest.raises(InputError, match="checkpoint_every"):
        simulate(scalar_task, Oracle(), 5, seed=0, checkpoint_every=0)
    F = torch.ones(3, 1, 1, dtype=F64)
    plant = LinearGaussianPlant(F, F.clone(), 0.01 * torch.eye(1, dtype=F64))
    eye = torch.eye(1, dtype=F64)
    with pytest.raises(InputError, match="plant: expected a shared plant or a batch of"):
        LQTask(plant, eye, eye, num_runs=5, trial_length=10)
    with pytest.raises(InputError, match="divergence_bound"):
        LQTask(plant, eye, eye, num_runs=3, trial_length=10, divergence_bound=float("nan"))
    assert simulate(scalar_task, Oracle(), 0, seed=0).cost.shape[0] == 0


def test_records_after_a_divergence_match_boolean_indexing():
    """The masked statistics of _record (no boolean indexing) against gain[live]."""
    from bcr_torch.running.simulate import _record
    from bcr_torch.storage.trace import Trace

    class _Stub:
        failed_solves = torch.zeros(4, dtype=torch.int64)

        def parameter_trace(self):
            return None

        def filter_diagnostics(self):
            return None

    plant = LinearGaussianPlant(torch.eye(2, dtype=F64), torch.eye(2, dtype=F64),
                                torch.eye(2, dtype=F64))
    task = LQTask(plant, torch.eye(2, dtype=F64), torch.eye(2, dtype=F64), num_runs=4,
                  trial_length=10, start="sphere")
    gain = torch.randn(4, 2, 2, generator=torch.Generator().manual_seed(0), dtype=F64)
    cost, x = torch.rand(4, dtype=F64), torch.zeros(4, 2, dtype=F64)
    for dead in ([], [1], [0, 2, 3], [0, 1, 2, 3]):
        trace = Trace.empty(1, task)
        trace.diverged[dead] = True
        _record(trace, 0, gain, task.optimal.K, cost, x, _Stub(), all_live=not dead)
        live = ~trace.diverged
        if int(live.sum()) >= 1:
            torch.testing.assert_close(trace.gain_mean[0], gain[live].mean(0), rtol=1e-14,
                                       atol=1e-15)
        else:
            assert bool(trace.gain_mean[0].isnan().all())
        if int(live.sum()) >= 2:
            torch.testing.assert_close(trace.gain_var[0], gain[live].var(0), rtol=1e-13,
                                       atol=1e-15)
        else:
            assert bool(trace.gain_var[0].isnan().all())
        assert trace.cost[0].isnan().tolist() == (~live).tolist()


def test_noise_factor_is_computed_once():
    plant = LinearGaussianPlant(torch.eye(2, dtype=F64), torch.eye(2, dtype=F64),
                                torch.diag(torch.tensor([0.0, 4.0], dtype=F64)))
    factor = plant.noise_factor
    assert plant.noise_factor is factor
    torch.testing.assert_close(factor @ factor.mT, plant.noise_cov)


def test_simulate_names_a_bad_task_controller_or_seed():
    import numpy as _np
    import pytest as _pytest

    from bcr_torch.controllers import Oracle
    from bcr_torch.errors import InputError
    from bcr_torch.systems.plants import massless_particle
    from bcr_torch.systems.tasks import LQTask

    task = LQTask(massless_particle(), _np.eye(2), _np.eye(2), num_runs=2)
    with _pytest.raises(InputError, match=r"controller: .* the class Oracle \(call it"):
        simulate(task, Oracle, 5, seed=0)
    with _pytest.raises(InputError, match="controller: expected a Controller, got str"):
        simulate(task, "bcr", 5, seed=0)
    for seed in ("a", 1.5, True, -1, 2**63):
        with _pytest.raises(InputError, match="seed: expected an int in"):
            simulate(task, Oracle(), 5, seed=seed)
    with _pytest.raises(InputError, match="task: expected an LQTask"):
        simulate("task", Oracle(), 5, seed=0)


def test_one_unstabilisable_plant_is_refused_at_the_task_a_batch_keeps_its_flags():
    import numpy as _np
    import pytest as _pytest

    from bcr_torch.errors import InputError
    from bcr_torch.systems.plants import LinearGaussianPlant
    from bcr_torch.systems.tasks import LQTask

    F = _np.array([[1.2, 0.0], [0.0, 0.5]])
    G = _np.array([[0.0], [1.0]])
    with _pytest.raises(InputError, match="lambda = 1.2 of F cannot be stabilised"):
        LQTask(LinearGaussianPlant(F, G, _np.eye(2)), _np.eye(2), _np.eye(1), num_runs=3)
    # A batch with one such plant: that run's reference fails, the other is kept.
    batch = LinearGaussianPlant(_np.stack([F, 0.5 * _np.eye(2)]), _np.stack([G, G]),
                                _np.eye(2))
    task = LQTask(batch, _np.eye(2), _np.eye(1), num_runs=2)
    assert task.optimal.ok.tolist() == [False, True]
