"""Where cells run: strategy objects with one small protocol, used by :func:`run_sweep`.

An engine is a context manager with ``slots`` (how many cells may run at once) and three
calls: ``submit(task, runner)`` starts a cell, ``wait()`` blocks until one submitted cell ends
and returns ``(task, outcome)`` with the cell folder already written, and ``interrupt()`` stops
the running cells after Ctrl-C and returns their outcomes. :func:`drive` is the one loop over
them (submit, wait, Ctrl-C), used by ``bcr sweep`` and ``bcr reproduce`` alike; retries,
skipping finished cells and aggregation live in their callers, so every engine behaves the
same way.

- :class:`LocalEngine`: a pool of worker processes on this machine, writing cell folders in
  place. A worker that dies is noticed at once (its process sentinel), its cell is reported as
  failed and a fresh worker takes the next cell.
- :class:`RayEngine`: one Ray task per cell (``num_cpus=1``) on a local instance or a cluster.
  The task runs in a temporary folder on its node and returns the folder's files as data; the
  driver writes them, so the nodes need no shared filesystem. The driver holds the cell
  folder's lock from submit to write-back, as a local worker does while it runs the cell.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import threading
import time
from multiprocessing import connection as mp_connection
from multiprocessing import get_context
from pathlib import Path

from bcr_torch.errors import InputError, OutputError
from bcr_torch.storage.output import LOCK_NAME, FolderLock, clean_temporaries, make_folder
from bcr_torch.sweep.cell import (
    FAILED,
    INTERRUPTED,
    CellOutcome,
    CellTask,
    execute,
    read_tree,
    write_tree,
)

__all__ = ["DIED", "LocalEngine", "RayEngine", "default_workers", "drive", "make_engine"]

# Seconds that running cells get after Ctrl-C to save a checkpoint and report.
INTERRUPT_GRACE = 60.0
# How the error of a cell whose worker process died begins.
DIED = "the worker process died"


def make_engine(name: str, workers: int | None = None, address: str | None = None):
    """The engine called ``name`` (``local`` or ``ray``, as ``--engine`` names them)."""
    if name == "local":
        return LocalEngine(workers)
    if name != "ray":
        raise InputError(f"--engine must be local or ray, got {name!r}")
    try:
        import ray  # noqa: F401
    except ImportError:
        from bcr_torch.sweep.grid import SweepError

        raise SweepError("--engine ray needs Ray: pip install 'bcr-torch[ray]'") from None
    return RayEngine(address, workers)


def drive(engine, pending, runner, settle) -> str | None:
    """Run the :class:`CellTask` s of ``pending`` (a deque) on ``engine`` (entered), at most
    ``engine.slots`` at once: the one submit/wait/Ctrl-C loop of every engine's users.

    ``settle(task, outcome, pending)`` takes each outcome; it may append a retry to
    ``pending``, or return True to stop: the running cells are then interrupted (they save
    their checkpoints) and no new one starts. Ctrl-C does the same; outcomes gathered while
    stopping are settled with ``pending`` None.

    Returns:
        ``"interrupted"`` after Ctrl-C, ``"terminated"`` after SIGTERM (the command line's
        :class:`~bcr_torch.errors.Terminated`), ``"stopped"`` after ``settle`` asked, None once
        every task has ended.
    """
    running, ending = 0, None
    try:
        while pending or running:
            while pending and running < engine.slots:
                engine.submit(pending.popleft(), runner)
                running += 1
            task, outcome = engine.wait()
            running -= 1
            if settle(task, outcome, pending):
                ending = "stopped"
                break
    except KeyboardInterrupt as stop:
        from bcr_torch.errors import Terminated

        ending = "terminated" if isinstance(stop, Terminated) else "interrupted"
    if ending is not None:
        for task, outcome in engine.interrupt():
            settle(task, outcome, None)
    return ending


def default_workers() -> int:
    """The cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class LocalEngine:
    """Cells in ``workers`` processes on this machine (default: one per core).

    Workers are started with ``spawn`` (a fresh interpreter: no torch state or threads
    inherited from the driver) and reused from cell to cell; each cell runs with ``threads``
    torch and BLAS threads (default one). Workers sit in their own process group, so a Ctrl-C
    in the terminal reaches the driver alone, which then sends one SIGINT to each busy worker:
    the cell saves its checkpoint and reports, never half a step.
    """

    name = "local"

    def __init__(self, workers: int | None = None, threads: int = 1):
        if workers is not None and workers < 1:
            raise InputError(f"workers must be >= 1, got {workers}")
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise InputError(f"threads must be an integer >= 1, got {threads!r}")
        self.slots = workers or default_workers()
        self.threads = threads
        self._context = get_context("spawn")
        self._idle: list[_Worker] = []
        self._busy: dict[_Worker, CellTask] = {}

    def __enter__(self) -> LocalEngine:
        return self

    def __exit__(self, *exc) -> None:
        for worker in [*self._idle, *self._busy]:
            worker.stop()
        self._idle.clear()
        self._busy.clear()

    def submit(self, task: CellTask, runner) -> None:
        worker = self._idle.pop() if self._idle else _Worker(self._context)
        try:
            worker.conn.send((runner, task, self.threads))
        except (BrokenPipeError, EOFError, OSError):  # it died while idle: start another
            worker.stop()
            worker = _Worker(self._context)
            worker.conn.send((runner, task, self.threads))
        self._busy[worker] = task

    def wait(self, timeout: float | None = None) -> tuple[CellTask, CellOutcome] | None:
        """The next cell to end (``None`` only if ``timeout`` passes first)."""
        if not self._busy:
            raise RuntimeError("wait() with no cell running")
        handles = {}
        for worker in self._busy:
            handles[worker.conn] = worker
            handles[worker.process.sentinel] = worker
        ready = mp_connection.wait(list(handles), timeout)
        if not ready:
            return None
        # A result on the pipe counts before a dead process: it may have exited just after.
        pipes = [handles[r] for r in ready if r is handles[r].conn]
        worker = pipes[0] if pipes else handles[ready[0]]
        task = self._busy.pop(worker)
        outcome = worker.receive()
        if outcome is None:
            outcome = CellOutcome(FAILED, error=f"{DIED} ({worker.death()}) while running "
                                                "the cell")
            worker.stop()
        else:
            self._idle.append(worker)
        return task, outcome

    def interrupt(self) -> list[tuple[CellTask, CellOutcome]]:
        for worker in self._busy:
            worker.signal(signal.SIGINT)
        ended = []
        deadline = time.monotonic() + INTERRUPT_GRACE
        while self._busy and (left := deadline - time.monotonic()) > 0:
            result = self.wait(timeout=left)
            if result is None:
                break
            ended.append(result)
        for worker, task in list(self._busy.items()):  # past the grace period: stop them
            worker.stop()
            ended.append((task, CellOutcome(INTERRUPTED, error="stopped after Ctrl-C")))
        self._busy.clear()
        return ended


