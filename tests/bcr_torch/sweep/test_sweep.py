"""``bcr sweep``: the same numbers from every engine and worker count (and from ``bcr run``),
aggregates recomputed with numpy from the cells' own results, failures recorded, resume.

Cells are tiny (random plants, 2 runs, 20 steps) so that the suite's sweep tests stay within
seconds; most of their time is worker start-up.
"""

import contextlib
import csv
import json
import math
import os

import numpy as np
import pytest
from scipy import stats

from bcr_torch.cli import main
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import run_experiment
from bcr_torch.sweep import (
    LocalEngine,
    RayEngine,
    SweepError,
    parse_grid,
    parse_seeds,
    plan_sweep,
    run_sweep,
)
from bcr_torch.sweep.grid import cell_id
from tests.bcr_torch import sweep_hooks

FIXED = ["runs=2", "steps=20", 'controllers=["ce", "bcr", "oracle"]']
GRID = "posterior.alpha=0.05,0.2"
SEEDS = "0-1"


def _plan():
    return plan_sweep("random-plants", [parse_grid(GRID)], parse_seeds(SEEDS), FIXED)


def _fault_plan(prior_means: str):
    """Cells long enough to checkpoint (every 5 steps), so a worker can die mid-cell."""
    fixed = [f for f in FIXED if not f.startswith("steps")] + ["steps=60", "checkpoint_every=5"]
    plan = plan_sweep("random-plants", [parse_grid(f"posterior.prior_mean={prior_means}")],
                      parse_seeds(SEEDS), fixed)
    return plan, fixed


def _results(folder):
    """A cell's results.json without its wall times (the only numbers that may differ)."""
    res = json.loads((folder / "results.json").read_text())
    res.pop("wall_seconds")
    res.pop("wall_seconds_by_controller")
    return res


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    report = run_sweep(_plan(), out, LocalEngine(workers=2), quiet=True)
    return out, report


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """Each cell as `bcr run` runs it: load_config with the same overrides, run_experiment."""
    base = tmp_path_factory.mktemp("reference")
    out = {}
    for cell in _plan().cells:
        alpha = dict(cell.settings)["posterior.alpha"]
        cfg = load_config("random-plants",
                          [*FIXED, f"posterior.alpha={alpha}", f"seed={cell.seed}"])
        run_experiment(cfg, base / cell.id, quiet=True)
        out[cell.id] = _results(base / cell.id)
    return out


def test_grid_and_seed_specs_parse():
    axis = parse_grid("posterior.prior_mean=0.0,[1.0, 2.0],'a,b'")
    assert axis.labels == ("0.0", "[1.0, 2.0]", "'a,b'")
    assert axis.values == (0.0, [1.0, 2.0], "a,b")
    assert parse_seeds("0-3,7") == [0, 1, 2, 3, 7]
    assert parse_seeds("5") == [5]
    assert cell_id([("posterior.alpha", "0.05")], 3) == "posterior.alpha=0.05__seed=3"
    odd = cell_id([("posterior.prior_mean", "[1.0, 2.0]")], 0)
    assert odd.startswith("posterior.prior_mean=_1.0__2.0_") and "/" not in odd
    plan = plan_sweep("random-plants", [parse_grid(GRID)], None, FIXED)
    assert [c.seed for c in plan.cells] == [0, 0]  # no --seeds: the experiment's own seed


@pytest.mark.parametrize("argv, match", [
    (["--grid", "posterior.alpah=0.1"], "--grid posterior.alpah=0.1: unknown config key"),
    (["--grid", "posterior.alpha=abc"], "--grid posterior.alpha=abc: posterior.alpha must be"),
    (["--grid", "posterior.alpha=2"], "posterior.alpha must be <= 1"),
    (["--grid", "posterior.alpha="], "empty value; expected KEY=V1,V2"),
    (["--grid", "posterior.alpha=0.1,,0.2"], "empty value"),
    (["--grid", "posterior.alpha"], "expected KEY=V1,V2"),
    (["--grid", "posterior.alpha=0.1,0.1"], "a value repeats"),
    (["--grid", "seed=0,1"], "sweep seeds with --seeds"),
    (["--seeds", "5-2"], "--seeds '5-2': the range 5-2 is empty"),
    (["--seeds", "0-x"], "--seeds '0-x': expected a range A-B or a list of integers"),
    (["--seeds", "1,1"], "a seed repeats"),
    (["--grid", "runs=2,3", "--runs", "4"], "also fixed"),
    (["--engine", "spark"], "--engine must be one of local, ray"),
    (["--address", "auto"], "needs --engine ray"),
    (["--workers", "0"], "--workers must be >= 1"),
])
def test_bad_sweep_specs_exit_2_with_one_line(argv, match, tmp_path, capsys):
    code = main(["sweep", "random-plants", "--out", str(tmp_path / "s"), *argv])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err
    assert not (tmp_path / "s").exists()  # nothing ran, nothing was written


