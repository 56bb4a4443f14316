"""The closed loop against an independent numpy/scipy implementation of the same algorithm.

The reference (:func:`bcr_torch.benchmarks.numpy_loop.numpy_loop`, also the baseline that
``bcr bench loop`` times) is the textbook code one would write by hand: per run, scipy's
``solve_discrete_are``, a Kalman update built from the dense ``H = kron(I_n, z^T)`` with
``K = P H^T S^-1`` and ``P - K S K^T``, and the Robbins-Monro drift. It draws its random
numbers from the library's generators in the library's order (common random numbers), so
the traces must agree to round-off.

Why priming: unprimed BCR on the point mass is chaotic in its first steps (posterior samples
from the wide prior give LQR gains that amplify a round-off difference about tenfold per
step: the library against itself with ``prior_std`` moved by one ulp differs by O(1) in the
gains after ~10 steps), so no two implementations agree there beyond a few steps. After
priming, the loop is well conditioned and round-off stays round-off; the unprimed loop is
compared over its first steps.

Both steps of the library are held to it: the compiled closed-loop step
(:mod:`bcr_torch.running.compiled_step`) and the controller's Python path.
"""

from __future__ import annotations

import numpy as np
import pytest

from bcr_torch.benchmarks.numpy_loop import numpy_loop
from bcr_torch.running import loop_kernel
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import build_controller, build_task
from bcr_torch.running.simulate import simulate
from tests.kernels import switched_backend


@pytest.fixture(autouse=True, params=["cpp", "torch"])
def loop_backend(request):
    """Each test with the compiled closed-loop step, then with the Python path."""
    with switched_backend(loop_kernel.KERNEL, request.param):
        yield request.param


def _compare(trace, ref, steps, rtol):
    for key in ("gain_first", "cost", "param_mean", "param_std", "states"):
        ours = getattr(trace, key)[:steps].numpy()
        theirs = ref[key][:steps]
        scale = np.abs(theirs).max(axis=0, keepdims=True) + 1e-300
        worst = float((np.abs(ours - theirs) / scale).max())
        assert worst <= rtol, f"{key}: relative difference {worst:.2e} > {rtol:.0e}"


@pytest.mark.parametrize("controller", ["bcr", "ce"])
def test_primed_closed_loop_matches_numpy_reference(controller):
    """5 runs x 200 steps after 200 priming steps: the whole trace to round-off."""
    cfg = load_config("pointmass", ["runs=5", "steps=200", "task.prime_steps=200"])
    trace = simulate(build_task(cfg), build_controller(controller, cfg), 200, seed=0,
                     progress=False, expected_cost=False)
    ref = numpy_loop(cfg, controller, 200)
    assert int(trace.failed_solves[-1]) == int(ref["failed"]) == 0
    _compare(trace, ref, 200, rtol=1e-8)  # measured: 1e-9 at worst


@pytest.mark.parametrize(("controller", "steps"), [("bcr", 8), ("ce", 100)])
def test_unprimed_closed_loop_matches_numpy_reference_early(controller, steps):
    """The paper's unprimed loop: BCR's first steps (later, chaos: see above); CE, whose
    gain never leaves zero under the paper's prior, over 100 steps."""
    cfg = load_config("pointmass", ["runs=5", f"steps={steps}"])
    trace = simulate(build_task(cfg), build_controller(controller, cfg), steps, seed=0,
                     progress=False, expected_cost=False)
    ref = numpy_loop(cfg, controller, steps)
    _compare(trace, ref, steps, rtol=1e-8)  # measured: 6e-11 at worst


def test_the_reference_on_a_subset_of_runs_is_those_runs_of_the_whole():
    """``bcr bench loop`` times the reference on a few runs of the library's batch: the same
    random numbers reach them, so they are the whole loop's runs exactly."""
    cfg = load_config("pointmass", ["runs=6", "steps=30", "task.prime_steps=20"])
    whole = numpy_loop(cfg, "bcr", 30)
    part = numpy_loop(cfg, "bcr", 30, runs=[1, 4])
    for key in ("gain_error", "cost", "param_mean", "states"):
        np.testing.assert_array_equal(part[key][:, [1, 4]], whole[key][:, [1, 4]])
        assert np.isnan(part[key][:, [0, 2, 3, 5]]).all()