class _Worker:
    """One worker process and the driver's end of its pipe."""

    def __init__(self, context):
        self.conn, child = context.Pipe()
        self.process = context.Process(target=_worker_main, args=(child,), daemon=True,
                                       name="bcr-sweep-worker")
        # Started with Ctrl-C blocked (the mask is inherited): a terminal's Ctrl-C while it
        # starts, still in the driver's process group, cannot kill it; it unblocks once in
        # its own group.
        with _sigint_blocked():
            self.process.start()
        child.close()  # the driver keeps one end: the pipe reports EOF when the worker dies

    def receive(self) -> CellOutcome | None:
        try:
            return self.conn.recv() if self.conn.poll() else None
        except (EOFError, OSError):
            return None

    def death(self) -> str:
        self.process.join(timeout=5)
        code = self.process.exitcode
        if code is not None and code < 0:
            return f"killed by {signal.Signals(-code).name}"
        return f"exit code {code}"

    def signal(self, signum: int) -> None:
        try:
            os.kill(self.process.pid, signum)
        except ProcessLookupError:
            pass

    def stop(self) -> None:
        try:
            self.conn.send(None)
        except (BrokenPipeError, EOFError, OSError):
            pass
        self.process.join(timeout=2)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
        self.conn.close()


# A worker whose driver died (kill -9, SIGTERM) stops its cell like a Ctrl-C (the checkpoint is
# saved) and exits; it checks this often, and gives the cell this long to save.
ORPHAN_POLL, ORPHAN_GRACE = 0.5, 30.0


def _exit_when_orphaned(driver: int) -> None:
    """Watch the parent (a daemon thread): once it is gone, Ctrl-C this process (again every
    few seconds: one that lands in an import can be lost), then exit."""
    while os.getppid() == driver:
        time.sleep(ORPHAN_POLL)
    deadline = time.monotonic() + ORPHAN_GRACE
    while time.monotonic() < deadline:
        signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)
        time.sleep(2.0)
    os._exit(1)  # the cell did not stop in time; its last checkpoint stays


