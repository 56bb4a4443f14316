"""``bcr bench loop``: closed-loop BCR throughput, batched library vs a one-run-at-a-time loop.

Both sides do the same work per run and step on the point mass (Table 1 settings): sample w
from the Gaussian posterior (a Cholesky factor of its covariance), solve the Riccati equation
of the sampled (F, G) and keep the gain only if it stabilises the sampled model (redrawing a
failing sample up to ``max_resamples`` times, else keeping the previous gain), act, step the
plant, record the gain error and the cost, update the posterior with an exact Kalman step
under the Robbins-Monro drift, and restart trials. The library runs 100 runs in one batch, once
through the compiled closed-loop step (:mod:`bcr_torch.running.compiled_step`, one call per
step) and once through the controller's Python path (``kernel="torch"``); the baseline is
:func:`~bcr_torch.benchmarks.numpy_loop.numpy_loop`, the straightforward
numpy/scipy code a researcher would write for one run (``scipy.linalg.solve_discrete_are``, a
textbook Kalman update), looped over a few of the batch's runs, the same code the tests hold
the library to. Common random numbers: the baseline consumes the library's own random numbers
(starts, plant noise, posterior draws) for the runs it computes. numpy/scipy BLAS threads are
pinned to torch's thread count; both are printed. Timing ratios come from one process.

The floor is the compiled work of a step, each part timed alone; the full run also times
``bcr run pointmass --runs 100 --steps 2000 --controllers bcr`` end to end in a fresh process
(imports, J(L_t) per step, figures, result files) against the numpy loop's rate.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from bcr_torch.benchmarks.numpy_loop import numpy_loop
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import build_controller, build_task
from bcr_torch.running.simulate import simulate

TARGET = 100.0  # the batched loop >= 100x the numpy/scipy loop, 100 runs
FLOOR_TARGET = 2.0  # the compiled step within 2x of the compiled work it is made of
END_TO_END = ("pointmass", 100, 2000)  # `bcr run pointmass --runs 100 --steps 2000`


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

    def library(kernel):
        nonlocal controller
        # The numpy loop does not price the executed gains (J(L_t)): neither does this side.
        controller = build_controller("bcr", cfg)
        start = time.perf_counter()
        trace = simulate(task, controller, steps, seed=0, expected_cost=False,
                         progress=False, threads=None, kernel=kernel)
        return time.perf_counter() - start, trace

    for kernel in PATHS:  # warm up
        simulate(task, build_controller("bcr", cfg), 20, seed=0, expected_cost=False,
                 progress=False, threads=None, kernel=kernel)
    # Every side is timed in interleaved rounds and keeps its best round: the minimum is the
    # estimate least disturbed by other load on a shared machine, and interleaving exposes
    # all sides to the same periods of load. The baseline computes `base_runs` of the batch's
    # runs (on the library's random numbers for them: common random numbers).
    ours = dict.fromkeys(PATHS, float("inf"))
    base, reference, trace = float("inf"), None, None
    for _ in range(rounds):
        for kernel in PATHS:
            seconds, result = library(kernel)
            ours[kernel] = min(ours[kernel], seconds)
            trace = result if kernel == "cpp" else trace
        reference = numpy_loop(cfg, "bcr", steps, seed=0, runs=range(base_runs))
        base = min(base, reference["seconds"])
    agree = 0
    for run in range(base_runs):
        # Same random numbers, same algorithm: the two agree until the early, chaotic steps
        # of BCR amplify round-off (see tests/bcr_torch/running/test_loop_reference.py).
        close = np.isclose(reference["gain_error"][:, run], trace.gain_error[:, run].numpy(),
                           rtol=1e-6)
        agree += int(np.argmin(close)) if not close.all() else steps
    base_rate = base_runs * steps / base
    print(f"indirect BCR on the point mass (Kalman, Robbins-Monro drift), float64, {threads}; "
          f"best of {rounds} interleaved rounds per side")
    print(f"{'implementation':<52} {'run-steps/s':>12} {'ms per step':>12} {'vs numpy':>9}")
    for kernel, label in PATHS.items():
        rate = runs * steps / ours[kernel]
        print(f"{label + ', ' + str(runs) + ' runs':<52} {rate:>12.0f} "
              f"{1e3 * ours[kernel] / steps:>12.3f} {rate / base_rate:>8.1f}x")
    print(f"{'numpy/scipy loop, one run at a time':<52} {base_rate:>12.0f} "
          f"{1e3 * base / (base_runs * steps):>12.3f} {1.0:>8.1f}x")
    print(f"common random numbers: the {base_runs} timed baseline runs follow the library's "
          f"gain error for {agree / base_runs:.0f} of {steps} steps on average (rtol 1e-6)")
    speedup = runs * steps / ours["cpp"] / base_rate
    floor = compute_floor(controller, task)
    total = sum(floor.values())
    parts = ", ".join(f"{name} {1e3 * seconds:.3f}" for name, seconds in floor.items())
    over_floor = ours["cpp"] / steps / total
    print(f"compiled work alone (each part timed by itself), ms per step: {1e3 * total:.3f} "
          f"({parts})")
    print("targets")
    floor_speedup = runs / total / base_rate  # a step costing its floor and nothing more
    print(f"  compiled step vs the numpy loop: {speedup:.1f}x (>= {TARGET:.0f}x): "
          f"{'met' if speedup >= TARGET else 'NOT met'} (a step at its floor would give "
          f"{floor_speedup:.0f}x)")
    print(f"  compiled step over its floor: {over_floor:.2f}x (<= {FLOOR_TARGET:.0f}x): "
          f"{'met' if over_floor <= FLOOR_TARGET else 'NOT met'}")
    if not quick:
        _end_to_end(base_rate)


PATHS = {"cpp": "bcr_torch, compiled closed-loop step",
         "torch": "bcr_torch, Python path (kernel='torch')"}


def _end_to_end(base_rate: float) -> None:
    """``bcr run`` as a user runs it (a fresh process: imports, J(L_t) per step, figures,
    result files), BCR alone, against the numpy loop's time for the same run-steps."""
    import subprocess
    import sys
    import tempfile

    name, runs, steps = END_TO_END
    with tempfile.TemporaryDirectory() as folder:
        command = [sys.executable, "-m", "bcr_torch.cli", "run", name, "--runs", str(runs),
                   "--steps", str(steps), "--controllers", "bcr", "--threads", "1", "--out",
                   folder, "--quiet"]
        start = time.perf_counter()
        subprocess.run(command, check=True, capture_output=True)
        seconds = time.perf_counter() - start
    start = time.perf_counter()  # what no run can avoid: the interpreter and torch
    subprocess.run([sys.executable, "-c", "import torch"], check=True, capture_output=True)
    import_seconds = time.perf_counter() - start
    numpy_seconds = runs * steps / base_rate
    ratio = numpy_seconds / seconds
    print(f"  end to end, `bcr run {name} --runs {runs} --steps {steps} --controllers bcr`: "
          f"{seconds:.2f} s against {numpy_seconds:.0f} s of the numpy loop: {ratio:.0f}x "
          f"(>= {TARGET:.0f}x): {'met' if ratio >= TARGET else 'NOT met'} (`python -c "
          f"\"import torch\"` alone: {import_seconds:.2f} s, "
          f"{numpy_seconds / import_seconds:.0f}x)")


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
