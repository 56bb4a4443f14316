"""``runs.csv`` and ``load_runs``: per-run numbers recomputed from the traces with numpy, the
summary's means over the same runs, sweep folders with their settings, numpy without pandas."""

from __future__ import annotations

import builtins
import json

import numpy as np
import pytest

import bcr_torch
from bcr_torch.errors import InputError
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import run_experiment
from bcr_torch.storage.trace import load_trace


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    # The unprimed Laplacian, 100 steps, bound 8: CE diverges in some runs, the oracle in none.
    cfg = load_config("laplacian-unprimed", ["runs=6", "steps=100", "task.divergence_bound=8",
                                             'controllers=["oracle", "ce", "ofu"]'])
    run_experiment(cfg, out, quiet=True)
    return out, cfg


def test_runs_csv_holds_each_runs_numbers(run_folder):
    out, cfg = run_folder
    table = bcr_torch.load_runs(out)
    oracle = load_trace(out / "trace_oracle.npz")
    J = json.loads((out / "results.json").read_text())["reference"]["J_star"]
    for key in ("oracle", "ce", "ofu"):
        trace = load_trace(out / f"trace_{key}.npz")
        rows = table[table["controller"] == key].sort_values("run")
        cost, lost = trace.cost.numpy(), trace.diverged.numpy()
        assert (rows["diverged"].to_numpy() == lost).all()
        keep = ~lost
        np.testing.assert_allclose(rows["regret"].to_numpy()[keep], (cost - J).sum(0)[keep],
                                   rtol=1e-12, atol=1e-9)
        vs = (cost - oracle.cost.numpy()).sum(0)
        np.testing.assert_allclose(rows["regret_vs_oracle"].to_numpy()[keep], vs[keep],
                                   rtol=1e-12, atol=1e-12)
        assert np.isnan(rows["regret_vs_oracle"].to_numpy()[lost]).all()
        np.testing.assert_allclose(rows["cost"].to_numpy()[keep],
                                   cost[-cfg.window:].mean(0)[keep], rtol=1e-12)
    assert table[table["controller"] == "ce"]["diverged"].sum() > 0  # the case is exercised


def test_the_summary_means_are_the_tables_means(run_folder):
    out, _ = run_folder
    table = bcr_torch.load_runs(out)
    results = json.loads((out / "results.json").read_text())["controllers"]
    for key, summary in results.items():
        rows = table[table["controller"] == key]
        values = rows["regret_vs_oracle"].dropna().to_numpy()
        if summary["regret_vs_oracle"]["mean"] is None:
            assert len(values) == 0
        else:
            np.testing.assert_allclose(values.mean(), summary["regret_vs_oracle"]["mean"],
                                       rtol=1e-12)


def test_without_pandas_it_is_a_dict_of_arrays(run_folder, monkeypatch):
    out, _ = run_folder
    real_import = builtins.__import__

    def no_pandas(name, *args, **kwargs):
        if name == "pandas":
            raise ImportError("no pandas here")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_pandas)
    table = bcr_torch.load_runs(out)
    assert isinstance(table, dict) and table["regret_vs_oracle"].dtype == float
    assert len(table["controller"]) == 18


def test_a_folder_without_runs_says_so(tmp_path):
    with pytest.raises(InputError, match="holds no runs.csv"):
        bcr_torch.load_runs(tmp_path)


def test_the_run_summary_ratio_is_the_paired_bootstrap_of_the_per_run_gain_errors(tmp_path):
    """results.json's gain-error ratio of ce to bcr: the ratio of the per-run means from the
    traces (numpy), with an interval that contains it and counts no excluded run."""
    cfg = load_config("pointmass", ["runs=8", "steps=60", 'controllers=["ce", "bcr"]'])
    results = run_experiment(cfg, tmp_path, quiet=True)
    comparison = results["comparisons"]["gain_error_ratio"]
    assert comparison["baseline"] == "ce"
    window = cfg.window
    errors = {key: load_trace(tmp_path / f"trace_{key}.npz").gain_error[-window:].numpy()
              for key in ("ce", "bcr")}
    per_run = {key: np.nanmean(value, axis=0) for key, value in errors.items()}
    assert comparison["mean"]["ratio"] == pytest.approx(
        per_run["ce"].mean() / per_run["bcr"].mean(), rel=1e-9)
    assert comparison["median"]["ratio"] == pytest.approx(
        np.median(per_run["ce"]) / np.median(per_run["bcr"]), rel=1e-9)
    low, high = comparison["mean"]["ci95"]
    assert low <= comparison["mean"]["ratio"] <= high
    assert comparison["mean"]["excluded_runs"] == 0 and comparison["mean"]["runs"] == 8
