"""``bcr bench svi-steps`` measures what it names: its default row is SVIOptions' defaults, and
its error column is the filter's distance from the exact posterior (here: the Kalman filter,
which tests/bcr_torch/benchmarks/test_bench_inference.py holds to the closed form)."""

import numpy as np
import torch
from bcr_torch.inference.svi import SVIOptions

from bcr_torch.benchmarks import inference as problems
from bcr_torch.benchmarks import svi_steps


def test_default_row_is_the_filters_default_and_its_error_is_the_distance_from_kalman(
        monkeypatch):
    assert svi_steps.DEFAULT == (SVIOptions().num_steps, SVIOptions().elbo_draws)
    monkeypatch.setattr(svi_steps, "SETTINGS", [svi_steps.DEFAULT, (1, 16)])
    monkeypatch.setattr(svi_steps, "SEEDS", (0, 1))
    measured = svi_steps.measure((3, 3, 2), 200, 1)["result"]
    data = problems._point_mass_data(3, torch.Generator().manual_seed(0))
    svi, _ = problems._run("svi", *data)  # the filter's own defaults
    kalman, _ = problems._run("kalman", *data)
    mean, ref = svi.mean.numpy(), kalman.mean.numpy()
    sd = np.sqrt(np.diagonal(kalman.covariance.numpy(), axis1=-2, axis2=-1))
    want = float(np.mean(np.abs(mean - ref) / sd))
    assert abs(measured[svi_steps.DEFAULT]["error"]["point mass"] - want) < 1e-6 * want
    for row in measured.values():  # every setting ran every problem and seed
        assert set(row["ms"]) == {"point mass", "RM drift", "direct"}
        assert all(np.isfinite(v) and v > 0 for v in row["error"].values())
        assert set(row["direct_runs"]) == {0, 1}
        assert row["direct_runs"][0].shape == (problems.RUNS,)
