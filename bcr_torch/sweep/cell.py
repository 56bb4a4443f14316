"""One cell of a sweep: run it as ``bcr run`` would, and report how it ended as plain data.

Everything here runs on a worker (a local process or a Ray task), so it takes and returns
picklable values only. A cell never raises out of :func:`execute`: an exception, a Ctrl-C or a
missing result becomes a :class:`CellOutcome`, so one bad cell never stops the others.
"""

from __future__ import annotations

import time
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from bcr_torch.storage.output import is_temporary

__all__ = ["CellOutcome", "CellTask", "execute", "read_tree", "run_cell", "write_tree"]

DONE, FAILED, INTERRUPTED = "done", "failed", "interrupted"


@dataclass
class CellTask:
    """What a worker needs to run a cell.

    Attributes:
        cell_id: the cell's folder name under ``DIR/cells``.
        config: the resolved experiment config (``ExperimentConfig.to_dict()``).
        folder: the cell folder on the driver's filesystem (the local engine runs there).
        attempt: 1 for the first try, counting up on retries.
    """

    cell_id: str
    config: dict
    folder: str
    attempt: int = 1


@dataclass
class CellOutcome:
    """How a cell attempt ended.

    Attributes:
        status: ``done``, ``failed`` or ``interrupted`` (Ctrl-C; checkpoints were kept).
        error: one line for a failure (``ValueError: ...``), else ``None``.
        detail: the traceback of a failure, for ``summary.json``.
        seconds: wall time of the attempt on the worker.
        warnings: the warning messages the cell raised, for the driver to show once.
        files: the cell folder's files by relative path (Ray: results travel as data).
        value: what the runner returned (picklable; ``bcr reproduce`` returns the results
            dict, the sweep's runner nothing).
    """

    status: str
    error: str | None = None
    detail: str | None = None
    seconds: float = 0.0
    warnings: list[str] = field(default_factory=list)
    files: dict[str, bytes] | None = None
    value: object = None


def run_cell(config: dict, folder: Path) -> None:
    """The default cell runner: the experiment ``config`` into ``folder``, exactly as
    ``bcr run --out folder`` runs it (config.json, results.json, traces, resumable
    checkpoints); figures are left to ``bcr plot`` on the cell folder.

    ``config`` is a plan cell's: a validated config's ``to_dict()`` (the planner validated
    it, once); it is rebuilt here with its types checked, not validated again."""
    from bcr_torch.running.config import ExperimentConfig, from_dict
    from bcr_torch.running.experiment import run_experiment

    run_experiment(from_dict(ExperimentConfig, config), folder, quiet=True)


def execute(runner: Callable[[dict, Path], object], task: CellTask, folder: Path,
            threads: int = 1) -> CellOutcome:
    """Run ``runner(task.config, folder)`` with ``threads`` torch and BLAS threads and turn
    however it ends into a :class:`CellOutcome` (the runner's return value in ``value``; an
    interruption's message, which names the saved checkpoint, in ``detail``); thread
    settings are restored afterwards."""
    from bcr_torch.errors import Interrupted

    started = time.perf_counter()
    with _threads(threads), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            outcome = CellOutcome(DONE, value=runner(task.config, folder))
        except Interrupted as stop:
            outcome = CellOutcome(INTERRUPTED, error="interrupted", detail=str(stop))
        except KeyboardInterrupt:
            outcome = CellOutcome(INTERRUPTED, error="interrupted")
        except Exception as error:  # a failing cell is data, not a crash
            outcome = CellOutcome(FAILED, error=_one_line(error),
                                  detail=traceback.format_exc(limit=-8))
    outcome.seconds = time.perf_counter() - started
    outcome.warnings = sorted({str(w.message) for w in caught
                               if issubclass(w.category, UserWarning)})
    return outcome


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split()) or "(no message)"
    return f"{type(error).__name__}: {text}"


def _threads(threads: int):
    """Several cells share the cores: each uses ``threads`` torch and BLAS threads, one by
    default (more threads fighting for two cores are many times slower)."""
    from bcr_torch.running.runtime import intra_op_threads

    return intra_op_threads(threads, blas=True)


# Files that belong to whoever holds the folder at the moment, not to the cell's results.
# Lock files and the temporary files of atomic writes (bcr_torch.storage.output) never travel.
_TRANSIENT = (".tmp", ".lock")


def read_tree(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` by relative POSIX path (locks and temp files left out)."""
    folder = Path(folder)
    if not folder.is_dir():
        return {}
    return {path.relative_to(folder).as_posix(): path.read_bytes()
            for path in sorted(folder.rglob("*"))
            if path.is_file() and not path.name.endswith(_TRANSIENT)
            and not is_temporary(path.name)}


def write_tree(folder: Path, files: dict[str, bytes], remove=()) -> None:
    """Write ``files`` under ``folder``, each atomically
    (:func:`bcr_torch.storage.output.write_bytes`:
    synced, then renamed; a killed writer's temporary is removed by the next run of the cell);
    ``results.json`` goes last, so its presence means the cell is complete. Then the names in
    ``remove`` that ``files`` lacks are deleted: only those, so a caller removes what it sent
    and the worker deleted (a checkpoint, once its trace was saved), never a file it did not
    know of."""
    from bcr_torch.storage.output import write_bytes

    folder = Path(folder)
    order = sorted(files, key=lambda name: (name == "results.json", name))
    for name in order:
        target = folder / name
        target.parent.mkdir(parents=True, exist_ok=True)
        write_bytes(target, files[name])
    for name in sorted(set(remove) - set(files)):
        (folder / name).unlink(missing_ok=True)