def _worker_main(conn) -> None:
    """A local worker: run the cells the driver sends until it sends ``None`` or goes away."""
    os.setpgrp()  # the terminal's Ctrl-C goes to the driver only; it forwards one SIGINT
    # The driver's stop arrives as SIGINT even where the driver itself inherited SIGINT as
    # ignored (a background job): the worker must hear it.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    threading.Thread(target=_exit_when_orphaned, args=(os.getppid(),), daemon=True).start()
    while True:
        try:
            message = conn.recv()
        except KeyboardInterrupt:  # the driver's SIGINT arrived just after the cell ended
            continue
        except (EOFError, OSError):  # the driver is gone
            return
        if message is None:
            return
        runner, task, threads = message
        try:
            outcome = execute(runner, task, Path(task.folder), threads)
        except KeyboardInterrupt:  # the driver's SIGINT as execute returned: the cell ended
            outcome = CellOutcome(INTERRUPTED, error="interrupted")
        # The cell has ended: a late SIGINT (the driver's, sent while it had not yet read the
        # outcome) must not break the report; the next cell's run takes Ctrl-C again.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            conn.send(outcome)
        except OSError:  # BrokenPipeError: the driver is gone; nothing to report to
            return
        finally:
            signal.signal(signal.SIGINT, signal.default_int_handler)


@contextlib.contextmanager
def _sigint_blocked():
    """SIGINT blocked in this thread for the block (POSIX; a no-op elsewhere)."""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


class RayEngine:
    """Cells as Ray tasks (``num_cpus=1`` each).

    Args:
        address: ``"auto"`` or ``"HOST:PORT"`` joins a running cluster (``ray start --head``);
            ``None`` starts a local Ray instance with ``workers`` CPUs and shuts it down at the
            end. If Ray is already initialised in this process, that instance is used as it
            is and left running.
        workers: cells in flight at once; default the cluster's CPUs.

    Every node needs the same bcr-torch installed (``pip install 'bcr-torch[ray]'``). A task
    gets the cell folder's files (checkpoints of an interrupted run) as data, runs in a
    temporary folder on its node and returns every file, which the driver writes.
    """

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None):
        if workers is not None and workers < 1:
            raise InputError(f"workers must be >= 1, got {workers}")
        self.address = address
        self.workers = workers
        self.slots = workers or 1
        self._started = False
        # ref -> (task, its folder's held FolderLock, the file names sent to the task)
        self._refs: dict = {}
        self._ready: list[tuple[CellTask, CellOutcome]] = []  # ended at submit (busy folder)

    def __enter__(self) -> RayEngine:
        import ray

        if not ray.is_initialized():
            if self.address:
                _check_reachable(self.address)
                try:
                    ray.init(address=self.address)
                except Exception as error:  # ConnectionError (no cluster), ValueError, ...
                    first = (str(error).strip().splitlines() or [type(error).__name__])[0]
                    raise InputError(f"--address {self.address}: cannot join a Ray cluster "
                                     f"({first[:200]}); start one with `ray start --head` or "
                                     "leave --address out for a local instance") from None
            else:
                ray.init(num_cpus=self.workers or default_workers(), include_dashboard=False)
            self._started = True
        if self.workers is None:
            self.slots = max(1, int(ray.cluster_resources().get("CPU", 1)))
        # Ray retries tasks of dead workers on its own by default; the driver's --retries
        # counts attempts instead, the same for every engine.
        self._remote = ray.remote(num_cpus=1, max_retries=0)(_portable_cell)
        return self

    def __exit__(self, *exc) -> None:
        import ray

        for ref in self._refs:
            ray.cancel(ref, force=True)
        self._release_all()
        self._ready.clear()
        if self._started:
            ray.shutdown()
            self._started = False

    def submit(self, task: CellTask, runner) -> None:
        """Lock the cell folder (a ``bcr run`` into it meanwhile is refused, and a busy one
        fails this cell, as on the local engine), then send its files to a task."""
        try:
            lock = FolderLock(make_folder(task.folder))
            lock.__enter__()
        except (InputError, OutputError) as error:  # FolderBusy, or a folder or lock not made
            self._ready.append((task, CellOutcome(FAILED, error=f"{type(error).__name__}: "
                                                              f"{error}")))
            return
        try:
            clean_temporaries(lock.folder)
            files = read_tree(lock.folder)
            ref = self._remote.remote(runner, task, files)
        except BaseException:
            lock.__exit__(None, None, None)
            raise
        self._refs[ref] = (task, lock, set(files))

    def wait(self, timeout: float | None = None) -> tuple[CellTask, CellOutcome] | None:
        import ray

        if self._ready:
            return self._ready.pop(0)
        if not self._refs:
            raise RuntimeError("wait() with no cell running")
        done, _ = ray.wait(list(self._refs), num_returns=1, timeout=timeout)
        if not done:
            return None
        try:  # the ref stays in _refs until its result is in hand: a Ctrl-C here loses nothing
            outcome = ray.get(done[0])
        except ray.exceptions.TaskCancelledError:
            outcome = CellOutcome(INTERRUPTED, error="cancelled after Ctrl-C")
        except ray.exceptions.RayError as error:  # the worker died, a node was lost, ...
            text = " ".join(str(error).split())[:300]
            outcome = CellOutcome(FAILED, error=f"the Ray task failed ({type(error).__name__}: "
                                                f"{text})")
        task, lock, sent = self._refs.pop(done[0])
        try:
            if outcome.files is not None:  # under the lock: removes only what it sent
                write_tree(Path(task.folder), outcome.files, remove=sent)
                outcome.files = None
        finally:
            lock.__exit__(None, None, None)
        return task, outcome

    def _release_all(self) -> None:
        """Cancelled cells: release their folders' locks (the driver held them)."""
        for _, lock, _ in self._refs.values():
            lock.__exit__(None, None, None)
        self._refs.clear()

    def interrupt(self) -> list[tuple[CellTask, CellOutcome]]:
        import ray

        for ref in self._refs:
            ray.cancel(ref)  # a KeyboardInterrupt in the task: it returns its checkpoints
        ended = []
        deadline = time.monotonic() + INTERRUPT_GRACE
        while self._refs and (left := deadline - time.monotonic()) > 0:
            result = self.wait(timeout=left)
            if result is None:
                break
            ended.append(result)
        for ref, (task, _, _) in list(self._refs.items()):
            ray.cancel(ref, force=True)
            ended.append((task, CellOutcome(INTERRUPTED, error="stopped after Ctrl-C")))
        self._release_all()
        ended.extend(self._ready)
        self._ready.clear()
        return ended


