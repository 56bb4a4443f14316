"""The floor of a late particle-filter update, for ``bcr bench inference``.

A late point-mass update (the locally optimal proposal, no tempering) must at least draw its
random numbers, form its cloud-sized matrix products and pass over its cloud once. Each of
these is timed here alone, at the update's own shapes, through the same torch primitives the
filter uses, into buffers made beforehand (no allocation or page fault counted), best of
rounds. Their sum is what the update would cost if nothing else did: the elementwise passes,
copies and small-op dispatch between them are what the filter spends above it.
"""

from __future__ import annotations

import torch

from bcr_torch.benchmarks.timing import best_time

__all__ = ["direct_update_floor", "late_update_floor"]


def late_update_floor(runs: int, num: int, d: int, k: int, resampled: int, mh_steps: int,
                      seed: int = 0) -> dict[str, float]:
    """Milliseconds of each part of one late update's irreducible work.

    Args:
        runs, num, d, k: runs, particles, parameter and observation dimensions.
        resampled: runs that resample (and take the exact MH move) in the update.
        mh_steps: the move's sweeps.

    Returns ``{"random numbers", "matrix products", "one pass", "total"}``. The random
    numbers: float32 normals for the drift (d per particle), the observation noise (k) and
    each sweep's proposal (d per particle of a resampled run), float64 uniforms for the
    sweeps and the systematic resampling. The products: the cloud's predictions for the
    weights and for the innovation and the gain's correction (float64), the drift noise's
    factor (float32); for the resampled runs the weighted covariance, the whitening and
    un-whitening (float64) and the quadratic forms of the current and proposed points
    (float32, ``mh_steps + 1`` of them). One pass: the float64 cloud copied once.
    """
    if not 0 <= resampled <= runs:
        raise ValueError(f"resampled: expected a count of runs in 0..{runs}, got {resampled}")
    gen = torch.Generator().manual_seed(seed)
    f32, f64 = torch.float32, torch.float64

    def normal(*shape, dtype=f32):
        return torch.randn(*shape, generator=gen, dtype=dtype)

    cloud, res = normal(runs, num, d, dtype=f64), int(resampled)
    h_t, gain_t = normal(runs, d, k, dtype=f64), normal(runs, k, d, dtype=f64)
    drift_t, noise_t = normal(runs, d, d), normal(k, k)
    predictions, innovation = torch.empty(runs, num, k, dtype=f64), normal(runs, num, k,
                                                                          dtype=f64)
    white32, drift_noise = normal(runs, num, d), torch.empty(runs, num, d, dtype=f32)
    white_v, noise = normal(runs, num, k), torch.empty(runs, num, k, dtype=f32)
    moved = torch.empty_like(cloud)
    normals = torch.empty(runs * num * (d + k) + res * num * d * mh_steps, dtype=f32)
    uniforms = torch.empty(res * num * mh_steps + runs, dtype=f64)
    sub, sub32 = cloud[:res], cloud[:res].to(f32)
    square, forms = normal(res, d, d, dtype=f64), normal(res, d, d + 1)
    shift, gram = normal(res, 1, d, dtype=f64), torch.empty(res, d, d, dtype=f64)
    whitened = torch.empty(res, num, d, dtype=f64)
    products = torch.empty(res, num, d + 1, dtype=f32)
    copy = torch.empty_like(cloud)

    def draws():
        torch.randn(normals.shape, generator=gen, dtype=f32, out=normals)
        torch.rand(uniforms.shape, generator=gen, dtype=f64, out=uniforms)

    def products_of_the_step():
        torch.bmm(cloud, h_t, out=predictions)  # predictions for the weights
        torch.bmm(cloud, h_t, out=predictions)  # and for the innovation
        torch.bmm(white32, drift_t, out=drift_noise)  # the drift noise L e
        torch.matmul(white_v, noise_t, out=noise)  # the observation noise
        torch.baddbmm(cloud, innovation, gain_t, out=moved)  # the gain's correction
        if res:
            torch.bmm(sub.transpose(-1, -2), sub, out=gram)  # weighted covariance
            torch.baddbmm(shift, sub, square, out=whitened)  # whitening
            for _ in range(mh_steps + 1):
                torch.bmm(sub32, forms, out=products)  # quadratic forms
            torch.baddbmm(shift, sub, square, out=whitened)  # un-whitening

    parts = {
        "random numbers": 1e3 * best_time(draws),
        "matrix products": 1e3 * best_time(products_of_the_step),
        "one pass": 1e3 * best_time(lambda: copy.copy_(cloud)),
    }
    parts["total"] = sum(parts.values())
    return parts


def direct_update_floor(runs: int, num: int, n: int, m: int, cloud_evaluations: float,
                        proposals: float, seed: int = 0) -> dict[str, float]:
    """Milliseconds of the irreducible work of a static direct-problem update (tempered
    resample-move with the history move), at its own shapes.

    Args:
        runs, num: runs and particles; n, m: state and control sizes (k = n + m, the
            Q-function's size; d = k(k+1)/2 parameters, D = d + n(n+1)/2 features).
        cloud_evaluations: the update's evaluations of a whole cloud's likelihood or target
            (tempering stages plus, for the runs that moved, the move's log densities), in
            units of one `(runs, num)` cloud.
        proposals: the move's proposals, in the same units (each needs d normals per
            particle and a uniform).

    Returns ``{"evaluations", "random numbers", "total"}``. One evaluation's primitives: M =
    m^T m for every particle (a batched k x k product), M22^-1 M21 (a batched m x m solve)
    and the Schur complement's product, and the quadratic form of the D features with the
    run's matrix (one batched product per run); the elementwise passes around them are what
    the filter spends above the floor.
    """
    gen = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    k = n + m
    d, features = k * (k + 1) // 2, k * (k + 1) // 2 + n * (n + 1) // 2
    flat = runs * num
    upper = torch.randn(flat, k, k, generator=gen, dtype=f64).triu_()
    upper.diagonal(dim1=-2, dim2=-1).abs_().add_(1.0)
    q = torch.empty(flat, k, k, dtype=f64)
    phi = torch.randn(runs, num, features, generator=gen, dtype=f64)
    quad = torch.randn(runs, features, features, generator=gen, dtype=f64)
    quad_out = torch.empty(runs, num, features, dtype=f64)
    schur = torch.empty(flat, n, n, dtype=f64)
    normals = torch.empty(max(1, round(proposals * flat)) * d, dtype=torch.float32)
    uniforms = torch.empty(max(1, round(proposals * flat)), dtype=f64)

    def one_evaluation():
        torch.bmm(upper.transpose(-1, -2), upper, out=q)
        gain = torch.linalg.solve(q[:, n:, n:], q[:, n:, :n])
        torch.bmm(q[:, :n, n:], gain, out=schur)
        torch.bmm(phi, quad, out=quad_out)

    def draws():
        torch.randn(normals.shape, generator=gen, dtype=torch.float32, out=normals)
        torch.rand(uniforms.shape, generator=gen, dtype=f64, out=uniforms)

    parts = {"evaluations": 1e3 * best_time(one_evaluation) * cloud_evaluations,
             "random numbers": 1e3 * best_time(draws)}
    parts["total"] = sum(parts.values())
    return parts
