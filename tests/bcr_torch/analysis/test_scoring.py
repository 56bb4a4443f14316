"""The paired bootstrap behind every ratio the library prints, against closed forms, exhaustive
enumeration of the resamples, and scipy's bootstrap."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy import stats

from bcr_torch.analysis.scoring import (
    as_scores,
    best_baseline,
    compare,
    mean_ci,
    paired_ratio,
)
from bcr_torch.errors import InputError


def test_the_ratio_is_the_ratio_of_the_statistics_of_the_comparable_runs():
    rng = np.random.default_rng(3)
    a, b = rng.lognormal(size=25), rng.lognormal(size=25)
    assert paired_ratio(a, b).ratio == pytest.approx(a.sum() / b.sum(), rel=1e-12)
    assert paired_ratio(a, b, "median").ratio == pytest.approx(np.median(a) / np.median(b))


def test_the_interval_matches_the_exhaustive_bootstrap_distribution():
    """R = 5: all 5^5 resamples are equally likely; the 2000-resample percentiles must lie
    within the exact distribution's 1%-4% and 96%-99% quantiles (seed 0)."""
    a = np.array([1.0, 3.0, 2.0, 8.0, 4.0])
    b = np.array([2.0, 2.0, 3.0, 1.0, 5.0])
    exact = np.sort([a[list(idx)].mean() / b[list(idx)].mean()
                     for idx in itertools.product(range(5), repeat=5)])
    result = paired_ratio(a, b, seed=0)
    low_band = np.quantile(exact, [0.01, 0.04])
    high_band = np.quantile(exact, [0.96, 0.99])
    assert low_band[0] <= result.low <= low_band[1]
    assert high_band[0] <= result.high <= high_band[1]


def test_a_run_no_controller_can_be_compared_on_is_excluded_not_infinitely_bad():
    """The issue's case: the oracle (or L*) failed on one run, blank for every controller;
    the controller is 2x better on every other run."""
    baseline = np.array([2.0, 4.0, 6.0, 8.0, 10.0])
    excluded = np.array([False, False, True, False, False])
    a = as_scores(baseline / 2, excluded=excluded)
    b = as_scores(baseline, excluded=excluded)
    for statistic in ("mean", "median"):
        result = paired_ratio(a, b, statistic)
        assert (result.ratio, result.low, result.high) == (0.5, 0.5, 0.5)
        assert result.excluded_runs == 1 and result.runs == 4
    # Without the excluded mask the blank run reads as lost for both: the mean ratio is inf/inf.
    blank = np.where(excluded, np.nan, baseline)
    assert paired_ratio(as_scores(blank / 2), as_scores(blank)).ratio == np.inf


def test_scores_mark_diverged_runs_inf_and_excluded_runs_nan():
    scores = as_scores([1.0, np.nan, 3.0, 4.0], diverged=[False, True, True, False],
                       excluded=[False, False, False, True])
    assert scores[0] == 1.0 and np.isinf(scores[1]) and np.isinf(scores[2])
    assert np.isnan(scores[3])


def test_the_best_baseline_is_best_under_each_statistic_and_never_one_that_diverged():
    scores = {
        "ce": np.array([1.0, 1.0, 1.0, 1.0, np.inf]),        # lowest median, but one loss
        "ce-explore(sigma0=0.1)": np.array([9.0, 2.0, 2.0, 2.0, 2.0]),   # mean 3.4, median 2
        "ce-explore(sigma0=1)": np.array([3.0, 3.0, 3.0, 3.0, 3.0]),     # mean 3, median 3
        "bcr": np.array([0.1] * 5),                           # not a baseline
    }
    assert best_baseline(scores, statistic="mean") == "ce-explore(sigma0=1)"
    assert best_baseline(scores, statistic="median") == "ce-explore(sigma0=0.1)"
    assert best_baseline({"bcr": np.ones(3)}) is None


def test_compare_gives_both_statistics_and_an_unknown_statistic_names_the_choices():
    a, b = np.array([1.0, 2.0, 30.0]), np.array([2.0, 2.0, 2.0])
    both = compare(a, b)
    assert both["mean"].ratio == pytest.approx(33 / 6)
    assert both["median"].ratio == pytest.approx(1.0)
    with pytest.raises(InputError, match="statistic must be one of mean, median"):
        paired_ratio(a, b, "trimmed")


def test_mean_ci_agrees_with_scipy_percentile_bootstrap():
    values = np.random.default_rng(7).exponential(size=40)
    ours = mean_ci(values)
    ref = stats.bootstrap((values,), np.mean, method="percentile", n_resamples=20000,
                          random_state=1).confidence_interval
    spread = values.std(ddof=1) / np.sqrt(len(values))
    assert ours[0] == pytest.approx(ref.low, abs=0.15 * spread)
    assert ours[1] == pytest.approx(ref.high, abs=0.15 * spread)