def test_local_cells_equal_bcr_run(local_sweep, reference):
    out, report = local_sweep
    assert sorted(report.ran) == sorted(reference) and not report.failed
    for cid, expected in reference.items():
        folder = out / "cells" / cid
        assert _results(folder) == expected
        assert (folder / "config.json").exists() and (folder / "trace_bcr.npz").exists()


def test_ray_cells_equal_local(local_sweep, tmp_path):
    ray = pytest.importorskip("ray")
    out, _ = local_sweep
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        report = run_sweep(_plan(), tmp_path, RayEngine(), quiet=True)
        # A worker that dies is a recorded failure on Ray too, and the others finish.
        fault_plan, _ = _fault_plan("0.0")
        faults = run_sweep(fault_plan, tmp_path / "faults", RayEngine(), retries=0, quiet=True,
                           runner=sweep_hooks.exit_after_checkpoint)
    finally:
        ray.shutdown()
    assert not report.failed and len(report.ran) == 4
    for cell in _plan().cells:
        assert _results(tmp_path / "cells" / cell.id) == _results(out / "cells" / cell.id)
    doomed = {c.id for c in fault_plan.cells if c.seed == sweep_hooks.DOOMED_SEED}
    assert {f["cell"] for f in faults.failed} == doomed
    assert all("WorkerCrashedError" in f["error"] for f in faults.failed)
    assert set(faults.ran) == {c.id for c in fault_plan.cells} - doomed


def test_summary_and_csv_recomputed_from_cells(local_sweep):
    out, _ = local_sweep
    cells = {c.id: c for c in _plan().cells}
    per = {}  # (alpha, controller) -> {seed: results entry}
    for cid, cell in cells.items():
        res = json.loads((out / "cells" / cid / "results.json").read_text())
        for key, entry in res["controllers"].items():
            per.setdefault((dict(cell.settings)["posterior.alpha"], key), {})[cell.seed] = entry
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cells"] == {"planned": 4, "finished": 4, "failed": 0}
    for group in summary["groups"]:
        alpha = group["settings"]["posterior.alpha"]
        assert group["values"]["posterior.alpha"] == float(alpha)
        for key, stats_ in group["controllers"].items():
            x = np.array([e["gain_error"]["mean"] for e in per[(alpha, key)].values()])
            s = stats_["gain_error_mean"]
            assert s["n"] == 2 and s["mean"] == pytest.approx(x.mean(), rel=1e-12)
            assert s["median"] == pytest.approx(np.median(x), rel=1e-12)
            half = stats.t.ppf(0.975, 1) * x.std(ddof=1) / math.sqrt(2)
            assert s["ci95"] == pytest.approx([x.mean() - half, x.mean() + half], rel=1e-12)
        d = np.array([per[(alpha, "ce")][s]["regret"]["mean"]
                      - per[(alpha, "bcr")][s]["regret"]["mean"] for s in (0, 1)])
        paired = group["paired"]["ce - bcr"]["regret_mean"]
        assert paired["mean"] == pytest.approx(d.mean(), rel=1e-12)
        assert paired["share_first_lower"] == np.mean(d < 0)
    with open(out / "sweep.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == ["controller", "seed", "posterior.alpha", "gain_error_mean",
                             "gain_error_median", "regret_mean", "regret_vs_oracle_mean",
                             "cost_mean", "diverged_runs", "failed_solves", "wall_seconds",
                             "cell"]
    assert len(rows) == 4 * 3
    for row in rows:
        entry = per[(row["posterior.alpha"], row["controller"])][int(row["seed"])]
        assert float(row["gain_error_median"]) == entry["gain_error"]["median"]
        assert float(row["regret_vs_oracle_mean"]) == entry["regret_vs_oracle"]["mean"]
        assert int(row["diverged_runs"]) == entry["diverged_runs"]


