"""The compiled closed-loop step against the controller's Python path (the reference).

Both paths consume the same random numbers in the same order, so every record of a run must
agree to round-off: the compiled step runs the same draw, Kalman and Riccati arithmetic
(the compiled kernels' own) and differs only in the order of a few dot products (input,
plant step, cost). Both are also held to the independent numpy/scipy loop in
test_loop_reference.py. A step the kernel does not finish (divergence, a model without a
stabilising solution, a covariance it cannot factor) must come back untouched and run on the
reference path with the same numbers.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bcr_torch import point_mass
from bcr_torch.controllers import BayesianControlRule, PosteriorSpec
from bcr_torch.running import loop_kernel
from bcr_torch.running.compiled_step import CompiledStep, StepStatus
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import build_controller, build_task
from bcr_torch.running.simulate import PLANT_STREAM, controller_generator, simulate
from bcr_torch.storage.trace import Trace
from bcr_torch.systems.tasks import LQTask

FIELDS = ("gain_error", "gain_first", "gain_mean", "gain_var", "cost", "states", "param_mean",
          "param_std", "expected_cost", "max_state_norm")


@pytest.fixture(autouse=True)
def _built():
    try:
        loop_kernel.load()
    except Exception as exc:  # no compiler: the reference path is all there is
        pytest.skip(f"compiled closed-loop kernel unavailable: {exc}")


@pytest.fixture
def steps_taken(monkeypatch):
    """The CompiledStep objects the simulator builds, in order (None where none applied)."""
    made = []
    build = CompiledStep.build.__func__

    def spy(cls, *args, **kwargs):
        made.append(build(cls, *args, **kwargs))
        return made[-1]

    monkeypatch.setattr(CompiledStep, "build", classmethod(spy))
    return made


def _both(experiment, key, overrides, steps=120, runs=12):
    cfg = load_config(experiment, [f"runs={runs}", f"steps={steps}", *overrides])
    task = build_task(cfg)
    reference = simulate(task, build_controller(key, cfg), steps, seed=3, progress=False,
                         kernel="torch")
    compiled = simulate(task, build_controller(key, cfg), steps, seed=3, progress=False,
                        kernel="cpp")
    return reference, compiled


def _assert_same(reference, compiled, rtol):
    for key in FIELDS:
        ours, theirs = getattr(compiled, key).numpy(), getattr(reference, key).numpy()
        assert np.array_equal(np.isnan(ours), np.isnan(theirs)), f"{key}: NaN pattern differs"
        finite = ~np.isnan(theirs)
        if not finite.any():
            continue
        scale = np.abs(theirs[finite]).max() + 1e-300
        worst = float(np.abs(ours[finite] - theirs[finite]).max() / scale)
        assert worst <= rtol, f"{key}: relative difference {worst:.2e} > {rtol:.0e}"
    for key in ("failed_solves", "diverged", "new_models"):
        assert torch.equal(getattr(compiled, key), getattr(reference, key)), key


@pytest.mark.parametrize(("key", "overrides"), [
    ("bcr", []),
    ("bcr", ["bcr.temperature=0.5"]),
    ("bcr", ["posterior.drift=random_walk"]),
    ("bcr", ["posterior.drift=none"]),
    ("ce", []),  # its mean model has no stabilising solution for a while: keeps its gain
])
def test_compiled_steps_match_the_python_path(key, overrides, steps_taken):
    reference, compiled = _both("pointmass", key, overrides)
    assert steps_taken[0] is None  # kernel="torch"
    assert steps_taken[1] is not None and steps_taken[1].done == 120
    _assert_same(reference, compiled, rtol=1e-12)  # measured: 2e-16 at worst


def test_a_single_run_matches_the_python_path(steps_taken):
    reference, compiled = _both("pointmass", "bcr", [], runs=1)  # the gains' variance: NaN
    assert steps_taken[1].done == 120
    assert bool(torch.isnan(compiled.gain_var).all())
    _assert_same(reference, compiled, rtol=1e-12)


def test_ce_keeps_its_gain_where_the_mean_model_fails_in_the_kernel(steps_taken):
    reference, compiled = _both("pointmass", "ce", [])
    assert int(reference.failed_solves[-1]) > 0  # the case is exercised
    # The kernel kept the last gain itself on every failed solve (no step handed back), and
    # the failures it counted are the reference's, run by run and step by step.
    assert steps_taken[1].done == 120 and not any(steps_taken[1].handed_back.values())
    _assert_same(reference, compiled, rtol=1e-12)


def test_a_diverging_run_is_handed_back_and_flagged_as_on_the_python_path(steps_taken):
    reference, compiled = _both("pointmass", "bcr", ["task.divergence_bound=3"])
    step = steps_taken[1]
    assert step.handed_back[StepStatus.DIVERGED] == 1 and 0 < step.done < 120
    assert bool(reference.diverged.any())
    _assert_same(reference, compiled, rtol=1e-12)


def test_a_model_without_solution_is_handed_back_and_redrawn_as_on_the_python_path(
        steps_taken):
    # At temperature 0 the draw is the mean: F = 1.5 I with G = 0 cannot be stabilised.
    rows = [[1.5 if i == j else 0.0 for j in range(6)] for i in range(4)]
    reference, compiled = _both("pointmass", "bcr", [
        f"posterior.prior_mean={rows}", "posterior.prior_std=0.05", "bcr.temperature=0"],
        steps=40)
    assert steps_taken[1].handed_back[StepStatus.SOLVE_FAILED] > 0
    assert int(reference.failed_solves[-1]) > 0
    _assert_same(reference, compiled, rtol=1e-12)


def _started(key="bcr", runs=6):
    cfg = load_config("pointmass", [f"runs={runs}", "steps=10"])
    task = build_task(cfg)
    controller = build_controller(key, cfg)
    controller.start(task, controller_generator(0, controller))
    step = CompiledStep.build(task, controller, task.optimal.K, "cpp")
    return task, controller, step


def test_a_covariance_it_cannot_factor_leaves_everything_as_it_was():
    task, controller, step = _started()
    filt = controller.filter
    cov = filt.covariance.clone()
    cov[2] = -torch.eye(cov.shape[-1], dtype=cov.dtype)
    filt.commit_compiled(filt.mean.clone(), cov, filt._state["drift_cov"].clone(), filt.ok)
    before = {k: v.clone() for k, v in filt._state.items()}
    plant_gen = torch.Generator().manual_seed(PLANT_STREAM)
    states = controller.generator.get_state(), plant_gen.get_state()
    x = task.initial_states(torch.Generator().manual_seed(0))
    trace = Trace.empty(10, task)
    trace.max_state_norm.fill_(2.0)
    assert step(x, plant_gen, trace, 0) is None
    assert bool((trace.max_state_norm == 2.0).all())
    assert step.handed_back[StepStatus.DRAW_FAILED] == 1
    assert torch.equal(controller.generator.get_state(), states[0])
    assert torch.equal(plant_gen.get_state(), states[1])
    for key, value in before.items():
        assert torch.equal(filt._state[key], value), key
    assert int(controller.steps) == 0 and int(controller.new_models.sum()) == 0


@pytest.mark.parametrize(("key", "overrides"), [
    ("ts", []), ("ofu", []), ("ce-explore", []), ("bcr", ["bcr.temperature='information'"]),
    ("bcr", ["posterior.backend='ukf'"]), ("ce", ["ce.lazy=true"]), ("oracle", []),
])
def test_it_applies_only_where_the_step_is_the_kernels(key, overrides):
    cfg = load_config("pointmass", ["runs=4", "steps=10", *overrides])
    task = build_task(cfg)
    controller = build_controller(key, cfg)
    controller.start(task, torch.Generator().manual_seed(0))
    assert CompiledStep.build(task, controller, task.optimal.K, "cpp") is None


@pytest.mark.parametrize("wrapped", ["act", "_update_gain", "filter.sample",
                                     "filter.trusted_update"])
def test_a_controller_or_filter_with_a_wrapped_method_runs_its_python_path(wrapped):
    task, controller, _ = _started()
    owner = controller.filter if wrapped.startswith("filter.") else controller
    name = wrapped.removeprefix("filter.")
    original = getattr(owner, name)
    setattr(owner, name, lambda *args, **kwargs: original(*args, **kwargs))
    assert CompiledStep.build(task, controller, task.optimal.K, "cpp") is None


def test_a_drift_or_filter_of_its_own_class_runs_its_python_path():
    from bcr_torch.inference import KalmanFilter, RandomWalkDrift

    class MyDrift(RandomWalkDrift):
        def adapt(self, state, mean_shift):
            return state

    class MyKalman(KalmanFilter):
        pass

    for patch in ("drift", "filter"):
        task, controller, _ = _started()
        filt = controller.filter
        if patch == "drift":
            filt.drift = MyDrift(1e-6 * torch.eye(filt.param_dim, dtype=torch.float64))
            assert filt.compiled_operands() is None
        else:
            filt.__class__ = MyKalman
        assert CompiledStep.build(task, controller, task.optimal.K, "cpp") is None


def test_a_bad_kernel_choice_raises_for_every_controller():
    from bcr_torch.errors import InputError

    cfg = load_config("pointmass", ["runs=2", "steps=2"])
    task = build_task(cfg)
    for key in ("oracle", "ts", "bcr"):
        with pytest.raises(InputError, match="kernel: expected one of auto, cpp, torch"):
            simulate(task, build_controller(key, cfg), 2, seed=0, progress=False,
                     kernel="bogus")


def test_the_loop_kernel_is_recorded_as_in_use_only_with_its_kernels():
    from bcr_torch.control import riccati_kernel
    from bcr_torch.running.kernels import kernels_in_use
    from tests.kernels import switched_backend

    assert kernels_in_use()["loop"] == "cpp"
    with switched_backend(riccati_kernel.KERNEL, "torch"):
        assert kernels_in_use()["loop"] == "torch"
        task, controller, step = _started()
        assert step is None


def test_kernel_torch_and_float32_run_the_python_path():
    task, controller, _ = _started()
    assert CompiledStep.build(task, controller, task.optimal.K, "torch") is None
    f32 = torch.float32
    task = LQTask(point_mass(dtype=f32), torch.eye(4, dtype=f32), torch.eye(2, dtype=f32),
                  num_runs=4)
    controller = BayesianControlRule(PosteriorSpec())
    controller.start(task, torch.Generator().manual_seed(0))
    assert CompiledStep.build(task, controller, task.optimal.K, "cpp") is None


def test_resume_under_the_compiled_step_is_exact(tmp_path):
    cfg = load_config("pointmass", ["runs=5", "steps=60"])
    task = build_task(cfg)
    full = simulate(task, build_controller("bcr", cfg), 60, seed=1, progress=False,
                    kernel="cpp")
    folder = tmp_path / "ckpt"
    first = build_controller("bcr", cfg)
    calls = []

    def stop_at_35(done):
        calls.append(done)
        if sum(calls) == 35:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        simulate(task, first, 60, seed=1, checkpoint_path=str(folder), checkpoint_every=20,
                 progress=stop_at_35, kernel="cpp")
    resumed = simulate(task, build_controller("bcr", cfg), 60, seed=1,
                       checkpoint_path=str(folder), checkpoint_every=20, progress=False,
                       kernel="cpp")
    for key in FIELDS:
        assert torch.equal(torch.nan_to_num(getattr(full, key)),
                           torch.nan_to_num(getattr(resumed, key))), key
