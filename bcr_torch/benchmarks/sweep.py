"""``bcr bench sweep``: wall time of one 4-cell sweep with 1 worker and with 2 workers.

The cells are the point mass with BCR (Kalman, Robbins-Monro drift), seeds 0-3; both sweeps
run the same cells into fresh folders, worker start-up included, so the ratio is what a user
of ``bcr sweep --workers`` gets. The target on the project's 2-core machine is <= 0.6x.
"""

from __future__ import annotations

import os
import tempfile
import time

from bcr_torch.sweep import LocalEngine, parse_seeds, plan_sweep, run_sweep


def main(quick: bool = False) -> None:
    runs, steps = (10, 300) if quick else (20, 1000)
    fixed = [f"runs={runs}", f"steps={steps}", 'controllers=["bcr"]']
    plan = plan_sweep("pointmass", [], parse_seeds("0-3"), fixed)
    print(f"bcr sweep: 4 cells (pointmass, bcr, {runs} runs x {steps} steps, seeds 0-3), "
          "local engine, one torch thread per worker; wall time including worker start-up")
    seconds = {}
    for workers in (1, 2):
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        with tempfile.TemporaryDirectory(prefix="bcr-bench-sweep-") as out:
            start = time.perf_counter()
            report = run_sweep(plan, out, LocalEngine(workers), quiet=True)
            seconds[workers] = time.perf_counter() - start
        if report.failed:
            raise RuntimeError(f"benchmark cell failed: {report.failed[0]['error']}")
        print(f"workers={workers}: {seconds[workers]:7.2f} s   (1-minute load average before: "
              f"{load:.2f})")
    print(f"2 workers / 1 worker: {seconds[2] / seconds[1]:.2f}x (target <= 0.60x; other jobs "
          "on the cores slow the 2-worker sweep most)")
