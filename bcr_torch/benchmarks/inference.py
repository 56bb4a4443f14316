"""``bcr bench inference``: per-update time for 100 runs and posterior error, per backend.

Two problems: the point mass (indirect, d = 24, linear; reference = the exact Kalman filter)
and the mass-less particle (direct, d = 10, nonlinear cost model; reference = an adaptively
tempered particle filter with 4-10x more particles; the Pyro NUTS comparison is
``tests/inference/test_direct_problem.py -m slow``). Error = mean over runs and coordinates of
|mean - reference mean| / reference posterior sd; sd ratio = mean of backend sd / reference sd.
"""

from __future__ import annotations

import math
import time

import scipy.linalg
import torch

import inference as inf
from bcr_torch.observation_models import (
    direct_cost_observation_model,
    indirect_observation_model,
    q_matrix,
)

RUNS = 100


def _point_mass_data(steps: int, gen: torch.Generator):
    dt, mass = 0.01, 1.0
    f = torch.tensor(
        [[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt], [0, 0, 0, 1]], dtype=torch.float64
    )
    g = torch.tensor([[0, 0], [dt / mass, 0], [0, 0], [0, dt / mass]], dtype=torch.float64)
    # The paper's sqrt(dt) diag(0, 1/4, 0, 1/4) is singular; regularise the position rows.
    noise = math.sqrt(dt) * torch.diag(torch.tensor([1e-4, 0.25, 1e-4, 0.25], dtype=torch.float64))
    x = torch.randn(RUNS, 4, generator=gen, dtype=torch.float64)
    contexts, observations = [], []
    tril = torch.linalg.cholesky(noise)
    for _ in range(steps):
        u = torch.randn(RUNS, 2, generator=gen, dtype=torch.float64)
        xi = torch.randn(RUNS, 4, generator=gen, dtype=torch.float64) @ tril.T
        x_next = x @ f.T + u @ g.T + xi
        contexts.append(torch.cat([x, u], -1))
        observations.append(x_next)
        x = x_next
    model = indirect_observation_model(4, 2, noise)
    return (
        model,
        torch.zeros(24, dtype=torch.float64),
        torch.eye(24, dtype=torch.float64),
        (
            contexts,
            observations,
        ),
    )


def _direct_data(steps: int, gen: torch.Generator):
    eye = torch.eye(2, dtype=torch.float64)
    v = torch.as_tensor(scipy.linalg.solve_discrete_are(*(eye.numpy(),) * 4))
    model = direct_cost_observation_model(2, 2, math.sqrt(0.1))
    theta_true = model.transform.from_factor(
        torch.linalg.cholesky(q_matrix(eye, eye, eye, eye, v)).mT
    )
    contexts, observations = [], []
    for _ in range(steps):
        x = torch.randn(RUNS, 2, generator=gen, dtype=torch.float64)
        u = torch.randn(RUNS, 2, generator=gen, dtype=torch.float64)
        cost = (x**2).sum(-1, keepdim=True) + (u**2).sum(-1, keepdim=True)
        cost = cost + math.sqrt(0.1) * torch.randn(RUNS, 1, generator=gen, dtype=torch.float64)
        contexts.append(torch.cat([x, u, x + u], -1))
        observations.append(cost)
    prior_mean = theta_true + 0.3
    return model, prior_mean, 0.1 * torch.eye(10, dtype=torch.float64), (contexts, observations)


def _run(name, model, prior_mean, prior_cov, data, **options):
    f = inf.make_filter(name, model, prior_mean, prior_cov, batch_shape=(RUNS,), **options)
    contexts, observations = data
    elapsed = 0.0
    for t, (z, y) in enumerate(zip(contexts, observations, strict=True)):
        start = time.perf_counter()
        f.update(y, z)
        if t >= 2:  # the first updates warm up allocators
            elapsed += time.perf_counter() - start
    return f, 1e3 * elapsed / max(1, len(contexts) - 2)


def _compare(f, reference):
    sd = reference.covariance.diagonal(dim1=-2, dim2=-1).sqrt()
    error = float(((f.mean - reference.mean).abs() / sd).mean())
    ratio = float((f.covariance.diagonal(dim1=-2, dim2=-1).sqrt() / sd).mean())
    return error, ratio


def main(quick: bool = False) -> None:
    torch.set_default_dtype(torch.float64)
    # The point-mass posterior's tiny position variances produce subnormal floats, which are
    # 10-100x slower on x86 CPUs; flushing them to zero is harmless at these magnitudes.
    torch.set_flush_denormal(True)
    steps = 30 if quick else 60
    direct_steps = 20 if quick else 40
    particles = 1000
    rows = []
    gen = torch.Generator().manual_seed(0)
    model, mean, cov, data = _point_mass_data(steps, gen)
    reference, _ = _run("kalman", model, mean, cov, data)
    for name, options in [
        ("kalman", {}),
        ("ukf", {"preset": "unweighted"}),
        ("pf", {"num_particles": particles}),
        ("svi", {"num_steps": 1}),
    ]:
        f, ms = _run(name, model, mean, cov, data, **options)
        rows.append(("point mass (d=24)", name, ms, *_compare(f, reference)))
    model, mean, cov, data = _direct_data(direct_steps, gen)
    ref_particles = 4000 if quick else 10000
    reference, _ = _run("pf", model, mean, cov, data, num_particles=ref_particles, seed=1)
    for name, options in [
        ("ukf", {"preset": "unweighted"}),
        ("pf", {"num_particles": particles}),
        ("svi", {"num_steps": 3}),
    ]:
        f, ms = _run(name, model, mean, cov, data, **options)
        rows.append(("direct (d=10)", name, ms, *_compare(f, reference)))
    print(f"inference backends, {RUNS} runs, float64, torch threads={torch.get_num_threads()}")
    print(f"point mass: {steps} updates, reference = exact Kalman filter")
    print(
        f"direct: {direct_steps} updates, "
        f"reference = tempered particle filter with {ref_particles} particles"
    )
    print(f"{'problem':<18} {'backend':<7} {'ms/update':>10} {'error (sd)':>11} {'sd ratio':>9}")
    for problem, name, ms, error, ratio in rows:
        print(f"{problem:<18} {name:<7} {ms:>10.3f} {error:>11.3g} {ratio:>9.3f}")
