"""The regimes benchmark's scoring on synthetic per-run regrets (the simulation is tested
elsewhere; the benchmark itself is a CLI command)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from bcr_torch.analysis.scoring import paired_ratio
from bcr_torch.benchmarks.regimes import _print_regime


def test_ratio_of_paired_means_and_its_interval():
    b = np.array([1.0, 2.0, 3.0, 4.0])
    ratio, low, high = paired_ratio(2 * b, b)
    assert ratio == 2.0 and low == 2.0 and high == 2.0  # every resample has the same ratio


def test_a_diverged_baseline_is_never_the_best_and_a_diverged_run_is_infinitely_bad(capsys):
    nan = np.nan
    regrets = {"ce": np.array([nan, nan, nan, 1.0]),
               "ce-explore(sigma0=0.1)": np.array([4.0, 5.0, 6.0, 1.0]),
               "ce-explore(sigma0=0.3)": np.array([1.0, 1.0, nan, 1.0]),
               "ofu-anneal": np.array([2.0, 2.5, 3.0, 1.0])}
    # The oracle lost run 4: it is left out of every pairing, whatever the controllers did.
    result = {"regrets": regrets, "seconds": dict.fromkeys(regrets, 0.0),
              "excluded": np.array([False, False, False, True]),
              "config": SimpleNamespace(description="synthetic", runs=4, steps=1, seed=0)}
    summary = _print_regime("synthetic", result)
    assert summary["best"] == {"mean": "ce-explore(sigma0=0.1)",
                               "median": "ce-explore(sigma0=0.1)"}
    assert summary["ratios"]["ofu-anneal"]["mean"].ratio == 0.5
    assert summary["ratios"]["ofu-anneal"]["mean"].excluded_runs == 1
    assert summary["ratios"]["ofu-anneal"]["median"].ratio == 0.5
    assert summary["ratios"]["ce-explore(sigma0=0.3)"]["mean"].ratio == np.inf
    out = capsys.readouterr().out
    assert "<- best CE baseline" in out and "1 excluded" in out


def test_the_regimes_run_every_explore_level_as_its_own_controller():
    from bcr_torch.benchmarks.regimes import regime_labels
    from bcr_torch.running.config import load_config

    labels = regime_labels(load_config("laplacian-unprimed"))
    assert "oracle" not in labels and "ce" in labels
    assert [lab for lab in labels if lab.startswith("ce-explore")] == [
        "ce-explore(sigma0=0.1)", "ce-explore(sigma0=0.3)", "ce-explore(sigma0=1)"]


def test_an_always_diverging_controller_has_an_infinite_interval_not_nan():
    """Every resample of a controller that lost every run is infinite: its interval is
    [inf, inf] (interpolating between two infinities would give NaN)."""
    ratio, low, high = paired_ratio(np.full(5, np.inf), np.arange(1.0, 6.0))
    assert ratio == low == high == np.inf
    # One lost run of five: some resamples miss it (finite), others hit it (inf).
    a = np.array([1.0, 1.0, 1.0, 1.0, np.inf])
    ratio, low, high = paired_ratio(a, np.ones(5))
    assert ratio == np.inf and low == 1.0 and high == np.inf
