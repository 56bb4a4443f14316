"""The single-solve benchmark times what it names: every call it times solves its system to
scipy's X."""

import numpy as np
import scipy.linalg
import torch

from bcr_torch.benchmarks import riccati as bench
from bcr_torch.control import riccati_kernel


def test_every_timed_call_solves_the_system_to_scipys_answer():
    A, B, Q, R = bench.well_conditioned_systems(1, 4, 2)
    A, B = A[0], B[0]
    want = scipy.linalg.solve_discrete_are(A.numpy(), B.numpy(), Q.numpy(), R.numpy())
    calls = bench.single_solve_calls(A, B, Q, R)
    kernel = riccati_kernel.applies(None, torch.ones(1, dtype=torch.float64))
    assert set(calls) == {"solve_dare", "scipy"} | ({"binding", "compiled op"} if kernel
                                                    else set())
    for name, call in calls.items():
        out = call()
        X = out.X if hasattr(out, "X") else out[0] if isinstance(out, tuple) else out
        X = X.numpy() if isinstance(X, torch.Tensor) else X
        assert np.allclose(X, want, rtol=1e-9, atol=1e-10), name


def test_single_solve_reports_a_time_for_every_call():
    timed = bench.single_solve(rounds=1, seconds=0.002)
    A, B, Q, R = bench.well_conditioned_systems(1, 4, 2)
    assert set(timed) == set(bench.single_solve_calls(A[0], B[0], Q, R))
    assert all(v > 0 for v in timed.values())