def test_sweep_ratios_are_the_paired_bootstrap_over_every_seed_and_run(local_sweep):
    """'ce / bcr' of each group: the ratio of the pooled per-run regrets vs the oracle,
    recomputed from the cells' traces with numpy (a run bcr or ce lost would be inf)."""
    from bcr_torch.storage.trace import load_trace

    out, _ = local_sweep
    summary = json.loads((out / "summary.json").read_text())
    for group in summary["groups"]:
        alpha = group["settings"]["posterior.alpha"]
        assert group["ratios"]["metric"] == "regret_vs_oracle"
        regrets = {"ce": [], "bcr": []}
        for cell in _plan().cells:
            if dict(cell.settings)["posterior.alpha"] != alpha:
                continue
            folder = out / "cells" / cell.id
            oracle = load_trace(folder / "trace_oracle.npz")
            for key in regrets:
                trace = load_trace(folder / f"trace_{key}.npz")
                regret = (trace.cost - oracle.cost).sum(0).numpy()
                regrets[key].append(np.where(trace.diverged.numpy(), np.inf, regret))
        ce, bcr = (np.concatenate(regrets[k]) for k in ("ce", "bcr"))
        entry = group["ratios"]["pairs"]["ce / bcr"]
        assert entry["mean"]["runs"] == 4 and entry["mean"]["excluded_runs"] == 0
        if np.isfinite(bcr).all() and bcr.mean() > 0:
            assert entry["mean"]["ratio"] == pytest.approx(ce.mean() / bcr.mean(), rel=1e-9)
        if np.median(bcr) > 0:
            assert entry["median"]["ratio"] == pytest.approx(np.median(ce) / np.median(bcr),
                                                             rel=1e-9)


def test_failed_cells_are_recorded_and_a_rerun_completes_only_the_missing_one(tmp_path):
    # posterior.prior_mean = [1.0, 2.0] passes the config check but not the controller's
    # (random plants have 24 parameters): those cells raise. Seed 1's worker dies mid-cell,
    # after its first checkpoint.
    plan, fixed = _fault_plan("[1.0, 2.0],0.0")  # the doomed cell last: no worker to restart
    *bad, ok, doomed = [c.id for c in plan.cells]
    first = run_sweep(plan, tmp_path, LocalEngine(workers=1), retries=0, quiet=True,
                      runner=sweep_hooks.exit_after_checkpoint)
    assert first.ran == [ok]
    failed = {f["cell"]: f for f in first.failed}
    assert set(failed) == {doomed, *bad}
    assert failed[doomed]["error"].startswith("the worker process died (exit code 3)")
    assert all(failed[b]["error"].startswith("InputError: posterior.prior_mean must be") and
               "Traceback" in failed[b]["traceback"] and failed[b]["attempts"] == 1 for b in bad)
    assert any((tmp_path / "cells" / doomed).glob("checkpoint*"))  # partial work kept
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["cells"] == {"planned": 4, "finished": 1, "failed": 3}
    assert {f["cell"] for f in summary["failed_cells"]} == {doomed, *bad}
    kept = (tmp_path / "cells" / ok / "results.json").stat().st_mtime_ns

    again = run_sweep(plan, tmp_path, LocalEngine(workers=1), retries=1, quiet=True)
    assert again.skipped == [ok] and again.ran == [doomed]
    assert {f["cell"] for f in again.failed} == set(bad)
    assert all(f["attempts"] == 2 for f in again.failed)  # --retries 1: two attempts each
    assert (tmp_path / "cells" / ok / "results.json").stat().st_mtime_ns == kept
    cfg = load_config("random-plants", [*fixed, "posterior.prior_mean=0.0", "seed=1"])
    run_experiment(cfg, tmp_path / "reference", quiet=True)
    assert _results(tmp_path / "cells" / doomed) == _results(tmp_path / "reference")
    assert not any((tmp_path / "cells" / doomed).glob("checkpoint*"))


