"""Run a planned sweep on an engine: skip finished cells, retry failures, aggregate.

The sweep folder holds ``sweep.json`` (the plan), ``cells/<id>/`` (one ``bcr run`` folder per
cell), ``sweep.csv`` and ``summary.json``. Running the same sweep again skips every cell with a
``results.json`` and lets ``run_experiment`` resume the others from their traces and
checkpoints, so a crash, a Ctrl-C or a failed cell costs only the work not yet saved.
"""

from __future__ import annotations

import json
import warnings
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from bcr_torch.errors import Interrupted
from bcr_torch.running.config import saved_config
from bcr_torch.running.progress import progress_bar
from bcr_torch.storage.manifest import forget_results, manifest_changed, manifest_problem
from bcr_torch.storage.output import FolderLock, make_folder, no_link, write_text
from bcr_torch.sweep.aggregation import aggregate, cell_results_problem
from bcr_torch.sweep.cell import DONE, FAILED, INTERRUPTED, CellTask, run_cell
from bcr_torch.sweep.engines import LocalEngine, drive
from bcr_torch.sweep.grid import SweepError, SweepPlan

__all__ = ["SweepReport", "run_sweep"]


@dataclass
class SweepReport:
    """What one call of :func:`run_sweep` did.

    Attributes:
        skipped: ids of the cells already finished before this call.
        ran: ids of the cells finished by this call.
        failed: one dict per cell that failed its last attempt (``cell``, ``seed``,
            ``settings``, ``attempts``, ``error``, ``traceback``).
        summary: the contents of ``summary.json``.
    """

    skipped: list[str] = field(default_factory=list)
    ran: list[str] = field(default_factory=list)
    failed: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)


def run_sweep(plan: SweepPlan, out: str | Path, engine=None, retries: int = 1,
              quiet: bool = False, runner=run_cell) -> SweepReport:
    """Run every unfinished cell of ``plan`` into ``out/cells/<id>/`` and aggregate.

    Args:
        plan: from :func:`~bcr_torch.sweep.plan_sweep`.
        out: the sweep folder (created; reused to resume).
        engine: a :class:`LocalEngine` (default, one worker per core) or :class:`RayEngine`.
        retries: extra attempts for a cell that raises or whose worker dies; after the last
            one it is recorded in ``summary.json`` and the others go on.
        quiet: no progress bar.
        runner: ``runner(config_dict, folder)`` runs one cell on a worker; it must be
            importable there (a module-level function). The default is ``bcr run``'s path.

    Returns:
        a :class:`SweepReport`.

    Raises:
        SweepError: a cell folder holds a run of a different config.
        Interrupted: after Ctrl-C, once the running cells saved their checkpoints and the
            aggregate of the finished cells was written; the same call continues.
    """
    if retries < 0:
        raise SweepError(f"--retries must be >= 0, got {retries}")
    out = make_folder(out)
    with FolderLock(out):  # one driver per sweep folder; cells lock their own folders too
        return _run_sweep(plan, out, engine or LocalEngine(), retries, quiet, runner)


def _run_sweep(plan, out: Path, engine, retries: int, quiet: bool, runner) -> SweepReport:
    report = SweepReport()
    todo = []
    no_link(out / "cells", "the sweep's cells folder")
    for cell in plan.cells:
        folder = no_link(out / "cells" / cell.id, "cell folder")
        if _finished(folder, cell.config):
            report.skipped.append(cell.id)
        else:
            todo.append(CellTask(cell.id, cell.config, str(folder)))
    (out / "cells").mkdir(parents=True, exist_ok=True)
    plan_dict = plan.to_dict()
    write_text(out / "sweep.json", json.dumps(plan_dict, indent=2))
    cells = {c.id: c for c in plan.cells}
    cell_warnings: dict[str, list[str]] = {}
    bar = _progress(len(plan.cells), len(report.skipped), quiet)

    def settle(task: CellTask, outcome, pending) -> None:
        for message in outcome.warnings:
            cell_warnings.setdefault(message, []).append(task.cell_id)
        if outcome.status == INTERRUPTED and pending is not None:
            # A SIGINT that reached one cell but not the driver: a failed attempt, whose
            # checkpoints the next attempt resumes from.
            outcome.status, outcome.error = FAILED, "the cell was interrupted (SIGINT) on its own"
        if outcome.status == DONE:
            report.ran.append(task.cell_id)
        elif outcome.status == FAILED and pending is not None and task.attempt <= retries:
            pending.append(CellTask(task.cell_id, task.config, task.folder, task.attempt + 1))
            return
        elif outcome.status == FAILED:
            cell = cells[task.cell_id]
            report.failed.append({"cell": cell.id, "seed": cell.seed,
                                  "settings": dict(cell.settings), "attempts": task.attempt,
                                  "error": outcome.error, "traceback": outcome.detail})
        else:  # interrupted: its checkpoints stay for the next call
            return
        if bar is not None:
            bar.update(1)
            bar.set_postfix(failed=len(report.failed), refresh=False)

    interrupted, ending = False, None
    try:
        if todo:
            with engine:
                ending = drive(engine, deque(todo), runner, settle)
                interrupted = ending in ("interrupted", "terminated")
    finally:
        if bar is not None:
            bar.close()
    for message, ids in cell_warnings.items():
        where = ids[0] if len(ids) == 1 else f"{len(ids)} cells, e.g. {ids[0]}"
        warnings.warn(f"{message} ({where})", stacklevel=2)
    report.summary = aggregate(out, plan_dict, report.failed)
    if interrupted:
        done = len(report.skipped) + len(report.ran)
        import signal

        what = "stopped by SIGTERM" if ending == "terminated" else "interrupted"
        raise Interrupted(f"sweep {what} with {done} of {len(plan.cells)} cells finished "
                          f"(sweep.csv and summary.json cover those)",
                          signal.SIGTERM if ending == "terminated" else signal.SIGINT)
    return report


def _finished(folder: Path, config: dict) -> bool:
    """Whether ``folder`` holds this cell's finished run; raises if it holds another config's."""
    saved = folder / "config.json"
    if not saved.exists():
        return False
    try:
        same = (saved_config(json.loads(saved.read_text())["config"])
                == saved_config(json.loads(json.dumps(config))))
    except (OSError, ValueError, KeyError, TypeError):  # ConfigError is a ValueError
        same = False
    others = [p.name for p in folder.iterdir() if p.name != "config.json"]
    if not same and others:
        raise SweepError(f"{folder} holds a run of a different config than this sweep plans for "
                         "it; use another --out or delete that cell folder")
    changed = manifest_changed(folder) if same else None
    if changed:
        # A result file is not what the run wrote: nothing of the folder is reused, its
        # traces included (each verifies itself against damage only, not against an edit).
        warnings.warn(f"{folder} {changed}; the cell is recomputed from its config",
                      stacklevel=3)
        with FolderLock(folder):  # refused (FolderBusy) while a run holds the cell
            forget_results(folder)
        return False
    if not (same and (folder / "results.json").exists()):
        return False
    problem = (cell_results_problem(folder / "results.json", config.get("controllers", []))
               or manifest_problem(folder, required=("config.json", "results.json")))
    if problem:  # rerun: its traces and checkpoints are reused, its results rewritten
        warnings.warn(f"{folder / 'results.json'} {problem}; the cell is run again",
                      stacklevel=3)
        return False
    return True


def _progress(total: int, initial: int, quiet: bool):
    return progress_bar(total, desc="sweep", unit="cell", initial=initial, quiet=quiet)
