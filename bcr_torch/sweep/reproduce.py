"""The experiments of ``bcr reproduce``: one after another, or on ``--jobs N`` workers.

Each experiment is one unit of work (its config and folder: its own lock, checkpoints,
traces and figures), so workers never share a file. In parallel the units run on the sweep's
:class:`~bcr_torch.sweep.engines.LocalEngine`, the project's one worker pool, through its one
loop (:func:`~bcr_torch.sweep.engines.drive`): a reproduction is a sweep of its experiments.
A worker runs :func:`~bcr_torch.running.experiment.run_experiment` and
:func:`~bcr_torch.running.plots.plot_folder` exactly as the serial loop does, with the
caller's torch thread count (``--threads``, default 1); an experiment's numbers depend only on
its config and seed, never on the process that computed it, so the results (and the printed
table) are those of the serial run.

Scheduling: the longest experiments (runs x steps x controllers) start first, at most one
unit per idle worker; the results come back in the order of the units.

Ctrl-C: the workers sit in their own process group, so the terminal's Ctrl-C reaches this
process alone; it passes one to each running worker, whose simulation saves its checkpoint
and stops (as the serial run); no new experiment starts, and the call raises
:class:`~bcr_torch.errors.Interrupted` naming the saved checkpoints. A unit that
fails or whose worker dies stops the others the same way.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from pathlib import Path

from bcr_torch.errors import ExperimentFailed, WorkerDied
from bcr_torch.running.config import ExperimentConfig

__all__ = ["ExperimentFailed", "WorkerDied", "run_experiments"]


def run_experiments(units: list[tuple[ExperimentConfig, Path]], jobs: int = 1,
                    quiet: bool = False) -> list[dict]:
    """Run and plot every ``(config, folder)`` unit; return their results dicts in order.

    Args:
        units: the experiments, each with its output folder.
        jobs: worker processes (>= 1); 1 runs the units one after another in this process.
            Workers are spawned, so they import the caller's main module: a script that
            calls this with ``jobs > 1`` needs the ``if __name__ == "__main__":`` guard.
        quiet: no progress bars (serial) or progress lines (workers).

    Raises:
        InputError: ``jobs`` is not an integer >= 1; serially, any error of a unit.
        ExperimentFailed: in parallel, a unit raised (the others were stopped first, their
            checkpoints saved).
        Interrupted, KeyboardInterrupt: Ctrl-C, as in the serial run.
        WorkerDied: a worker process died; the others were stopped (they resume from their
            checkpoints).
    """
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        from bcr_torch.errors import InputError

        raise InputError(f"--jobs must be an integer >= 1, got {jobs!r}")
    if jobs == 1 or len(units) <= 1:
        return [_run_unit(cfg, folder, quiet) for cfg, folder in units]
    return _run_parallel(units, min(jobs, len(units)), quiet)


def _run_unit(cfg: ExperimentConfig, folder: Path, quiet: bool) -> dict:
    from bcr_torch.running.experiment import run_experiment
    from bcr_torch.running.plots import plot_folder

    results = run_experiment(cfg, folder, quiet=quiet, threads=None)
    plot_folder(folder)
    return results


def reproduce_unit(config: dict, folder: Path) -> dict:
    """The worker's runner: the experiment ``config`` into ``folder``, then its figures; the
    results dict comes back to the caller (the serial run's, to the bit)."""
    from bcr_torch.running.config import from_dict

    return _run_unit(from_dict(ExperimentConfig, config).validate(), folder, quiet=True)


def _weight(cfg: ExperimentConfig) -> int:
    return cfg.runs * cfg.steps * len(cfg.controllers)


def _run_parallel(units, workers: int, quiet: bool) -> list[dict]:
    import torch

    from bcr_torch.sweep.cell import DONE, INTERRUPTED, CellTask
    from bcr_torch.sweep.engines import DIED, LocalEngine, drive

    order = sorted(range(len(units)), key=lambda i: -_weight(units[i][0]))  # stable sort
    index = {str(i): i for i in order}
    results: list[dict | None] = [None] * len(units)
    started = time.perf_counter()
    stopped_at: list[str] = []
    failure: list[Exception] = []

    def settle(task: CellTask, outcome, pending) -> bool:
        i = index[task.cell_id]
        name = units[i][0].name
        for message in outcome.warnings:
            print(f"bcr: warning: {message} ({name})", file=sys.stderr, flush=True)
        if outcome.status == DONE:
            results[i] = outcome.value
            if not quiet:
                print(f"bcr: {name} done ({time.perf_counter() - started:.0f} s)",
                      file=sys.stderr, flush=True)
            return False
        if outcome.status == INTERRUPTED:
            if outcome.detail:
                stopped_at.append(f"{name}: {outcome.detail}")
            return True
        if outcome.error and outcome.error.startswith(DIED):
            failure.append(WorkerDied(f"the worker process running {name} died (killed, or "
                                      "out of memory?); run the same command again to resume"))
        else:
            failure.append(ExperimentFailed(f"{name}: {outcome.error}"))
        return True

    tasks = deque(CellTask(str(i), units[i][0].to_dict(), str(units[i][1])) for i in order)
    with LocalEngine(workers, threads=torch.get_num_threads()) as engine:
        ending = drive(engine, tasks, reproduce_unit, settle)
    if failure:
        raise failure[0]
    if ending is not None:
        import signal

        from bcr_torch.errors import Interrupted, Terminated

        if stopped_at:
            raise Interrupted("; ".join(stopped_at),
                              signal.SIGTERM if ending == "terminated" else signal.SIGINT)
        raise Terminated if ending == "terminated" else KeyboardInterrupt
    return results
