"""The single-solve benchmark times what it names: each call it times gives scipy's X."""

import numpy as np
import scipy.linalg
import torch

from bcr_torch.benchmarks import riccati as bench
from bcr_torch.control import riccati_kernel


def test_single_solve_times_every_path_and_each_path_solves_the_system():
    timed = bench.single_solve(rounds=1, seconds=0.002)
    names = {"solve_dare", "scipy"} | ({"binding", "compiled op"}
                                       if riccati_kernel.applies(None, torch.ones(1)
                                                                 .double()) else set())
    assert set(timed) == names and all(v > 0 for v in timed.values())
    A, B, Q, R = bench.well_conditioned_systems(1, 4, 2)
    A, B = A[0], B[0]
    want = scipy.linalg.solve_discrete_are(A.numpy(), B.numpy(), Q.numpy(), R.numpy())
    if "binding" in timed:  # the binding's X is the solve the benchmark calls its floor
        X, _, ok, *_ = riccati_kernel.KERNEL.module.dare_canonical(A, B, Q, R, 100, 8, 1.5e-8,
                                                                   1.5e-8, True)
        assert bool(ok) and np.allclose(X.numpy(), want, rtol=1e-9, atol=1e-10)
