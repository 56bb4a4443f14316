"""``bcr bench riccati``: batched ``solve_dare`` against a loop of scipy solves, same run.

Prints microseconds per solve of the backend in use (the compiled kernel unless switched off)
and of the pure-torch path, the speed-up over scipy beside its target (issue 12), the largest
relative error against scipy, the cost of a warm-started solve, and backward cost relative to
forward. numpy/scipy BLAS threads are pinned to torch's thread count; both are printed.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import torch

from bcr_torch.benchmarks.timing import best_time, pinned_threads
from bcr_torch.control import riccati_kernel
from bcr_torch.control.riccati import solve_dare

SIZES = [(4, 2), (2, 2), (12, 4)]
BATCHES = [1, 64, 1024, 16384]
SCIPY_SAMPLE = 128  # the scipy loop costs the same per solve at any batch size
TARGETS = {(4, 2, 1): 1.0, (4, 2, 64): 100.0, (4, 2, 1024): 300.0}  # speed-up over scipy
POINT_MASS_TARGETS = {1024: 300.0}  # speed-up over scipy on point-mass models, cheap control
POINT_MASS_SPREAD = 1e-3  # sd of the perturbation of every F, G entry: a posterior's samples
SINGLE_SOLVE_TARGET_US = 20.0  # a single (4, 2) solve, unbatched: below raw SLICOT's ~37 us


def well_conditioned_systems(batch: int, n: int, m: int, seed: int = 0):
    """Random systems with spectral radius in [0.5, 1.2] and Q = I, R = I (float64)."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(batch, n, n, generator=g, dtype=torch.float64)
    rho = torch.linalg.eigvals(A).abs().amax(-1)
    target = 0.5 + 0.7 * torch.rand(batch, generator=g, dtype=torch.float64)
    A = A * (target / rho)[:, None, None]
    B = torch.randn(batch, n, m, generator=g, dtype=torch.float64)
    return A, B, torch.eye(n, dtype=torch.float64), torch.eye(m, dtype=torch.float64)


def point_mass_systems(batch: int, n: int = 4, m: int = 2, seed: int = 0):
    """Models a point-mass controller solves for: the paper's point mass (dt 0.01, marginally
    stable, unit eigenvalues) with every F and G entry perturbed by N(0, POINT_MASS_SPREAD^2),
    as a posterior's samples are, and the experiment's cheap control (experiments/
    pointmass.toml: Q = diag(1, 0.01, 1, 0.01), R = 1e-3 I), the hard case for doubling."""
    from bcr_torch.systems.plants import point_mass

    assert (n, m) == (4, 2), "the point mass has 4 states and 2 inputs"
    plant = point_mass(dt=0.01)
    g = torch.Generator().manual_seed(seed)
    A = plant.F + POINT_MASS_SPREAD * torch.randn(batch, 4, 4, generator=g,
                                                  dtype=torch.float64)
    B = plant.G + POINT_MASS_SPREAD * torch.randn(batch, 4, 2, generator=g,
                                                  dtype=torch.float64)
    Q = torch.diag(torch.tensor([1.0, 0.01, 1.0, 0.01], dtype=torch.float64))
    return A, B, Q, 1e-3 * torch.eye(2, dtype=torch.float64)


def torch_path_time(A, B, Q, R, min_seconds: float) -> float:
    """Seconds per call of the pure-torch path (``kernel="torch"``)."""
    return best_time(lambda: solve_dare(A, B, Q, R, kernel="torch"), min_seconds)


def measure(n: int, m: int, batch: int, min_seconds: float,
            systems=well_conditioned_systems) -> dict[str, float]:
    A, B, Q, R = systems(batch, n, m)
    if batch == 1:  # a user's single solve: unbatched matrices
        A, B = A[0], B[0]
    sol = solve_dare(A, B, Q, R)
    fwd = best_time(lambda: solve_dare(A, B, Q, R), min_seconds)
    torch_fwd = torch_path_time(A, B, Q, R, min_seconds)
    A, B = A.reshape(batch, n, n), B.reshape(batch, n, m)
    sol = solve_dare(A, B, Q, R)

    k = min(batch, SCIPY_SAMPLE)
    An, Bn, Qn, Rn = A[:k].numpy(), B[:k].numpy(), Q.numpy(), R.numpy()

    def scipy_loop():
        return [scipy.linalg.solve_discrete_are(An[i], Bn[i], Qn, Rn) for i in range(k)]

    ref = np.stack(scipy_loop())
    scipy_per = best_time(scipy_loop, min_seconds, repeats=3) / k
    X = sol.X[:k].numpy()
    rel = (np.linalg.norm(X - ref, axis=(-2, -1)) / np.linalg.norm(ref, axis=(-2, -1))).max()

    # Warm start as a controller uses it: the previous step's X for a slightly changed model.
    A2 = A + 1e-3 * torch.randn(A.shape, generator=torch.Generator().manual_seed(1),
                                dtype=A.dtype)
    warm = best_time(lambda: solve_dare(A2, B, Q, R, X0=sol.X), min_seconds)

    Ag, Bg = A.clone().requires_grad_(), B.clone().requires_grad_()

    def forward():
        s = solve_dare(Ag, Bg, Q, R)
        return s.X.sum() + s.K.sum()

    def forward_backward():
        forward().backward()

    fwd_graph = best_time(forward, min_seconds)
    both = best_time(forward_backward, min_seconds)
    return {
        "fwd_us": 1e6 * fwd / batch,
        "torch_us": 1e6 * torch_fwd / batch,
        "scipy_us": 1e6 * scipy_per,
        "speedup": scipy_per * batch / fwd,
        "rel_err": float(rel),
        "warm_us": 1e6 * warm / batch,
        "bwd_over_fwd": (both - fwd_graph) / fwd_graph,
        "ok_frac": float(sol.ok.double().mean()),
        "iters": float(sol.iterations.double().mean()),
    }


