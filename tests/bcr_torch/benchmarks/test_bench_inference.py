"""``bcr bench inference``: its linear reference is an independent closed form.

The benchmark scores every backend, Kalman included, against ``_linear_reference`` (numpy,
float64: the information form, or a textbook Kalman loop with the Robbins-Monro drift).
Here that reference and the library's Kalman filter, two implementations that share no code,
must agree to round-off on the benchmark's own point-mass data.
"""

import torch

from bcr_torch.benchmarks import inference as bench


def _kalman(problem_data, drift=None):
    f, _ = bench._run("kalman", *problem_data, drift=drift)
    return f


def test_static_reference_is_the_information_form_and_kalman_scores_zero():
    data = bench._point_mass_data(30, torch.Generator().manual_seed(0))
    reference = bench._linear_reference(*data)
    error, ratio = bench._compare(_kalman(data), reference)
    # Round-off of two float64 computations of the same posterior (position variances reach
    # ~1e-9 here); a wrong H, prior or noise term gives errors of order one sd.
    assert error < 1e-6 and abs(ratio - 1) < 1e-6
    # The reference is not the prior: 30 observations moved it by many prior-sd.
    assert float(reference.mean.abs().max()) > 0.5


def test_robbins_monro_reference_is_a_textbook_kalman_with_the_same_drift():
    data = bench._point_mass_data(40, torch.Generator().manual_seed(1))
    reference = bench._linear_reference(*data, rm_alpha=bench.RM_ALPHA,
                                        drift_cov=bench.RM_OMEGA0)
    error, ratio = bench._compare(_kalman(data, bench._robbins_monro()), reference)
    assert error < 1e-6 and abs(ratio - 1) < 1e-6
    # The drift matters: the static posterior of the same data is measurably different.
    static_error, static_ratio = bench._compare(_kalman(data), reference)
    assert static_error > 1e-3 or abs(static_ratio - 1) > 1e-3