def test_sweep_toml_one_worker_same_numbers_and_plot(local_sweep, tmp_path, capsys):
    out, _ = local_sweep
    spec = tmp_path / "sweep.toml"
    spec.write_text(f'experiment = "random-plants"\nout = "{tmp_path / "s"}"\nseeds = [0, 1]\n'
                    'runs = 2\nsteps = 20\ncontrollers = ["ce", "bcr", "oracle"]\nworkers = 1\n'
                    '[grid]\n"posterior.alpha" = [0.05, 0.2]\n')
    assert main(["sweep", str(spec), "--quiet"]) == 0
    assert "4 of 4 cells finished (4 now, 0 before)" in capsys.readouterr().out
    for cell in _plan().cells:
        assert _results(tmp_path / "s" / "cells" / cell.id) == _results(out / "cells" / cell.id)
    figure = tmp_path / "s" / "sweep_gain_error_mean.png"
    figure.unlink()  # drawn by bcr sweep; bcr plot on the sweep folder draws it again
    assert main(["plot", str(tmp_path / "s")]) == 0
    assert figure.stat().st_size > 0
    plan = plan_sweep("random-plants", [parse_grid(GRID)], parse_seeds(SEEDS), FIXED)
    again = run_sweep(plan, tmp_path / "s", LocalEngine(workers=1), quiet=True)
    assert len(again.skipped) == 4 and not again.ran  # everything is there: nothing runs


def test_a_cell_folder_of_another_config_is_an_error(local_sweep, tmp_path):
    out, _ = local_sweep
    plan = plan_sweep("random-plants", [parse_grid(GRID)], parse_seeds(SEEDS),
                      [*FIXED, "window=5"])
    with pytest.raises(SweepError, match="holds a run of a different config"):
        run_sweep(plan, out, LocalEngine(workers=1), quiet=True)