def single_solve_calls(A, B, Q, R) -> dict:
    """The calls :func:`single_solve` times on one system (A `(n, n)`, B `(n, m)`, ...), by
    name; each returns the solution X first (a tuple's first element, or ``.X``)."""
    an, bn, qn, rn = (t.numpy() for t in (A, B, Q, R))
    eps = torch.finfo(torch.float64).eps
    calls = {
        "solve_dare": lambda: solve_dare(A, B, Q, R),
        "binding": lambda: riccati_kernel.KERNEL.module.dare_canonical(
            A, B, Q, R, 100, 8, eps**0.5, eps**0.5, True),
        "compiled op": lambda: torch.ops.bcr_torch.dare(A, B, Q, R, None, None, 1, 100, 8,
                                                        eps**0.5, eps**0.5, True, eps),
        "scipy": lambda: scipy.linalg.solve_discrete_are(an, bn, qn, rn),
    }
    if not riccati_kernel.applies(None, A):
        del calls["compiled op"], calls["binding"]
    return calls


def single_solve(rounds: int = 15, seconds: float = 0.05) -> dict[str, float]:
    """Microseconds per call for one (4, 2) system: ``solve_dare``, the kernel's binding it
    calls (``dare_canonical``, its floor), the same solve through the torch operator
    ``bcr_torch::dare`` (the dispatcher's cost) and scipy, interleaved over ``rounds`` rounds
    of ``seconds``, best kept (a busy machine slows one round, not the minimum). Garbage
    collection stays on, as a user's loop has it."""
    import time

    A, B, Q, R = well_conditioned_systems(1, 4, 2)
    calls = single_solve_calls(A[0], B[0], Q, R)
    best = dict.fromkeys(calls, float("inf"))
    for _ in range(rounds):
        for name, call in calls.items():
            count, start = 0, time.perf_counter()
            while (elapsed := time.perf_counter() - start) < seconds:
                call()
                count += 1
            best[name] = min(best[name], elapsed / count)
    return {name: 1e6 * value for name, value in best.items()}


def _print_row(n: int, m: int, batch: int, r: dict[str, float], target: float | None) -> None:
    if target is None:
        mark = ""
    else:
        mark = f">={target:.0f}x " + ("met" if r["speedup"] >= target else "NOT met")
    print(f"{n:>3} {m:>3} {batch:>6} {r['fwd_us']:>8.2f} {r['torch_us']:>9.2f} "
          f"{r['scipy_us']:>9.1f} {r['speedup']:>7.1f}x {mark:>14} "
          f"{r['rel_err']:>12.2e} {r['warm_us']:>8.2f} {r['bwd_over_fwd']:>8.2f} "
          f"{r['iters']:>6.1f} {r['ok_frac']:>5.2f}", flush=True)


def main(quick: bool = False) -> None:
    sizes = SIZES[:1] if quick else SIZES
    batches = [1, 64, 1024] if quick else BATCHES
    min_seconds = 0.05 if quick else 0.2
    probe = torch.zeros(1, 1, 1, dtype=torch.float64)
    kernel = riccati_kernel.applies(None, probe)
    with pinned_threads() as threads:
        print(f"solve_dare vs scipy.linalg.solve_discrete_are loop, float64, {threads}")
        print(f"backend: {'compiled kernel (bcr_torch::dare)' if kernel else 'pure torch'}; "
              "torch us: the pure-torch path (kernel='torch')")
        print("systems: random A with spectral radius in [0.5, 1.2], random B, Q = I, R = I; "
              f"scipy timed on up to {SCIPY_SAMPLE} of them")
        header = (f"{'n':>3} {'m':>3} {'batch':>6} {'bcr us':>8} {'torch us':>9} "
                  f"{'scipy us':>9} {'speedup':>8} {'target':>14} {'max rel err':>12} "
                  f"{'warm us':>8} {'bwd/fwd':>8} {'iters':>6} {'ok':>5}")
        print(header)
        print("-" * len(header))
        for n, m in sizes:
            for batch in batches:
                _print_row(n, m, batch, measure(n, m, batch, min_seconds),
                           TARGETS.get((n, m, batch)))
        print(f"point-mass models (the paper's point mass, entries perturbed by sd "
              f"{POINT_MASS_SPREAD:g}) with cheap control, Q = diag(1, 0.01, 1, 0.01), "
              "R = 1e-3 I:")
        for batch in [b for b in batches if b > 1]:
            _print_row(4, 2, batch, measure(4, 2, batch, min_seconds, point_mass_systems),
                       POINT_MASS_TARGETS.get(batch))
    print("bcr us / warm us: microseconds per solve (cold doubling / warm-started Newton); "
          "bwd/fwd: backward time over forward time; speedup: scipy us / bcr us")
    with pinned_threads():
        single = single_solve(rounds=5 if quick else 15)
    verdict = "met" if single["solve_dare"] <= SINGLE_SOLVE_TARGET_US else "NOT met"
    print(f"a single (4, 2) solve, best of interleaved rounds: solve_dare "
          f"{single['solve_dare']:.1f} us (target <= {SINGLE_SOLVE_TARGET_US:g} us: {verdict})"
          + (f", the kernel's binding alone {single['binding']:.1f} us, through the torch "
             f"operator {single['compiled op']:.1f} us" if "binding" in single else "")
          + f", scipy {single['scipy']:.0f} us")
