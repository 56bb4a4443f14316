"""``bcr bench sweep``: wall time of one 4-cell sweep with 1 worker and with 2 workers.

The cells are the point mass with BCR (Kalman, Robbins-Monro drift), seeds 0-3; both sweeps
run the same cells into fresh folders, worker start-up included, so the ratio is what a user
of ``bcr sweep --workers`` gets; the best of two interleaved rounds each is the estimate least
disturbed by other load. "cells ... in all" adds up the cells' own wall times: it stays put
when the workers really run side by side and grows when other jobs share the cores. The
workers' start-up (importing torch, ~2.5 s) is paid once however many workers there are, so
the ratio approaches 0.5 only as the cells grow. The target on the project's 2-core machine
is <= 0.6x.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

from bcr_torch.sweep import LocalEngine, parse_seeds, plan_sweep, run_sweep


def main(quick: bool = False) -> None:
    runs, steps, repeats = (10, 300, 1) if quick else (20, 2000, 2)
    fixed = [f"runs={runs}", f"steps={steps}", 'controllers=["bcr"]']
    plan = plan_sweep("pointmass", [], parse_seeds("0-3"), fixed)
    print(f"bcr sweep: 4 cells (pointmass, bcr, {runs} runs x {steps} steps, seeds 0-3), "
          "local engine, one torch thread per worker; wall time including worker start-up")
    seconds = {1: [], 2: []}
    for workers in (1, 2) * repeats:  # interleaved, so a burst of other load hits both
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        with tempfile.TemporaryDirectory(prefix="bcr-bench-sweep-") as out:
            start = time.perf_counter()
            report = run_sweep(plan, out, LocalEngine(workers), quiet=True)
            seconds[workers].append(time.perf_counter() - start)
            cells = sum(json.loads(path.read_text())["wall_seconds"]
                        for path in Path(out).glob("cells/*/results.json"))
        if report.failed:
            raise RuntimeError(f"benchmark cell failed: {report.failed[0]['error']}")
        print(f"workers={workers}: {seconds[workers][-1]:7.2f} s   cells {cells:6.2f} s in all   "
              f"(1-minute load average before: {load:.2f})")
    best = {w: min(times) for w, times in seconds.items()}
    print(f"best of {repeats}: 1 worker {best[1]:.2f} s, 2 workers {best[2]:.2f} s; 2 workers / "
          f"1 worker: {best[2] / best[1]:.2f}x (target <= 0.60x; other jobs on the cores slow "
          "the 2-worker sweep most)")
