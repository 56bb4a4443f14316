"""``bcr reproduce --jobs N``: worker processes give the serial run's numbers and files, and
Ctrl-C stops them as it stops the serial run (checkpoints saved, the same command resumes)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bcr_torch.errors import InputError
from bcr_torch.running.config import load_config
from bcr_torch.storage.output import finite_or_none
from bcr_torch.sweep.reproduce import run_experiments

# Two small experiments, two kinds (indirect and direct), unequal sizes.
SMALL = {"random-plants": ["runs=3", "steps=60", 'controllers=["ce", "bcr", "oracle"]'],
         "direct-massless": ["runs=2", "steps=40", 'controllers=["pi", "bcr"]']}


def _units(root):
    return [(load_config(name, over), root / name) for name, over in SMALL.items()]


def _without_wall_time(results):
    """The results as JSON text (NaN == NaN there) without their wall times."""
    return json.dumps([{k: v for k, v in res.items() if not k.startswith("wall_seconds")}
                       for res in results], sort_keys=True)


def test_two_workers_give_the_serial_results_and_files(tmp_path):
    serial = run_experiments(_units(tmp_path / "serial"), jobs=1, quiet=True)
    parallel = run_experiments(_units(tmp_path / "jobs"), jobs=2, quiet=True)
    assert [r["experiment"] for r in parallel] == list(SMALL)  # in the units' order
    assert _without_wall_time(parallel) == _without_wall_time(serial)
    for name in SMALL:
        a, b = tmp_path / "serial" / name, tmp_path / "jobs" / name
        assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in b.iterdir())
        for trace in a.glob("trace_*.npz"):
            with np.load(trace) as x, np.load(b / trace.name) as y:
                for key in x.files:
                    np.testing.assert_array_equal(x[key], y[key])


@pytest.mark.parametrize("jobs", [0, -2, 1.5, True])
def test_a_bad_jobs_count_is_refused(jobs, tmp_path):
    with pytest.raises(InputError, match="--jobs must be an integer >= 1"):
        run_experiments(_units(tmp_path), jobs=jobs)
    assert not any(tmp_path.iterdir())


# `bcr reproduce --quick` on the two small experiments, long enough to be interrupted.
# Long enough that both units stay in their loops for many seconds after both have written a
# checkpoint, whatever the skew of the workers' start-up: a Ctrl-C sent then lands mid-loop,
# not after both have ended (then the parent, waiting for its workers to exit, ignores it).
QUICK = {"random-plants": 3000, "direct-massless": 2000}
_SCRIPT = f"""
import sys
import bcr_torch.cli as cli
import bcr_torch.running.config as config

cli.REPRODUCE = {list(QUICK)!r}
cli.QUICK_RUNS = 3
cli.QUICK_STEPS = {QUICK!r}
load = config.load_config
config.load_config = lambda name, over: load(name, [*over, "checkpoint_every=25"])
sys.exit(cli.main(sys.argv[1:]))
"""
_ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [
    str(Path(__file__).resolve().parents[3]), os.environ.get("PYTHONPATH")]))}


def _as_from_a_terminal():
    """In the child before exec: Ctrl-C at its default and unblocked, as a shell starts a
    command (a test runner's own signal state must not decide what the CLI sees)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _reproduce(out, *extra, **kwargs):
    return subprocess.Popen([sys.executable, "-c", _SCRIPT, "reproduce", "--quick", "--quiet",
                             "--out", str(out), *extra], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_ENV,
                            preexec_fn=_as_from_a_terminal, **kwargs)


def _sigint_state(pid: int) -> str:
    """The process's blocked and ignored signal masks (for a failure's message)."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except OSError:
        return "unknown"
    return " ".join(line for line in lines if line.startswith(("SigBlk", "SigIgn")))


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The script's experiments run uninterrupted in this process: their results."""
    out = tmp_path_factory.mktemp("reference")
    units = [(load_config(name, ["runs=3", f"steps={steps}"]), out / name)
             for name, steps in QUICK.items()]
    return {res["experiment"]: res["controllers"] for res in run_experiments(units, quiet=True)}


# "parent" (kill -INT of the parent alone, which passes it on) is marked slow to keep `make
# test` under ten minutes: "group", a terminal's Ctrl-C, runs the same protocol in every
# `make test`, and `make test-slow` runs both.
@pytest.mark.parametrize("to", [pytest.param("parent", marks=pytest.mark.slow), "group"])
def test_ctrl_c_stops_the_workers_and_the_same_command_resumes_exactly(tmp_path, to,
                                                                       reference):
    """``group``: a terminal's Ctrl-C reaches every process; ``parent``: ``kill -INT`` of the
    parent alone, which passes it on. Either way: exit 130, one line naming the saved
    checkpoints, no traceback; then the same command finishes with the numbers of an
    uninterrupted serial run."""
    run = tmp_path / "run"
    folders = [run / "quick" / name for name in ("random-plants", "direct-massless")]
    proc = _reproduce(run, "--jobs", "2", start_new_session=True)
    deadline = time.time() + 120
    while not all(any(f.glob("checkpoint_*/*")) for f in folders):  # both in their loops
        assert proc.poll() is None and time.time() < deadline, proc.communicate()
        time.sleep(0.05)
    state = _sigint_state(proc.pid)
    if to == "group":
        os.killpg(proc.pid, signal.SIGINT)
    else:
        proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, (err, state)
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "run the same command again to resume" in lines[0], err
    assert lines[0].count("state saved to") == 2  # both workers saved a checkpoint
    again = _reproduce(run, "--jobs", "2")
    out, err = again.communicate(timeout=300)
    assert again.returncode == 0, err
    for folder in folders:
        got = json.loads((folder / "results.json").read_text())["controllers"]
        assert json.dumps(got, sort_keys=True) == json.dumps(
            finite_or_none(reference[folder.name]), sort_keys=True)
        assert not any(folder.glob("checkpoint_*"))


def _workers(parent: int) -> list[int]:
    """The pids of ``parent``'s spawned workers (not multiprocessing's resource tracker)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            command = (entry / "cmdline").read_bytes()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == parent and b"spawn_main" in command and b"resource_tracker" not in command:
            found.append(int(entry.name))
    return found


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_a_killed_worker_is_one_line_and_the_others_stop(tmp_path):
    run = tmp_path / "run"
    folders = [run / "quick" / name for name in QUICK]
    proc = _reproduce(run, "--jobs", "2")
    deadline = time.time() + 120
    while not all(any(f.glob("checkpoint_*/*")) for f in folders):  # both in their loops
        assert proc.poll() is None and time.time() < deadline, proc.communicate()
        time.sleep(0.05)
    os.kill(_workers(proc.pid)[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "died" in lines[0] and "run the same command again" in lines[0]
    assert not _workers(proc.pid)


def test_a_failing_unit_on_a_worker_is_one_error_naming_it(tmp_path):
    """An experiment that raises on its worker (here: refused by the memory check there)
    stops the pool and comes back as one ExperimentFailed naming the experiment and the
    error; nothing of it is half-written."""
    from bcr_torch.sweep.reproduce import ExperimentFailed

    units = [(load_config("random-plants", ["runs=100", "plant.state_dim=30000"]),
              tmp_path / "huge"),
             (load_config("direct-massless", ["runs=2", "steps=40"]), tmp_path / "small")]
    with pytest.raises(ExperimentFailed, match=r"^random-plants: MemoryRefused: .*n = 30000"):
        run_experiments(units, jobs=2, quiet=True)
    assert not (tmp_path / "huge" / "results.json").exists()