CONNECT_TIMEOUT = 10.0  # seconds to reach a cluster's HOST:PORT before giving up


def _check_reachable(address: str) -> None:
    """A ``HOST:PORT`` address that does not answer is one line within CONNECT_TIMEOUT, not
    ``ray.init`` waiting minutes for a head node that is not there."""
    if address == "auto" or "://" in address:
        return  # Ray resolves these itself (and fails fast when nothing is running)
    host, _, port = address.rpartition(":")
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), CONNECT_TIMEOUT).close()
    except (OSError, ValueError) as error:
        raise InputError(f"--address {address}: no Ray cluster answers there "
                         f"({getattr(error, 'strerror', None) or error}); expected HOST:PORT of "
                         "a head node started with `ray start --head`") from None


CELL_PREFIX = "bcr-cell-"  # the temporary folders of Ray tasks
ABANDONED_AGE = 60.0  # seconds; younger folders may belong to a task that is starting


def _portable_cell(runner, task: CellTask, files: dict[str, bytes]) -> CellOutcome:
    """A Ray task: the cell in a temporary folder seeded with ``files``; returns its files.

    The folder is locked while the task runs; a task that was killed (``ray.cancel(force=
    True)``, a lost worker) cannot remove its folder, so each task first removes the folders
    of dead ones on its node."""
    import tempfile

    remove_abandoned_cells(Path(tempfile.gettempdir()))
    with tempfile.TemporaryDirectory(prefix=CELL_PREFIX) as tmp, FolderLock(tmp):
        folder = Path(tmp) / task.cell_id
        folder.mkdir()
        (folder / LOCK_NAME).touch()  # the cell's folder, as on the driver (locks never travel)
        write_tree(folder, files)
        outcome = execute(runner, task, folder)
        outcome.files = read_tree(folder)
    return outcome


def remove_abandoned_cells(root: Path) -> list[Path]:
    """Remove the ``bcr-cell-*`` folders under ``root`` whose task is gone: older than
    ABANDONED_AGE and with a lock nobody holds (a held ``flock`` refuses a second open file,
    in this process too). Returns what was removed."""
    import fcntl
    import shutil

    removed = []
    now = time.time()
    for folder in root.glob(f"{CELL_PREFIX}*"):
        try:
            if folder.is_symlink() or not folder.is_dir() or \
                    now - folder.stat().st_mtime < ABANDONED_AGE:
                continue
            lock = folder / LOCK_NAME
            if lock.is_symlink():
                continue  # not a folder this code made: left alone
            if lock.exists():
                fd = os.open(lock, os.O_RDONLY | os.O_NOFOLLOW)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    continue  # a live task holds it
                finally:
                    os.close(fd)
            shutil.rmtree(folder)
            removed.append(folder)
        except OSError:
            continue  # another task removed it first, or it is not ours to remove
    return removed
