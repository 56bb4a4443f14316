"""Result files that cannot lie (issue 34): every finished run folder carries a manifest of its
result files' SHA-256; the sweep recomputes a cell whose files no longer match, the readers
(``load_runs``, ``bcr plot``) refuse it; the library's temporaries and folders cannot be
confused with, or redirected onto, anyone else's files."""

from __future__ import annotations

import csv
import hashlib
import json
import os

import pytest

from bcr_torch.analysis.run_table import load_runs
from bcr_torch.errors import InputError, OutputError
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import run_experiment
from bcr_torch.running.plots import plot_folder
from bcr_torch.storage.manifest import MANIFEST_NAME, manifest_problem
from bcr_torch.storage.output import clean_temporaries, make_folder
from bcr_torch.sweep import parse_grid, parse_seeds, plan_sweep, run_sweep

TINY = ["runs=2", "steps=20", 'controllers=["ce", "bcr", "oracle"]']


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    run_experiment(load_config("random-plants", TINY), out, quiet=True)
    return out


def _copy(src, dst):
    dst.mkdir(parents=True, exist_ok=True)
    for path in src.iterdir():
        if path.is_file():
            (dst / path.name).write_bytes(path.read_bytes())
    return dst


def test_the_manifest_lists_every_result_file_with_its_sha256(finished):
    manifest = json.loads((finished / MANIFEST_NAME).read_text())["files"]
    names = {"config.json", "results.json", "runs.csv", "trace_ce.npz", "trace_bcr.npz",
             "trace_oracle.npz"}
    assert set(manifest) == names
    for name, entry in manifest.items():  # against hashlib on the bytes on disk
        data = (finished / name).read_bytes()
        assert entry == {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    assert manifest_problem(finished) is None


@pytest.mark.parametrize("attack", ["delete runs.csv", "edit runs.csv", "edit results.json",
                                    "delete trace", "empty controllers"])
def test_readers_refuse_a_folder_whose_files_changed(finished, tmp_path, attack):
    folder = _copy(finished, tmp_path / "copy")
    if attack == "delete runs.csv":
        (folder / "runs.csv").unlink()
    elif attack == "edit runs.csv":
        rows = list(csv.DictReader((folder / "runs.csv").open()))
        rows[0]["regret_vs_oracle"] = "999"
        with (folder / "runs.csv").open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    elif attack == "edit results.json":
        results = json.loads((folder / "results.json").read_text())
        results["reference"]["J_star"] = 12345
        (folder / "results.json").write_text(json.dumps(results))
    elif attack == "delete trace":
        (folder / "trace_bcr.npz").unlink()
    else:
        results = json.loads((folder / "results.json").read_text())
        results["controllers"] = {}
        (folder / "results.json").write_text(json.dumps(results))
    assert manifest_problem(folder) is not None
    with pytest.raises(InputError, match="run the same"):
        plot_folder(folder)
    if attack != "delete runs.csv":
        with pytest.raises(InputError, match="run the same"):
            load_runs(folder)
    # and the same command again recomputes it, honest numbers and a good manifest
    run_experiment(load_config("random-plants", TINY), folder, quiet=True)
    assert manifest_problem(folder) is None
    assert json.loads((folder / "results.json").read_text())["reference"] == \
        json.loads((finished / "results.json").read_text())["reference"]
    assert (folder / "runs.csv").read_bytes() == (finished / "runs.csv").read_bytes()


def test_a_truncated_or_garbage_runs_csv_is_one_error_naming_the_file(finished, tmp_path):
    folder = _copy(finished, tmp_path / "copy")
    text = (folder / "runs.csv").read_text()
    (folder / "runs.csv").write_text(text[: len(text) // 2])
    from bcr_torch.analysis.run_table import read_runs_csv

    with pytest.raises(InputError, match="runs.csv"):
        read_runs_csv(folder / "runs.csv")
    (folder / "runs.csv").write_bytes(os.urandom(300) + b"\xff\xfe")
    with pytest.raises(InputError, match="runs.csv"):
        read_runs_csv(folder / "runs.csv")


def _without_wall_times(path):
    return [{k: v for k, v in row.items() if "wall" not in k}
            for row in csv.DictReader(path.open())]


def test_the_sweep_recomputes_a_cell_whose_files_were_tampered_with(tmp_path):
    plan = plan_sweep("random-plants", [parse_grid("posterior.alpha=0.05")], parse_seeds("0"),
                      TINY)
    run_sweep(plan, tmp_path, quiet=True)
    cell = tmp_path / "cells" / plan.cells[0].id
    honest = (cell / "runs.csv").read_bytes()
    honest_csv = _without_wall_times(tmp_path / "sweep.csv")
    (cell / "runs.csv").unlink()  # attack 1: the rerun used to count the cell as finished
    with pytest.warns(UserWarning, match="runs.csv"):
        report = run_sweep(plan, tmp_path, quiet=True)
    assert report.ran == [plan.cells[0].id] and (cell / "runs.csv").read_bytes() == honest
    results = json.loads((cell / "results.json").read_text())
    results["controllers"]["ce"]["gain_error"]["mean"] = 999.0  # attack 2
    (cell / "results.json").write_text(json.dumps(results))
    with pytest.warns(UserWarning, match="results.json changed"):
        report = run_sweep(plan, tmp_path, quiet=True)
    assert report.ran == [plan.cells[0].id]
    assert _without_wall_times(tmp_path / "sweep.csv") == honest_csv


def test_cleanup_removes_only_the_librarys_own_temporaries(tmp_path):
    (tmp_path / ".tmp-my-notes").write_text("mine")
    (tmp_path / ".bcr-tmp-123-results.json").write_text("a killed writer's")
    clean_temporaries(tmp_path)
    assert (tmp_path / ".tmp-my-notes").read_text() == "mine"
    assert not (tmp_path / ".bcr-tmp-123-results.json").exists()


def test_out_must_be_empty_absent_or_a_bcr_folder(tmp_path, finished):
    foreign = tmp_path / "home"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("years of work")
    with pytest.raises(OutputError, match="not a bcr run"):
        make_folder(foreign)
    with pytest.raises(OutputError, match="not a bcr run"):
        make_folder("/")
    assert make_folder(tmp_path / "new") == tmp_path / "new"
    assert make_folder(finished) == finished  # a folder a bcr command wrote
    link = tmp_path / "link"
    link.symlink_to(finished)
    with pytest.raises(OutputError, match="symbolic link"):
        make_folder(link)


def test_a_linked_checkpoint_folder_is_refused_not_followed(tmp_path):
    out = tmp_path / "run"
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "state_000000005.pt").write_text("someone else's file")
    cfg = load_config("random-plants", TINY + ["checkpoint_every=5"])
    run_experiment(cfg, out, quiet=True)
    (out / "trace_ce.npz").unlink()  # ce must be simulated again, through its checkpoints
    (out / "checkpoint_ce").symlink_to(elsewhere, target_is_directory=True)
    with pytest.raises(OutputError, match="symbolic link"):
        run_experiment(cfg, out, quiet=True)
    assert (elsewhere / "state_000000005.pt").read_text() == "someone else's file"
    assert sorted(p.name for p in elsewhere.iterdir()) == ["state_000000005.pt"]


def test_a_linked_cells_folder_of_a_sweep_is_refused(tmp_path):
    plan = plan_sweep("random-plants", [parse_grid("posterior.alpha=0.05")], parse_seeds("0"),
                      TINY)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    out = tmp_path / "sweep"
    out.mkdir()
    (out / ".bcr.lock").write_text("")  # a sweep folder of an earlier call
    (out / "cells").symlink_to(elsewhere, target_is_directory=True)
    with pytest.raises(OutputError, match="symbolic link"):
        run_sweep(plan, out, quiet=True)
    assert not any(elsewhere.iterdir())


def test_an_empty_cache_variable_is_not_the_working_directory(monkeypatch, tmp_path):
    from pathlib import Path

    from bcr_torch.support.cpp_build import cache_dir

    monkeypatch.setenv("BCR_TORCH_CACHE", "")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    source = Path(__file__)
    assert cache_dir(source, "x").parent == tmp_path / "bcr-torch"


def _arrays(path):
    """A trace's arrays as bytes (the zip's own timestamps differ between two writes)."""
    import numpy as np

    with np.load(path) as data:
        return {k: data[k].tobytes() for k in data.files}


def _edit_trace(path, factor):
    import numpy as np

    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["cost"] = arrays["cost"] * factor
    np.savez(path, **arrays)  # fresh CRCs: the trace verifies itself, only the manifest objects


def test_a_trace_edited_with_numpy_is_recomputed_not_reused(finished, tmp_path):
    """The rerun that the readers' refusal asks for must not reuse an edited trace."""
    folder = _copy(finished, tmp_path / "copy")
    _edit_trace(folder / "trace_ce.npz", 0.01)
    assert "trace_ce.npz changed" in manifest_problem(folder)
    with pytest.warns(UserWarning, match="recomputing it from its config"):
        run_experiment(load_config("random-plants", TINY), folder, quiet=True)
    assert manifest_problem(folder) is None
    assert _arrays(folder / "trace_ce.npz") == _arrays(finished / "trace_ce.npz")


def test_the_sweep_recomputes_an_edited_trace_whose_results_json_is_gone(tmp_path):
    plan = plan_sweep("random-plants", [parse_grid("posterior.alpha=0.05")], parse_seeds("0"),
                      TINY)
    run_sweep(plan, tmp_path, quiet=True)
    cell = tmp_path / "cells" / plan.cells[0].id
    honest = _arrays(cell / "trace_bcr.npz")
    _edit_trace(cell / "trace_bcr.npz", 0.5)
    (cell / "results.json").unlink()
    with pytest.warns(UserWarning, match="recomputed from its config"):
        run_sweep(plan, tmp_path, quiet=True)
    assert _arrays(cell / "trace_bcr.npz") == honest


def test_a_seeded_ray_cell_folder_is_the_librarys(tmp_path):
    """The Ray task's temporary cell folder, seeded with a cell's earlier files (locks never
    travel), is accepted as --out (a retry or a resume used to be refused there)."""
    from bcr_torch.sweep.cell import CellTask
    from bcr_torch.sweep.engines import _portable_cell

    def runner(config, folder):
        return str(make_folder(folder))

    outcome = _portable_cell(runner, CellTask("c0", {}, str(tmp_path)),
                             {"config.json": b"{}", "trace_ce.npz": b"x"})
    assert outcome.status == "done", outcome.error


def test_temporaries_of_earlier_versions_are_still_cleaned(tmp_path):
    (tmp_path / ".tmp-4242-results.json").write_text("an earlier version's leftover")
    (tmp_path / ".tmp-notes").write_text("mine")
    clean_temporaries(tmp_path)
    assert not (tmp_path / ".tmp-4242-results.json").exists()
    assert (tmp_path / ".tmp-notes").read_text() == "mine"