@pytest.mark.parametrize("text, match", [
    ('experiment = "random-plants"\nbogus = 1\n', "unknown sweep key 'bogus'"),
    ('experiment = "random-plants"\n[grid]\n"posterior.alpha" = []\n', "non-empty list"),
    ('experiment = "random-plants"\nseeds = []\n', "non-empty list of integers"),
    ('experiment = "random-plants"\nruns = "many"\n', "runs in"),
])
def test_bad_sweep_files_exit_2_with_one_line(text, match, tmp_path, capsys):
    spec = tmp_path / "sweep.toml"
    spec.write_text(f'out = "{tmp_path / "s"}"\n{text}')  # top-level keys before [grid]
    assert main(["sweep", str(spec)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err


def test_a_huge_seed_range_is_refused_in_one_line():
    with pytest.raises(SweepError, match="more than 10000 seeds"):
        parse_seeds("0-99999999999")


def test_a_second_driver_on_the_same_sweep_folder_is_refused(tmp_path):
    import subprocess
    import sys

    from bcr_torch.storage.output import FolderBusy

    folder = tmp_path / "sweep"
    folder.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", (
        "import time\nfrom bcr_torch.storage.output import FolderLock\n"
        f"FolderLock({str(folder)!r}).__enter__()\nprint('held', flush=True)\n"
        "time.sleep(60)")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(FolderBusy, match=f"pid {holder.pid}"):
            run_sweep(_plan(), folder, quiet=True)
    finally:
        holder.kill()
        holder.wait()
    assert not (folder / "cells").exists()  # refused before any cell ran


@pytest.mark.parametrize("damage", ["truncated", "no controllers", "a controller missing"])
def test_a_damaged_cell_result_is_rerun_not_trusted(local_sweep, tmp_path, damage):
    """A cell whose results.json is truncated or lacks a planned controller is run again
    (from its traces: the same numbers), with one warning; the summary is then whole."""
    import shutil

    out = tmp_path / "sweep"
    shutil.copytree(local_sweep[0], out)
    plan = _plan()
    cell = plan.cells[1]
    path = out / "cells" / cell.id / "results.json"
    good = _results(path.parent)
    text = path.read_text()
    broken = json.loads(text)
    if damage == "truncated":
        path.write_text(text[: len(text) // 2])
    elif damage == "no controllers":
        path.write_text(json.dumps({**broken, "controllers": {}}))
    else:
        broken["controllers"].pop("bcr")
        path.write_text(json.dumps(broken))
    # The manifest sees the change first: the cell is recomputed whole (the same numbers).
    with pytest.warns(UserWarning, match="results.json changed.*recomputed from its config"):
        report = run_sweep(plan, out, LocalEngine(workers=1), quiet=True)
    assert report.ran == [cell.id] and not report.failed
    assert _results(path.parent) == good
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cells"]["finished"] == len(plan.cells)


def test_a_grid_over_controllers_reaches_the_summary(tmp_path):
    plan = plan_sweep("random-plants", [parse_grid('controllers=["bcr"],["ce"]')],
                      parse_seeds("0"), ["runs=2", "steps=10"])
    report = run_sweep(plan, tmp_path, LocalEngine(workers=1), quiet=True)
    assert report.summary["controllers"] == ["bcr", "ce"]
    rows = (tmp_path / "sweep.csv").read_text().splitlines()[1:]
    assert sorted(row.split(",")[0] for row in rows) == ["bcr", "ce"]


def _children(parent: int) -> list[int]:
    """The pids of ``parent``'s spawned worker processes (from /proc)."""
    from pathlib import Path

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


def _states(pids) -> str:
    from pathlib import Path

    lines = []
    for pid in pids:
        try:
            status = Path(f"/proc/{pid}/status").read_text().splitlines()
            threads = [(Path(t, "comm").read_text().strip(), Path(t, "wchan").read_text())
                       for t in Path(f"/proc/{pid}/task").iterdir()]
        except OSError:
            continue
        keep = [s for s in status if s.startswith(("State", "PPid", "SigPnd", "ShdPnd",
                                                   "SigBlk", "SigIgn", "SigCgt"))]
        lines.append(f"{pid}: {' '.join(keep)} threads {threads}")
    return "; ".join(lines)


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="needs /proc")
@pytest.mark.parametrize("how", ["SIGKILL", "SIGTERM"])
def test_workers_exit_when_their_driver_dies(tmp_path, how):
    """A killed driver leaves no worker behind holding a cell's lock: the workers notice
    within seconds (their cells would run for minutes), save their checkpoints and exit, so a
    rerun finds no busy cell."""
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    from bcr_torch.storage.output import FolderLock

    out = tmp_path / "sweep"
    argv = [sys.executable, "-m", "bcr_torch.cli", "sweep", "random-plants", "--seeds", "0-1",
            "--set", "runs=3", "--set", "steps=500000", "--set", "checkpoint_every=25",
            "--set", 'controllers=["bcr"]', "--workers", "2", "--quiet", "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[3])}
    log = tmp_path / "stderr.txt"
    with open(log, "w") as stderr:  # a file: no pipe left unread once the driver is gone
        driver = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=stderr)
    deadline = time.time() + 120
    while sum(any(cell.glob("checkpoint_*/state_*")) for cell in out.glob("cells/*")) < 2:
        assert driver.poll() is None and time.time() < deadline, log.read_text()
        time.sleep(0.05)
    workers = _children(driver.pid)
    assert len(workers) == 2
    driver.send_signal(getattr(signal, how))
    driver.wait(timeout=30)
    deadline = time.time() + 20
    while any(os.path.exists(f"/proc/{pid}") and
              Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
              for pid in workers):
        assert time.time() < deadline, f"a worker outlived its driver: {_states(workers)}"
        time.sleep(0.1)
    for cell in out.glob("cells/*"):
        with FolderLock(cell):  # free: no orphan holds it
            assert any(cell.glob("checkpoint_bcr/state_*.pt"))


def test_write_back_removes_only_what_it_sent(tmp_path):
    """The driver's write-back deletes the files it sent that the task no longer has (a
    checkpoint deleted once its trace was saved), never one it did not send."""
    from bcr_torch.sweep.cell import write_tree

    (tmp_path / "checkpoint_bcr").mkdir()
    (tmp_path / "checkpoint_bcr" / "state_1.pt").write_bytes(b"sent")
    (tmp_path / "someone_elses.json").write_text("not sent")
    write_tree(tmp_path, {"results.json": b"{}", "trace_bcr.npz": b"t"},
               remove={"checkpoint_bcr/state_1.pt"})
    assert not (tmp_path / "checkpoint_bcr" / "state_1.pt").exists()
    assert (tmp_path / "someone_elses.json").read_text() == "not sent"
    assert (tmp_path / "results.json").read_bytes() == b"{}"


def test_folders_of_killed_ray_tasks_are_removed_live_ones_kept(tmp_path, monkeypatch):
    """A Ray task first removes the temporary folders that killed tasks left on its node:
    old and unlocked ones; a locked one (a live task), a young one (a task starting) and
    folders of other names stay; its own folder is gone when it ends."""
    import time

    from bcr_torch.storage.output import FolderLock
    from bcr_torch.sweep import engines
    from bcr_torch.sweep.cell import CellTask

    def folder(name, age, lock_file=True):
        path = tmp_path / name
        (path / "cell").mkdir(parents=True)
        (path / "cell" / "state.pt").write_bytes(b"x")
        if lock_file:
            (path / ".bcr.lock").write_text("")
        os.utime(path, (time.time() - age, time.time() - age))
        return path

    dead = folder("bcr-cell-dead", 3600)
    dead_unlocked = folder("bcr-cell-nolock", 3600, lock_file=False)
    young = folder("bcr-cell-young", 1, lock_file=False)
    other = folder("not-ours", 3600)
    live = folder("bcr-cell-live", 3600)
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path))
    seen = []

    def runner(config, cell_folder):
        seen.append(cell_folder.parent)
        (cell_folder / "results.json").write_text("{}")

    with FolderLock(live):
        os.utime(live, (time.time() - 3600, time.time() - 3600))
        outcome = engines._portable_cell(runner, CellTask("c", {}, str(tmp_path / "c")), {})
    assert outcome.status == "done" and outcome.files == {"results.json": b"{}"}
    assert not dead.exists() and not dead_unlocked.exists()
    assert young.exists() and other.exists() and live.exists()
    assert seen and not seen[0].exists()


