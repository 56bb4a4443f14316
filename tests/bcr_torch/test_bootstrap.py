"""The hand-written bootstrap against scipy.stats.bootstrap on the same generator."""

import math
import warnings

import numpy as np
import pytest
from scipy import stats

from bcr_torch.bootstrap import bootstrap


def scipy_interval(sample, statistic, method, seed, batch=None, vectorized=None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = stats.bootstrap((sample,), statistic, n_resamples=2000, method=method,
                              batch=batch, vectorized=vectorized,
                              rng=np.random.default_rng(seed))
    return res.confidence_interval.low, res.confidence_interval.high, res.standard_error


@pytest.mark.parametrize("method", ["BCa", "percentile"])
@pytest.mark.parametrize("statistic", [np.mean, np.median])
@pytest.mark.parametrize("n, shape", [(2, "normal"), (7, "normal"), (100, "lognormal"),
                                      (100, "heavy"), (301, "normal")])
def test_the_interval_is_scipys(method, statistic, n, shape):
    g = np.random.default_rng(n)
    sample = {"normal": g.normal(size=n), "lognormal": g.lognormal(sigma=1.5, size=n),
              "heavy": g.standard_t(1.5, size=n)}[shape]
    ours = bootstrap(sample, statistic, method=method, n_resamples=2000,
                     rng=np.random.default_rng(3))
    low, high, se = scipy_interval(sample, statistic, method, 3)
    for mine, theirs in ((ours.low, low), (ours.high, high), (ours.standard_error, se)):
        if math.isnan(theirs):
            assert math.isnan(mine)
        else:
            assert mine == pytest.approx(theirs, rel=1e-12, abs=1e-14)


def test_a_vectorised_statistic_in_batches_is_scipys():
    """The regret slope's use: a statistic of the resampled indices, 200 resamples a call."""
    g = np.random.default_rng(1)
    values = g.normal(size=(50, 8)).cumsum(-1)

    def statistic(index, axis=-1):
        return values[index].mean(-2)[..., -1] - values[index].mean(-2)[..., 0]

    ours = bootstrap(np.arange(50), statistic, method="percentile", n_resamples=2000,
                     batch=200, rng=np.random.default_rng(0))
    low, high, se = scipy_interval(np.arange(50), statistic, "percentile", 0, batch=200,
                                   vectorized=True)
    assert (ours.low, ours.high) == pytest.approx((low, high), rel=1e-12)
    assert ours.standard_error == pytest.approx(se, rel=1e-12)


def test_a_bca_interval_that_cannot_be_computed_is_nan():
    """The minimum of nine zeros and a one: every jackknife value is 0, so the acceleration
    is 0 / 0; scipy gives NaN there too."""
    sample = np.array([0.0] * 9 + [1.0])
    ours = bootstrap(sample, np.min, method="BCa", n_resamples=2000,
                     rng=np.random.default_rng(0))
    low, high, _ = scipy_interval(sample, np.min, "BCa", 0)
    assert math.isnan(low) and math.isnan(ours.low) and math.isnan(ours.high)


def test_a_bad_method_is_named():
    with pytest.raises(ValueError, match="method must be one of"):
        bootstrap(np.arange(3.0), np.mean, method="bca", n_resamples=10,
                  rng=np.random.default_rng(0))


@pytest.mark.parametrize("sample, resamples, match", [
    (np.arange(1.0), 10, "sample must be 1-D with at least 2 values"),
    (np.ones((3, 2)), 10, "sample must be 1-D"),
    (np.arange(3.0), 0, "n_resamples must be an integer >= 1"),
])
def test_bad_input_is_named(sample, resamples, match):
    with pytest.raises(ValueError, match=match):
        bootstrap(sample, np.mean, method="percentile", n_resamples=resamples,
                  rng=np.random.default_rng(0))
