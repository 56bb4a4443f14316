"""The recommended controller's targets over scoreboard rows (hand-made rows, verdicts by the
rules' text), and each regime's primed flag against its own overrides."""

from __future__ import annotations

import math

import pytest
import torch

from bcr_torch.suite.regimes import REGIMES, SystemInfo
from bcr_torch.suite.targets import check_targets, overall_text, targets_text


def _row(system, regime, controller, ratio, median=None, diverged=0, base="ce"):
    median = ratio if median is None else median
    return {"system": system, "regime": regime, "controller": controller,
            "diverged_runs": diverged, "best_ce_baseline": base, "ratio_to_best_ce": ratio,
            "ratio_ci95_low": ratio * 0.9, "ratio_ci95_high": ratio * 1.1,
            "best_ce_baseline_median": base, "median_ratio_to_best_ce": median,
            "median_ratio_ci95_low": median * 0.9, "median_ratio_ci95_high": median * 1.1}


def _verdicts(rows, statistic="mean"):
    return {(c.system, c.regime): (c.met, c.limit) for c in check_targets(rows, "auto")
            if c.statistic == statistic}


def test_primed_cells_are_held_to_1_1():
    rows = [_row("a", "primed", "ce", 1.0), _row("a", "primed", "auto", 1.05),
            _row("b", "primed", "ce", 1.0), _row("b", "primed", "auto", 1.2)]
    assert _verdicts(rows) == {("a", "primed"): (True, 1.1), ("b", "primed"): (False, 1.1)}


def test_unprimed_cells_set_a_target_only_where_some_controller_reaches_it():
    rows = [_row("a", "unprimed", "ce", 1.0), _row("a", "unprimed", "ofu", 0.4),
            _row("a", "unprimed", "auto", 0.6),
            _row("b", "unprimed", "ce", 1.0), _row("b", "unprimed", "auto", 0.8),
            _row("b", "unprimed", "oracle", math.nan)]
    assert _verdicts(rows) == {("a", "unprimed"): (False, 0.5), ("b", "unprimed"): (True, None)}


def test_a_diverged_run_the_baseline_did_not_have_is_a_miss():
    rows = [_row("a", "primed", "ce", 1.0), _row("a", "primed", "auto", 0.9, diverged=1),
            _row("b", "primed", "ce", 1.0, diverged=2),
            _row("b", "primed", "auto", 0.9, diverged=1)]
    assert _verdicts(rows) == {("a", "primed"): (False, 1.1), ("b", "primed"): (True, 1.1)}


def test_the_text_counts_and_lists_the_misses():
    rows = [_row("a", "primed", "ce", 1.0), _row("a", "primed", "auto", 1.3, median=1.0)]
    text = "\n".join(targets_text(check_targets(rows, "auto"), "auto"))
    assert "ratio of means: primed 0 of 1 met" in text
    assert "ratio of medians: primed 1 of 1 met" in text
    assert "missed: a x primed: 1.3" in text


_INFO = SystemInfo(2, 1, torch.eye(2), True, torch.ones(2, 1), torch.eye(2))


@pytest.mark.parametrize("name", list(REGIMES))
def test_a_regime_is_primed_exactly_when_its_overrides_prime(name):
    overrides = REGIMES[name].overrides(_INFO, 100)
    primes = any(o.startswith("task.prime_steps=") and o != "task.prime_steps=0"
                 for o in overrides)
    assert REGIMES[name].primed == primes


def test_a_lone_diverged_run_is_a_miss_even_without_a_ratio():
    rows = [_row("a", "primed", "ce", math.nan, diverged=0),
            _row("a", "primed", "auto", math.nan, diverged=3)]
    assert _verdicts(rows) == {("a", "primed"): (False, 1.1)}
    rows[1]["diverged_runs"] = 0
    assert _verdicts(rows) == {}  # no ratio and nothing lost: nothing to check


def test_a_regime_the_library_does_not_know_sets_no_target():
    rows = [_row("a", "old-regime", "ce", 1.0), _row("a", "old-regime", "auto", 9.0)]
    assert _verdicts(rows) == {}


def test_the_overall_line_is_the_geometric_mean_over_every_cell():
    rows = [_row("a", "primed", "auto", 0.5, median=4.0), _row("b", "unprimed", "auto", 8.0),
            _row("c", "primed", "auto", math.inf), _row("d", "primed", "auto", math.nan)]
    text = "\n".join(overall_text(rows, ["auto"]))
    geomean = math.exp((math.log(0.5) + math.log(8.0) + math.log(1e9)) / 3)  # nan left out
    assert f"auto by mean: {geomean:.3g} over 3 cells; 1 / 2 / 1" in text
    assert "auto by median: " in text


def test_the_overall_line_sums_the_simulation_seconds():
    rows = [{**_row("a", "primed", "auto", 1.0), "wall_seconds": 2.5},
            {**_row("b", "primed", "auto", 2.0), "wall_seconds": 4.0}]
    assert "over 2 cells; 1 / 0 / 0; 6 s" in "\n".join(overall_text(rows, ["auto"]))
