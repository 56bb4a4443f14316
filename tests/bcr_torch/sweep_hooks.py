"""Cell runners for the sweep tests that fail on purpose. They run inside worker processes, so
they live in an importable module (not in the test file) and take the runner's arguments."""

import os
import threading
import time
from pathlib import Path

from bcr_torch.sweep.cell import run_cell

DOOMED_SEED = 1  # cells of this seed lose their worker


def exit_after_checkpoint(config: dict, folder: Path) -> None:
    """Run the cell as usual, but for seed ``DOOMED_SEED`` end the worker process abruptly
    (``os._exit``, as a segfault or the OOM killer would) once a checkpoint is on disk, so
    the cell is left half done."""
    done = threading.Event()

    def watch():
        while not done.is_set():
            if any(Path(folder).glob("checkpoint*/state_*.pt")):  # a complete save
                os._exit(3)
            time.sleep(0.005)

    if config["seed"] == DOOMED_SEED:
        threading.Thread(target=watch, daemon=True).start()
    try:
        run_cell(config, folder)
    finally:
        done.set()  # the worker lives on to run other cells: stop watching this one


SLOW_START = 4.0  # seconds a cell waits before it runs: a window to try its folder's lock


def slow_start(config: dict, folder: Path) -> None:
    """Run the cell as usual after SLOW_START seconds."""
    time.sleep(SLOW_START)
    run_cell(config, folder)
