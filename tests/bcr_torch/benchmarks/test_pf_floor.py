"""The particle filter's floor in ``bcr bench inference``: its parts and the late-update
timing beside it (no timing is asserted, only what the figures are made of)."""

import math

import pytest
import torch

from bcr_torch.benchmarks import inference as bench
from bcr_torch.benchmarks.pf_floor import late_update_floor


def test_the_floor_is_the_sum_of_its_timed_parts():
    parts = late_update_floor(runs=4, num=200, d=6, k=2, resampled=0, mh_steps=2)
    assert set(parts) == {"random numbers", "matrix products", "one pass", "total"}
    assert all(math.isfinite(v) and v > 0 for v in parts.values())
    assert math.isclose(parts["total"], parts["random numbers"] + parts["matrix products"]
                        + parts["one pass"])


def test_late_updates_and_their_floor_come_from_one_pf_run_per_round():
    data = bench._point_mass_data(24, torch.Generator().manual_seed(1))
    late_ms, floor, resampled, (first, last) = bench._pf_late_and_floor(
        data, runs=4, particles=200, rounds=1)
    assert (first, last) == (12, 23)  # the second half of a short run
    assert late_ms > 0 and floor["total"] > 0
    assert 0 <= resampled <= bench.RUNS


def test_more_moved_runs_than_runs_is_refused_naming_the_argument():
    with pytest.raises(ValueError, match="resampled"):
        late_update_floor(runs=4, num=50, d=3, k=2, resampled=6, mh_steps=2)
