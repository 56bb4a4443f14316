"""The experiments of ``bcr reproduce``: one after another, or in ``--jobs N`` worker processes.

Each experiment is one unit of work (its config and folder: its own lock, checkpoints,
traces and figures), so workers never share a file. A worker is a fresh (spawned) Python
process that runs :func:`~bcr_torch.running.experiment.run_experiment` and
:func:`~bcr_torch.running.plots.plot_folder` exactly as the serial loop does, with the parent's
torch thread count (``--threads``, default 1); an experiment's numbers depend only on its config
and seed, never on the process that computed it, so the results (and the printed table) are
those of the serial run.

Scheduling: the longest experiments (runs x steps x controllers) start first, at most one
unit per idle worker; the results come back in the order of the units.

Ctrl-C: a worker inside a simulation saves its checkpoint and stops (as the serial run);
one outside it stops where it is (every file written is whole); no new experiment starts.
The parent waits for its workers, then reports as the serial run does (exit code 130).
"""

from __future__ import annotations

import concurrent.futures as futures
import contextlib
import multiprocessing
import os
import signal
import sys
import threading
import time
import warnings
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from bcr_torch.running.config import ExperimentConfig

__all__ = ["WorkerDied", "run_experiments"]


class WorkerDied(Exception):
    """A worker process ended without a result (killed, or out of memory)."""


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
        InputError: ``jobs`` is not an integer >= 1; any error of a unit, as the serial run
            raises it (the other workers are stopped first, their checkpoints saved).
        Interrupted, KeyboardInterrupt: Ctrl-C, as in the serial run.
        WorkerDied: a worker process died; the pool then ends the others too (they resume
            from their last periodic checkpoint).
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


def _work(cfg: ExperimentConfig, folder: Path) -> tuple[str, object]:
    """One unit in a worker: ``("done", results)`` or ``("interrupted", message)``;
    other errors propagate to the parent."""
    from bcr_torch.running.simulate import Interrupted

    fired = [False]

    def first_interrupt_only(signum, frame):
        # A terminal's Ctrl-C and the parent's copy of it arrive both: the first stops the
        # unit, a later one (or one while an interruption unwinds: the simulation's own
        # handler took the first) must not break the unwinding, e.g. a checkpoint's message.
        unwinding = isinstance(sys.exc_info()[1], (Interrupted, KeyboardInterrupt))
        if not (fired[0] or unwinding):
            fired[0] = True
            raise KeyboardInterrupt
        fired[0] = True

    previous = signal.signal(signal.SIGINT, first_interrupt_only)
    try:
        try:
            return "done", _run_unit(cfg, folder, quiet=True)
        finally:
            # From here on a late Ctrl-C (the parent's copy of the terminal's) is ignored: it
            # must not replace the unit's answer, e.g. the message naming its checkpoint.
            signal.signal(signal.SIGINT, signal.SIG_IGN)
    except Interrupted as stop:
        return "interrupted", str(stop)
    except KeyboardInterrupt:
        return "interrupted", None
    finally:
        signal.signal(signal.SIGINT, previous)


def _start_worker(threads: int) -> None:
    """Worker set-up: Ctrl-C ignored while idle (a running unit handles it), the parent's
    torch threads, warnings as one stderr line (as the CLI shows them)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    import torch

    torch.set_num_threads(threads)
    warnings.simplefilter("always", UserWarning)
    warnings.showwarning = _one_line_warning


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"bcr: warning: {message}", file=sys.stderr, flush=True)


def _weight(cfg: ExperimentConfig) -> int:
    return cfg.runs * cfg.steps * len(cfg.controllers)


def _run_parallel(units, workers: int, quiet: bool) -> list[dict]:
    import torch

    order = sorted(range(len(units)), key=lambda i: -_weight(units[i][0]))  # stable sort
    results: list[dict | None] = [None] * len(units)
    pool = futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                       initializer=_start_worker,
                                       initargs=(torch.get_num_threads(),))
    running: dict[futures.Future, int] = {}
    run = _Outcome(pool, time.perf_counter(), quiet)
    try:
        pending = list(order)
        while pending or running:
            while pending and len(running) < workers and not run.stopping:
                i = pending.pop(0)
                with _sigint_blocked():  # a worker starts with Ctrl-C blocked (inherited)
                    running[pool.submit(_work, *units[i])] = i
            if not running:
                break
            try:
                done, _ = futures.wait(running, return_when=futures.FIRST_COMPLETED)
            except KeyboardInterrupt:
                run.stop(KeyboardInterrupt())
                continue
            for future in done:
                i = running.pop(future)
                results[i] = run.collect(future, units[i][0].name)
    except BaseException:
        _interrupt_workers(pool)
        raise
    finally:
        _shutdown(pool)
    run.raise_if_stopped()
    return results


class _Outcome:
    """What the finished units said: results, or the first error or interruption (raised
    once every worker has ended) and the checkpoints the interrupted ones saved."""

    def __init__(self, pool, started: float, quiet: bool):
        self.pool, self.started, self.quiet = pool, started, quiet
        self.stopping: list[BaseException] = []
        self.stopped_at: list[str] = []

    def stop(self, reason: BaseException) -> None:
        """Remember the first reason; Ctrl-C to the workers (they save their state)."""
        if self.stopping:  # the workers have had their Ctrl-C; a second one is noise
            return
        self.stopping.append(reason)
        _interrupt_workers(self.pool)

    def collect(self, future: futures.Future, name: str) -> dict | None:
        try:
            status, value = future.result()
        except BrokenProcessPool:
            raise WorkerDied(f"the worker process running {name} died (killed, or out of "
                             "memory?); run the same command again to resume") from None
        except KeyboardInterrupt:  # a Ctrl-C that reached the worker between its handlers
            self.stop(KeyboardInterrupt())
            return None
        except Exception as error:  # the unit's own error: stop the others first
            self.stop(error)
            return None
        if status == "interrupted":
            if value:
                self.stopped_at.append(f"{name}: {value}")
            self.stop(KeyboardInterrupt())
            return None
        if not self.quiet:
            print(f"bcr: {name} done ({time.perf_counter() - self.started:.0f} s)",
                  file=sys.stderr, flush=True)
        return value

    def raise_if_stopped(self) -> None:
        if not self.stopping:
            return
        reason = self.stopping[0]
        if isinstance(reason, KeyboardInterrupt) and self.stopped_at:
            from bcr_torch.running.simulate import Interrupted

            raise Interrupted("; ".join(self.stopped_at))
        raise reason


def _interrupt_workers(pool: futures.ProcessPoolExecutor) -> None:
    """Ctrl-C to every worker (a second one, after the terminal's, is ignored there)."""
    for process in list(getattr(pool, "_processes", {}).values()):
        if process.is_alive() and process.pid is not None:
            try:
                os.kill(process.pid, signal.SIGINT)
            except ProcessLookupError:
                pass


def _shutdown(pool: futures.ProcessPoolExecutor) -> None:
    """Wait for the workers to end, Ctrl-C ignored meanwhile (they are saving their state)."""
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        pool.shutdown(wait=True, cancel_futures=True)
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def _sigint_blocked():
    """SIGINT blocked in this thread for the block (POSIX; a no-op elsewhere): a process
    spawned meanwhile inherits the mask, so a Ctrl-C while it starts cannot kill it before
    :func:`_start_worker` has set it to ignore Ctrl-C while idle."""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)