def test_the_ray_driver_holds_each_cell_lock(tmp_path):
    """While a Ray task runs a cell, the driver holds the cell folder's lock (a `bcr run` into
    it is refused); a cell whose folder another process holds fails as busy, and the driver
    leaves that folder's files as they were."""
    import subprocess
    import sys
    import threading
    import time

    ray = pytest.importorskip("ray")
    plan = _plan()
    (tmp_path / ".bcr.lock").touch()  # the sweep folder of an earlier call (--out is ours)
    busy = tmp_path / "cells" / plan.cells[0].id
    busy.mkdir(parents=True)
    (busy / "results.json").write_text('{"written by": "the holder"}')
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom bcr_torch.storage.output import "
         f"FolderLock\nwith FolderLock({str(busy)!r}):\n    print('held', flush=True)\n"
         "    time.sleep(120)"], stdout=subprocess.PIPE, text=True)
    tries = []
    try:
        assert holder.stdout.readline().strip() == "held"
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        reports = []
        sweep = threading.Thread(target=lambda: reports.append(run_sweep(
            plan, tmp_path, RayEngine(), retries=0, quiet=True,
            runner=sweep_hooks.slow_start)))
        sweep.start()
        running = tmp_path / "cells" / plan.cells[1].id
        deadline = time.time() + 60
        while not (running / ".bcr.lock").exists():
            assert time.time() < deadline and sweep.is_alive()
            time.sleep(0.05)
        tries.append(subprocess.run(
            [sys.executable, "-m", "bcr_torch.cli", "run", "random-plants", "--runs", "2",
             "--steps", "20", "--quiet", "--out", str(running)], capture_output=True, text=True))
        sweep.join(timeout=300)
    finally:
        holder.kill()
        holder.wait()
        ray.shutdown()
    (report,) = reports
    assert tries[0].returncode == 2 and "is in use by pid" in tries[0].stderr, tries[0].stderr
    assert [f["cell"] for f in report.failed] == [plan.cells[0].id]
    assert "FolderBusy" in report.failed[0]["error"]
    assert (busy / "results.json").read_text() == '{"written by": "the holder"}'
    assert sorted(report.ran) == sorted(c.id for c in plan.cells[1:])
    assert (running / "results.json").exists() and (running / "trace_bcr.npz").exists()


CTRL_C_FIXED = ["runs=2", "steps=3000", "checkpoint_every=25", 'controllers=["bcr"]']
# These tests stop a sweep mid-run: its cells step through the controllers' Python path, whose
# pace (~1.5 s a cell) leaves the stop time to arrive while both cells run; the compiled
# closed-loop step ends a cell within ~0.3 s. (Its own Ctrl-C and resume are tested in
# test_cli.py and running/test_compiled_step.py.)
SWEEP_ENV = {**os.environ, "BCR_LOOP_BACKEND": "torch"}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The Ctrl-C test's cells as `bcr run` runs them, without a stop."""
    from bcr_torch.running import loop_kernel
    from tests.kernels import switched_backend

    base = tmp_path_factory.mktemp("uninterrupted")
    with switched_backend(loop_kernel.KERNEL, "torch"):
        for seed in (0, 1):
            cfg = load_config("random-plants", [*CTRL_C_FIXED, f"seed={seed}"])
            run_experiment(cfg, base / f"seed={seed}", quiet=True)
    return base


