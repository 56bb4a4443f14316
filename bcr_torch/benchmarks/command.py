"""``bcr bench command``: where the time of one ``bcr run`` goes, against its floor.

The command is issue 36's: ``bcr run pointmass --runs 100 --steps 2000 --controllers bcr
--backend kalman --out DIR`` (``--quick``: 20 runs x 500 steps). Its floor is a fresh
interpreter's ``import torch`` plus the run's own simulation time (``wall_seconds_by_controller``
in its results.json). Each setting of ``--figures`` (all, summary, none) and the torch import
are timed in fresh interpreters, interleaved, best of ``ROUNDS``; the target is the whole
command within 1.3x of the floor with the default figures (all).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROUNDS, QUICK_ROUNDS = 3, 2
TARGET = 1.3
FIGURES = ("all", "summary", "none")


def _command(out: Path, figures: str, quick: bool) -> list[str]:
    runs, steps = ("20", "500") if quick else ("100", "2000")
    return [sys.executable, "-m", "bcr_torch.cli", "--threads", "1", "run", "pointmass",
            "--runs", runs, "--steps", steps, "--controllers", "bcr", "--backend", "kalman",
            "--quiet", "--figures", figures, "--out", str(out)]


def measure(rounds: int, quick: bool) -> dict:
    """Best wall seconds of ``import torch`` and of the command per figures setting, and the
    simulation seconds the fastest run of each recorded."""
    best = {"import torch": float("inf"), **{f: float("inf") for f in FIGURES}}
    simulation = dict.fromkeys(FIGURES, float("inf"))
    with tempfile.TemporaryDirectory(prefix="bcr-bench-command-") as folder:
        for _ in range(rounds):
            start = time.perf_counter()
            subprocess.run([sys.executable, "-c", "import torch"], check=True)
            best["import torch"] = min(best["import torch"], time.perf_counter() - start)
            for figures in FIGURES:
                out = Path(folder) / figures
                shutil.rmtree(out, ignore_errors=True)  # a fresh run, not a resume
                start = time.perf_counter()
                subprocess.run(_command(out, figures, quick), check=True,
                               stdout=subprocess.DEVNULL)
                seconds = time.perf_counter() - start
                if seconds < best[figures]:
                    best[figures] = seconds
                    results = json.loads((out / "results.json").read_text())
                    simulation[figures] = sum(results["wall_seconds_by_controller"].values())
    return {"best": best, "simulation": simulation}


def main(quick: bool = False) -> None:
    from bcr_torch.running.runtime import thread_counts

    rounds = QUICK_ROUNDS if quick else ROUNDS
    measured = measure(rounds, quick)
    best, simulation = measured["best"], measured["simulation"]
    size = "20 runs x 500 steps" if quick else "100 runs x 2000 steps"
    print(f"bcr run pointmass ({size}, bcr, kalman, --out), best of {rounds} interleaved "
          f"rounds, fresh interpreters; {thread_counts()} in this process, the command runs "
          "with --threads 1")
    print(f"  import torch            {best['import torch']:6.2f} s")
    for figures in FIGURES:
        floor = best["import torch"] + simulation[figures]
        ratio = best[figures] / floor
        verdict = f"  (target <= {TARGET}x: {'met' if ratio <= TARGET else 'NOT met'})" \
            if figures == "all" else ""
        print(f"  --figures {figures:<8} {best[figures]:6.2f} s, simulation "
              f"{simulation[figures]:5.2f} s, floor {floor:5.2f} s: {ratio:4.2f}x{verdict}")
