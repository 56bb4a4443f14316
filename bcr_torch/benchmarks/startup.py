"""``bcr bench startup``: how long ``bcr --help`` and ``bcr list`` take to start, against
``python -c "import torch"`` (the floor: every command but ``--help`` needs torch).

Each is a fresh interpreter, timed interleaved (torch, help, list, torch, ...), best of
``ROUNDS`` rounds, so load on the machine hits all three alike. The target: within 1.2x of
the torch import.
"""

from __future__ import annotations

import subprocess
import sys
import time

ROUNDS, QUICK_ROUNDS = 7, 3
TARGET = 1.2
COMMANDS = {
    "import torch": [sys.executable, "-c", "import torch"],
    "bcr --help": [sys.executable, "-m", "bcr_torch.cli", "--help"],
    "bcr list": [sys.executable, "-m", "bcr_torch.cli", "list"],
}


def measure(rounds: int) -> dict[str, float]:
    """Best wall seconds of each command over ``rounds`` interleaved rounds."""
    best = dict.fromkeys(COMMANDS, float("inf"))
    for _ in range(rounds):
        for name, argv in COMMANDS.items():
            start = time.perf_counter()
            subprocess.run(argv, check=True, stdout=subprocess.DEVNULL)
            best[name] = min(best[name], time.perf_counter() - start)
    return best


def main(quick: bool = False) -> None:
    rounds = QUICK_ROUNDS if quick else ROUNDS
    best = measure(rounds)
    floor = best["import torch"]
    print(f"start-up, best of {rounds} interleaved rounds (fresh interpreters)")
    for name, seconds in best.items():
        ratio = seconds / floor
        verdict = "" if name == "import torch" else \
            f"  (target <= {TARGET}x: {'met' if ratio <= TARGET else 'NOT met'})"
        print(f"  {name:<14} {seconds:6.2f} s  {ratio:5.2f}x{verdict}")