def _sweep_command(out, engine):
    import sys

    argv = [sys.executable, "-m", "bcr_torch.cli", "sweep", "random-plants", "--seeds", "0-1",
            "--workers", "2", "--engine", engine, "--quiet", "--out", str(out)]
    for setting in CTRL_C_FIXED:
        argv += ["--set", setting]
    return argv


def _task_folders():
    """The Ray tasks' temporary cell folders on this machine now."""
    import tempfile
    from pathlib import Path

    return set(Path(tempfile.gettempdir()).glob("bcr-cell-*"))


def _checkpoint_seen(out, engine, since, old=frozenset()):
    """Both cells are in their loops: a checkpoint state on disk (Ray: in the tasks'
    temporary folders, made after ``since``, in folders not in ``old``: a task of an earlier
    test still winding down writes checkpoints of cells of the same names)."""
    if engine == "local":
        return sum(any(c.glob("checkpoint_*/state_*.pt")) for c in out.glob("cells/*")) == 2
    found = set()
    for folder in _task_folders() - old:
        for state in folder.glob("*/checkpoint_*/state_*.pt"):
            with contextlib.suppress(FileNotFoundError):  # a task cleaning up
                if state.stat().st_mtime >= since:
                    found.add(state.parents[1].name)
    return found >= {"seed=0", "seed=1"}


def _takes_ctrl_c():
    """Run in the driver before it starts: SIGINT's default action, as under a terminal. A
    test run started as a background job of a shell without job control (`make test &`)
    passes SIGINT on ignored, and a Python driver keeps it so: the stop would never arrive."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


# local is marked slow: the same engine and Ctrl-C protocol run in every `make test` through
# sweep/test_reproduce.py's Ctrl-C tests; `make test-slow` runs it here too.
@pytest.mark.parametrize("engine", [pytest.param("local", marks=pytest.mark.slow), "ray"])
def test_ctrl_c_saves_every_cell_and_the_same_command_resumes_exactly(tmp_path, engine,
                                                                      uninterrupted):
    """Ctrl-C to the sweep driver: exit 130 in one line, each cell's checkpoint in its folder
    (Ray: written back by the driver); the same command then ends with the numbers of cells
    run without a stop (``bcr run``'s own)."""
    import signal
    import subprocess
    import time

    if engine == "ray":
        pytest.importorskip("ray")
    out = tmp_path / "sweep"
    started, old = time.time() - 1, _task_folders()
    driver = subprocess.Popen(_sweep_command(out, engine), stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True, env=SWEEP_ENV,
                              preexec_fn=_takes_ctrl_c)
    deadline = time.time() + 120
    while not _checkpoint_seen(out, engine, started, old):
        assert driver.poll() is None and time.time() < deadline, driver.communicate()
        time.sleep(0.05)
    driver.send_signal(signal.SIGINT)
    _, err = driver.communicate(timeout=120)
    assert driver.returncode == 130 and "Traceback" not in err, err
    for seed in (0, 1):
        cell = out / "cells" / f"seed={seed}"
        assert any(cell.glob("checkpoint_bcr/state_*.pt")) and not (cell / "results.json").exists()
    again = subprocess.run(_sweep_command(out, engine), capture_output=True, text=True,
                           timeout=300, env=SWEEP_ENV)
    assert again.returncode == 0, again.stderr
    for seed in (0, 1):
        cell = f"seed={seed}"
        assert _results(out / "cells" / cell) == _results(uninterrupted / cell)


def _ray_processes() -> dict[int, bytes]:
    from pathlib import Path

    found = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                command = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            if b"ray::" in command or b"/site-packages/ray/" in command:
                found[int(entry.name)] = command
    return found


@pytest.mark.slow  # half a minute; `make test-slow`
@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="needs /proc")
def test_a_killed_ray_driver_leaves_no_task_running_and_a_rerun_completes(tmp_path,
                                                                           uninterrupted):
    """kill -9 of a Ray sweep's driver: its local Ray instance and tasks go with it (no task
    outlives it to hold a node's CPU), the cells' locks are free and the same command then
    runs every cell to the numbers of an uninterrupted run (the running cells' progress is
    lost: their checkpoints were on the nodes, not yet written back)."""
    import signal
    import subprocess
    import time

    pytest.importorskip("ray")
    from bcr_torch.storage.output import FolderLock

    before = set(_ray_processes())
    out = tmp_path / "sweep"
    started, old = time.time() - 1, _task_folders()
    driver = subprocess.Popen(_sweep_command(out, "ray"), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, env=SWEEP_ENV)
    try:
        deadline = time.time() + 120
        while not _checkpoint_seen(out, "ray", started, old):
            assert driver.poll() is None and time.time() < deadline
            time.sleep(0.05)
        driver.send_signal(signal.SIGKILL)
        driver.wait(timeout=30)
        deadline = time.time() + 30
        while any(b"_portable_cell" in c for c in _ray_processes().values()):
            assert time.time() < deadline, "a Ray task outlived its driver"
            time.sleep(0.2)
        for cell in out.glob("cells/*"):
            with FolderLock(cell):
                pass
    finally:  # Ray's own agents may linger a while after their head node: not ours to keep
        for pid in set(_ray_processes()) - before:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    again = subprocess.run(_sweep_command(out, "ray"), capture_output=True, text=True,
                           timeout=300, env=SWEEP_ENV)
    assert again.returncode == 0, again.stderr
    for cell in ("seed=0", "seed=1"):
        assert _results(out / "cells" / cell) == _results(uninterrupted / cell)


