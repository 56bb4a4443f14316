"""``bcr bench loop``: closed-loop BCR throughput, batched library vs a one-run-at-a-time loop.

Both sides do the same work per run and step on the point mass (Table 1 settings): sample w
from the Gaussian posterior (a Cholesky factor of its covariance), solve the Riccati equation
of the sampled (F, G) and keep the gain only if it stabilises the sampled model (redrawing a
failing sample up to ``max_resamples`` times, else keeping the previous gain), act, step the
plant, record the gain error and the cost, update the posterior with an exact Kalman step
under the Robbins-Monro drift, and restart trials. The library runs 100 runs in one batch; the
baseline is :func:`~bcr_torch.benchmarks.numpy_loop.numpy_loop`, the straightforward
numpy/scipy code a researcher would write for one run (``scipy.linalg.solve_discrete_are``, a
textbook Kalman update), looped over a few of the batch's runs, the same code the tests hold
the library to. Common random numbers: the baseline consumes the library's own random numbers
(starts, plant noise, posterior draws) for the runs it computes. numpy/scipy BLAS threads are
pinned to torch's thread count; both are printed. Timing ratios come from one process.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from bcr_torch.benchmarks.numpy_loop import numpy_loop
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import build_controller, build_task
from bcr_torch.running.simulate import simulate

TARGET = 100.0  # issue 12: the batched loop >= 100x the numpy/scipy loop, 100 runs


def main(quick: bool = False) -> None:
    from bcr_torch.benchmarks.timing import pinned_threads

    with pinned_threads() as threads:
        _main(quick, threads)


def _main(quick: bool, threads: str) -> None:
    runs, steps = 100, (100 if quick else 300)
    base_runs = 2 if quick else 5
    rounds = 2 if quick else 3
    cfg = load_config("pointmass", [f"runs={runs}", f"steps={steps}"])
    task = build_task(cfg)

    controller = None

    def library():
        nonlocal controller
        # The numpy loop does not price the executed gains (J(L_t)): neither does this side.
        controller = build_controller("bcr", cfg)
        start = time.perf_counter()
        trace = simulate(task, controller, steps, seed=0, expected_cost=False,
                         progress=False, threads=None)
        return time.perf_counter() - start, trace

    simulate(task, build_controller("bcr", cfg), 20, seed=0, expected_cost=False,
             progress=False, threads=None)  # warm up
    # Both sides are timed in interleaved rounds and each keeps its best round: the minimum
    # is the estimate least disturbed by other load on a shared machine, and interleaving
    # exposes both sides to the same periods of load. The baseline computes `base_runs` of the
    # batch's runs (on the library's random numbers for them: common random numbers).
    ours, base, reference = float("inf"), float("inf"), None
    for _ in range(rounds):
        seconds, trace = library()
        ours = min(ours, seconds)
        reference = numpy_loop(cfg, "bcr", steps, seed=0, runs=range(base_runs))
        base = min(base, reference["seconds"])
    agree = 0
    for run in range(base_runs):
        # Same random numbers, same algorithm: the two agree until the early, chaotic steps
        # of BCR amplify round-off (see tests/bcr_torch/running/test_loop_reference.py).
        close = np.isclose(reference["gain_error"][:, run], trace.gain_error[:, run].numpy(),
                           rtol=1e-6)
        agree += int(np.argmin(close)) if not close.all() else steps
    ours_rate = runs * steps / ours
    base_rate = base_runs * steps / base
    speedup = ours_rate / base_rate
    print(f"indirect BCR on the point mass (Kalman, Robbins-Monro drift), float64, {threads}; "
          f"best of {rounds} interleaved rounds per side")
    print(f"{'implementation':<44} {'run-steps/s':>12} {'ms per step':>12}")
    print(f"{'bcr_torch, ' + str(runs) + ' runs in one batch':<44} {ours_rate:>12.0f} "
          f"{1e3 * ours / steps:>12.2f}")
    print(f"{'numpy/scipy loop, one run at a time':<44} {base_rate:>12.0f} "
          f"{1e3 * base / (base_runs * steps):>12.3f}")
    print(f"common random numbers: the {base_runs} timed baseline runs follow the library's "
          f"gain error for {agree / base_runs:.0f} of {steps} steps on average (rtol 1e-6)")
    print(f"speed-up: {speedup:.1f}x   target: >= {TARGET:.0f}x   "
          f"met: {'yes' if speedup >= TARGET else 'NO'}")
    floor = compute_floor(controller, task)
    total = sum(floor.values())
    parts = ", ".join(f"{name} {1e3 * seconds:.3f}" for name, seconds in floor.items())
    print(f"compiled work alone, ms per step: {1e3 * total:.3f} ({parts}); with nothing else "
          f"the speed-up would be at most {runs * base / (base_runs * steps) / total:.0f}x")


def compute_floor(controller, task) -> dict[str, float]:
    """Seconds per step of the loop's irreducible numerical work for its B runs, each timed
    alone (best of rounds) on the controller's final posterior, through the same backends as
    the loop (compiled where available): the posterior draw (its normals, factor and sample),
    the Riccati solves of the sampled models, the Kalman step with the drift update, and the
    step's other random numbers (plant noise, cost noise, fresh starts). What the loop spends
    beyond their sum is dispatch and bookkeeping."""
    from bcr_torch.benchmarks.timing import best_time
    from bcr_torch.control.riccati import solve_dare_trusted
    from bcr_torch.systems.observation_models import unpack_dynamics

    f, B, n, m = controller.filter, task.num_runs, task.state_dim, task.control_dim
    gen, f64 = torch.Generator().manual_seed(1), torch.float64
    dynamics = [t.contiguous() for t in unpack_dynamics(f.sample(gen), n, m)]
    context = torch.randn(B, n + m, generator=gen, dtype=f64)
    observation = torch.randn(B, n, generator=gen, dtype=f64)
    drift_cov = f._drift_covariance(f._state)

    def randoms():
        torch.randn(B, n, generator=gen, dtype=f64)
        torch.randn(B, generator=gen, dtype=f64)
        torch.rand(B, generator=gen, dtype=f64)

    def kalman():  # the filter's step and its drift update, fused or not
        new_state, shift, *_ = f._step(f._state, observation, context, drift_cov)
        if "drift_cov" not in new_state:
            f.drift.adapt(f._state, shift)

    with torch.no_grad():
        return {
            "posterior draw": best_time(lambda: f.sample(gen)),
            "Riccati": best_time(lambda: solve_dare_trusted(*dynamics, task.Q, task.R,
                                                            max_iter=50)),
            "Kalman": best_time(kalman),
            "random numbers": best_time(randoms),
        }