def test_a_swingup_sweep_aggregates_success_and_episode_cost(tmp_path):
    """A sweep of a swing-up experiment reports each cell's success rate and episode cost
    (the LQ metrics it has not are left out), the numbers of the cells' own results."""
    out = tmp_path / "sweep"
    assert main(["sweep", "pendulum-swingup", "--seeds", "0-1", "--workers", "1", "--quiet",
                 "--set", "runs=2", "--set", "steps=30", "--set", "mpc.samples=8",
                 "--set", "mpc.horizon_s=0.3", "--set", "swingup.hold_s=0.2",
                 "--set", 'controllers=["oracle", "bcr"]', "--out", str(out)]) == 0
    with open(out / "sweep.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert "gain_error_mean" not in rows[0] and len(rows) == 4
    for row in rows:
        entry = json.loads((out / "cells" / row["cell"] / "results.json").read_text())[
            "controllers"][row["controller"]]
        assert float(row["success_rate"]) == entry["success_rate"]
        assert float(row["episode_cost_mean"]) == entry["cost_mean"]
    summary = json.loads((out / "summary.json").read_text())
    assert "success_rate" in summary["metrics"] and "gain_error_mean" not in summary["metrics"]


def test_a_plan_parses_the_experiment_once_and_validates_each_cell_once():
    """3 grid values x 2 seeds: one read of the experiment's TOML (its overrides' distinct
    values parsed once each), six validations; a bad grid value is still named."""
    import tomllib
    from unittest import mock

    from bcr_torch.errors import ConfigError as _ConfigError
    from bcr_torch.running import config as config_module
    from bcr_torch.sweep.grid import GridAxis, plan_sweep
    from bcr_torch.sweep.spec import SweepError as _SweepError

    loads, validate = tomllib.loads, config_module.ExperimentConfig.validate
    counts = {"files": 0, "validate": 0}

    def counting_loads(text, *a, **k):
        counts["files"] += not text.startswith("v = ")  # an override's value is "v = ..."
        return loads(text, *a, **k)

    def counting_validate(self):
        counts["validate"] += 1
        return validate(self)

    axis = GridAxis("posterior.alpha", ("0.01", "0.05", "0.2"), ("0.01", "0.05", "0.2"))
    with mock.patch("tomllib.loads", counting_loads), \
            mock.patch.object(config_module.ExperimentConfig, "validate", counting_validate):
        plan = plan_sweep("pointmass", [axis], seeds=[0, 1])
    assert len(plan.cells) == 6
    assert counts == {"files": 1, "validate": 6}
    bad = GridAxis("posterior.alpha", ("0.05", "2"), ("0.05", "2"))
    with pytest.raises((_SweepError, _ConfigError), match=r"--grid posterior.alpha=2: .*<= 1"):
        plan_sweep("pointmass", [bad], seeds=[0])
