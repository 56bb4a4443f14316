"""``bcr bench inference``: per-update time for 100 runs and posterior error, per backend.

Two problems: the point mass (indirect, d = 24, linear; reference = the exact posterior in
closed form, computed in numpy float64 independently of every backend: the information form
from all observations at once without drift, a textbook Kalman loop with the Robbins-Monro
drift) and the mass-less particle (direct, d = 10, nonlinear cost model; reference = the exact
posterior per run by importance sampling around its MAP, which the Pyro NUTS comparison in
``tests/inference/test_direct_problem.py -m slow`` confirms on one data set). Error = mean
over runs and coordinates of |mean - reference mean| / reference posterior sd; sd ratio = mean
of backend sd / reference sd. Times: the best of TIMING_ROUNDS passes, interleaved over the
backends. ``--quick`` runs one pass, the PF rows on 20 of the 100 runs.
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
import scipy.linalg
import torch

import bcr_torch.inference as inf
from bcr_torch.inference import _kalman_kernel
from bcr_torch.systems.observation_models import (
    direct_cost_observation_model,
    indirect_observation_model,
    q_matrix,
)

RUNS = 100
TIMING_ROUNDS = 3  # passes over the data per backend, interleaved; the best is printed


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


class _Reference:
    """Posterior mean `(R, d)` and covariance `(R, d, d)`, as :func:`_compare` reads them."""

    def __init__(self, mean, covariance):
        self.mean, self.covariance = mean, covariance


def _observation_matrices(contexts, n: int) -> np.ndarray:
    """H_t = kron(I_n, z_t') `(T, R, n, n(n+m))` for w = row-major vec([F G]), in numpy."""
    z = np.stack([c.numpy() for c in contexts])  # (T, R, n+m)
    return np.einsum("ij,trk->trijk", np.eye(n), z).reshape(*z.shape[:2], n, -1)


def _linear_reference(model, prior_mean, prior_cov, data, rm_alpha=None, drift_cov=None):
    """Exact posterior of the linear (indirect) problem, in numpy float64, sharing no code
    with the backends: without drift the information form from all observations at once,
    ``P^-1 = P0^-1 + sum_t H_t' R^-1 H_t``, ``m = P (P0^-1 m0 + sum_t H_t' R^-1 y_t)``; with
    the Robbins-Monro drift a textbook Kalman loop (predict ``P + Omega``, ``K = P H' S^-1``,
    ``m + K nu``, ``P - K S K'``, ``Omega <- (1 - a) Omega + a (K nu)(K nu)'``)."""
    contexts, observations = data
    n = observations[0].shape[-1]
    h = _observation_matrices(contexts, n)
    y = np.stack([o.numpy() for o in observations])  # (T, R, n)
    r = model.noise_cov.numpy().astype(np.float64)
    m0, p0 = prior_mean.numpy().astype(np.float64), prior_cov.numpy().astype(np.float64)
    if rm_alpha is None:
        r_inv, p0_inv = np.linalg.inv(r), np.linalg.inv(p0)
        precision = p0_inv + np.einsum("trki,kl,trlj->rij", h, r_inv, h, optimize=True)
        info = p0_inv @ m0 + np.einsum("trki,kl,trl->ri", h, r_inv, y, optimize=True)
        cov = np.linalg.inv(precision)
        mean = np.einsum("rij,rj->ri", cov, info)
    else:
        runs, d = h.shape[1], h.shape[-1]
        mean = np.broadcast_to(m0, (runs, d)).copy()
        cov = np.broadcast_to(p0, (runs, d, d)).copy()
        omega = np.broadcast_to(drift_cov.numpy(), (runs, d, d)).copy()
        for ht, yt in zip(h, y, strict=True):
            cov = cov + omega
            ht_t = np.swapaxes(ht, -1, -2)
            s = ht @ cov @ ht_t + r
            gain = cov @ ht_t @ np.linalg.inv(s)
            shift = np.einsum("rik,rk->ri", gain, yt - np.einsum("rki,ri->rk", ht, mean))
            mean, cov = mean + shift, cov - gain @ s @ np.swapaxes(gain, -1, -2)
            omega = (1 - rm_alpha) * omega + rm_alpha * shift[:, :, None] * shift[:, None, :]
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    return _Reference(torch.from_numpy(mean), torch.from_numpy(cov))


def _importance_reference(
    model, prior_mean, prior_cov, data, draws, rounds=3, df=4, chunk=250, seed=2
):
    """Exact posterior moments per run by self-normalised importance sampling.

    The direct problem's posterior is unimodal and close to Gaussian (docs/inference.md), so a
    multivariate-t proposal (``df``) at each run's MAP with 1.5x the inverse Hessian fits it;
    ``rounds`` of adaptive IS then move the proposal to the weighted mean and 1.5x the
    weighted covariance of the previous round. Returns the reference (last round) and the
    smallest and median ESS over runs, as fractions of ``draws``.
    """
    contexts, observations = data
    prior = torch.distributions.MultivariateNormal(prior_mean, prior_cov)

    def log_posterior(theta):  # theta (R, [N,] d) -> (R, [N])
        total = prior.log_prob(theta)
        for z, y in zip(contexts, observations, strict=True):
            total = total + model.log_likelihood(y, theta, z)
        return total

    theta = prior_mean.expand(RUNS, -1).clone().requires_grad_(True)
    opt = torch.optim.LBFGS(
        [theta], max_iter=300, tolerance_grad=1e-9, tolerance_change=1e-14,
        line_search_fn="strong_wolfe",
    )

    def closure():
        opt.zero_grad()
        loss = -log_posterior(theta).sum()
        loss.backward()
        return loss

    opt.step(closure)
    mode = theta.detach().requires_grad_(True)
    grad = torch.autograd.grad(-log_posterior(mode).sum(), mode, create_graph=True)[0]
    d = mode.shape[-1]
    hessian = torch.stack(
        [torch.autograd.grad(grad[:, i].sum(), mode, retain_graph=i + 1 < d)[0] for i in range(d)],
        dim=-2,
    )
    centre = mode.detach()
    tril = torch.linalg.cholesky(1.5 * torch.linalg.inv(0.5 * (hessian + hessian.mT)))
    gen = torch.Generator().manual_seed(seed)
    for _ in range(rounds):  # adaptive IS: refit the proposal to the weighted draws
        xs, log_ws = [], []
        for _ in range(0, draws, chunk):
            z = torch.randn(RUNS, chunk, d, generator=gen, dtype=torch.float64)
            chi2 = torch.randn(RUNS, chunk, df, generator=gen, dtype=torch.float64).pow(2).sum(-1)
            x = centre.unsqueeze(-2) + (z / (chi2 / df).sqrt().unsqueeze(-1)) @ tril.mT
            with torch.no_grad():
                log_p = log_posterior(x)
            xs.append(x)
            log_ws.append(log_p + 0.5 * (df + d) * torch.log1p(z.pow(2).sum(-1) / chi2))
        x, w = torch.cat(xs, -2), torch.softmax(torch.cat(log_ws, -1), dim=-1)
        mean = torch.einsum("rn,rnd->rd", w, x)
        centred = x - mean.unsqueeze(-2)
        cov = centred.mT @ (centred * w.unsqueeze(-1))
        centre, tril = mean, torch.linalg.cholesky(1.5 * 0.5 * (cov + cov.mT))
    ess = (1.0 / w.pow(2).sum(-1)) / x.shape[-2]
    return _Reference(mean, cov), (float(ess.min()), float(ess.median()))


def _run(name, model, prior_mean, prior_cov, data, runs=RUNS, drift=None, trusted=False,
         **options):
    """Run a backend on the first ``runs`` runs; returns it and its ms per update.

    ``trusted``: time ``Filter.trusted_update`` (the path the controllers take after
    checking their first update) instead of ``update``.
    """
    f = inf.make_filter(name, model, prior_mean, prior_cov, drift=drift, batch_shape=(runs,),
                        **options)
    step = f.trusted_update if trusted else f.update
    contexts, observations = data
    if runs < RUNS:
        contexts, observations = [z[:runs] for z in contexts], [y[:runs] for y in observations]
    elapsed = 0.0
    for t, (z, y) in enumerate(zip(contexts, observations, strict=True)):
        start = time.perf_counter()
        step(y, z)
        if t >= 2:  # the first updates warm up allocators
            elapsed += time.perf_counter() - start
    return f, 1e3 * elapsed / max(1, len(contexts) - 2)


def _compare(f, reference):
    runs = f.mean.shape[0]
    sd = reference.covariance[:runs].diagonal(dim1=-2, dim2=-1).sqrt()
    error = float(((f.mean - reference.mean[:runs]).abs() / sd).mean())
    ratio = float((f.covariance.diagonal(dim1=-2, dim2=-1).sqrt() / sd).mean())
    return error, ratio


RM_OMEGA0, RM_ALPHA = 1e-6 * torch.eye(24, dtype=torch.float64), 0.05


def _robbins_monro():
    """The paper's drift for the point mass: Omega_0 = (1e-3)^2 I, alpha = 0.05."""
    return inf.RobbinsMonroDrift(RM_OMEGA0, RM_ALPHA)


def _closed_loop_gain_error(backend: str, runs: int, steps: int,
                            options: dict | None = None) -> tuple[float, float]:
    """BCR on the point mass (the paper's Robbins-Monro drift) driven by ``backend`` (with
    ``options``, its ``posterior.options`` values): the gain error over the config's summary
    window (mean over runs) and the seconds it took."""
    from bcr_torch.running.config import load_config
    from bcr_torch.running.experiment import build_controller, build_task, summarise
    from bcr_torch.running.simulate import simulate

    overrides = [f"runs={runs}", f"steps={steps}", f'posterior.backend="{backend}"']
    overrides += [f"posterior.options.{backend}.{k}={v}" for k, v in (options or {}).items()]
    cfg = load_config("pointmass", overrides)
    task = build_task(cfg)
    start = time.perf_counter()
    trace = simulate(task, build_controller("bcr", cfg), cfg.steps, cfg.seed, progress=False,
                     threads=None)
    seconds = time.perf_counter() - start
    return summarise(trace, cfg.window)["gain_error"]["mean"], seconds


def main(quick: bool = False) -> None:
    from bcr_torch.benchmarks.timing import pinned_threads
    from bcr_torch.running.runtime import flush_denormal

    # The point-mass posterior's tiny position variances produce subnormal floats, which are
    # 10-100x slower on x86 CPUs; flushing them to zero is harmless at these magnitudes.
    with pinned_threads() as threads, flush_denormal():
        _main(quick, threads)


def _main(quick: bool, threads: str) -> None:
    start = time.perf_counter()
    steps = 30 if quick else 60
    drift_steps = 30 if quick else 200
    direct_steps = 20 if quick else 40
    loop_runs, loop_steps = (5, 200) if quick else (20, 1000)
    particles = 1000
    # --quick runs the PF on fewer runs and scales its time to RUNS runs (its kernels are
    # batched over runs, so time ~ runs; the factor is printed).
    pf_runs = 20 if quick else RUNS
    ref_draws = 2000 if quick else 10000
    rows = []
    gen = torch.Generator().manual_seed(0)

    rounds = 1 if quick else TIMING_ROUNDS

    def measure(problem, problem_data, reference, backends, drift=None):
        # Rounds interleaved over the backends (a load spike hits them alike), the best round
        # kept; every round computes the same numbers (fixed seeds), the errors are the last's.
        best, last = {}, {}
        for _ in range(rounds):
            for i, (name, options) in enumerate(backends):
                options = dict(options)
                runs = options.pop("runs", RUNS)
                f, ms = _run(name, *problem_data, runs=runs, drift=drift() if drift else None,
                             **options)
                best[i] = min(best.get(i, math.inf), ms)
                last[i] = (name, options, runs, f)
        for i, (name, options, runs, f) in last.items():
            label = name + ("*" if options.get("trusted") else "")
            rows.append((problem, label, best[i] * RUNS / runs, runs, *_compare(f, reference)))

    problem_data = _point_mass_data(steps, gen)
    reference = _linear_reference(*problem_data)
    measure("point mass (d=24)", problem_data, reference, [
        ("kalman", {}),
        ("kalman", {"trusted": True}),
        ("ukf", {"preset": "unweighted"}),
        ("pf", {"num_particles": particles, "runs": pf_runs}),
        ("svi", {}),
        ("ngvi", {"num_steps": 1}),
    ])
    drift_data = _point_mass_data(drift_steps, torch.Generator().manual_seed(1))
    drift_reference = _linear_reference(*drift_data, rm_alpha=RM_ALPHA, drift_cov=RM_OMEGA0)
    measure("point mass, RM drift", drift_data, drift_reference, [
        ("kalman", {}),
        ("kalman", {"trusted": True}),
        ("ukf", {"preset": "unweighted"}),
        ("pf", {"num_particles": particles, "runs": pf_runs}),
        ("svi", {}),
        ("ngvi", {"num_steps": 1}),
    ], drift=_robbins_monro)
    pf_late = _pf_late_and_floor(drift_data, pf_runs, particles, rounds)
    problem_data = _direct_data(direct_steps, gen)
    reference, ess = _importance_reference(*problem_data, ref_draws)
    measure("direct (d=10)", problem_data, reference, [
        ("ukf", {"preset": "unweighted"}),
        ("pf", {"num_particles": particles, "runs": pf_runs}),
        ("svi", {}),
        ("ngvi", {"num_steps": 3}),
    ])
    pf_direct = _pf_direct_late_and_floor(problem_data, pf_runs, particles, rounds)
    loop = {name: _closed_loop_gain_error(name, loop_runs, loop_steps)
            for name in ("kalman", "pf", "svi", "ngvi")}
    print(f"inference backends, {RUNS} runs, float64, {threads}")
    print(f"point mass: {steps} updates, reference = exact posterior in closed form (numpy "
          f"information form); with Robbins-Monro drift: {drift_steps} updates, reference = a "
          "numpy textbook Kalman loop with the same drift")
    print(
        f"direct: {direct_steps} updates, reference = exact posterior by importance sampling "
        f"({ref_draws} draws per run, 3 adaptive rounds; ESS min {ess[0]:.0%}, "
        f"median {ess[1]:.0%})"
    )
    print(f"ms/update: the best of {rounds} passes over the data, interleaved over the "
          "backends")
    print("kalman*: Filter.trusted_update, the controllers' path (no per-step input checks)")
    print(f"kalman step: {_kalman_backend()} "
          f"(BCR_KALMAN_BACKEND={_kalman_kernel.KERNEL.default()})")
    if pf_runs < RUNS:
        print(
            f"pf ({particles} particles): measured on {pf_runs} runs, ms/update scaled "
            f"x{RUNS // pf_runs} to {RUNS} runs; its error columns are over those runs"
        )
    print(
        f"{'problem':<21} {'backend':<7} {'ms/update':>10} {'runs':>5} {'error (sd)':>11} "
        f"{'sd ratio':>9}"
    )
    for problem, name, ms, runs, error, ratio in rows:
        print(f"{problem:<21} {name:<7} {ms:>10.3f} {runs:>5} {error:>11.3g} {ratio:>9.3f}")
    late_ms, floor, resampled, (first, last) = pf_late
    print(f"pf, RM drift, late updates ({first}-{last}: the adapted step; the occasional "
          f"tempered run among them): {late_ms:.1f} ms per update; its floor "
          f"{floor['total']:.1f} ms (random numbers {floor['random numbers']:.1f}, matrix "
          f"products {floor['matrix products']:.1f}, one pass over the cloud "
          f"{floor['one pass']:.1f}; {resampled} of {RUNS} runs resampled on average, each "
          "part timed alone through torch at the update's shapes, best of rounds): "
          f"{late_ms / floor['total']:.2f}x")
    direct_ms, direct_floor, evaluations, (first, last) = pf_direct
    print(f"pf, direct (static: tempered resample-move, the history move), late updates "
          f"({first}-{last}): {direct_ms:.1f} ms per update; its floor "
          f"{direct_floor['total']:.1f} ms (the cloud's cost evaluations "
          f"{direct_floor['evaluations']:.1f} for {evaluations:.1f} per update, random numbers "
          f"{direct_floor['random numbers']:.1f}; each timed alone through torch at the "
          f"update's shapes, best of rounds): {direct_ms / direct_floor['total']:.2f}x")
    print(f"\nBCR on the point mass (Robbins-Monro drift), {loop_runs} runs x {loop_steps} "
          "steps, gain error over the summary window:")
    for name, (gain, seconds) in loop.items():
        ratio = gain / loop["kalman"][0]
        print(f"  {name:<7} {gain:8.3f}   ({seconds:.0f} s)   / kalman {ratio:.2f}x")
    _print_targets(rows, loop, late_ms / floor["total"], direct_ms / direct_floor["total"])
    print(f"total {time.perf_counter() - start:.1f} s")


def _pf_late_and_floor(drift_data, runs: int, particles: int, rounds: int, late_from: int = 20):
    """The PF's late RM-drift updates (from ``late_from``, the adapted step) beside their floor
    (:func:`~bcr_torch.benchmarks.pf_floor.late_update_floor` at the resampling rate the run
    had), in interleaved rounds, the best of each kept; times scaled to RUNS runs.

    Returns ``(late ms, floor parts in ms, runs resampled per late update, (first, last))``.
    """
    from bcr_torch.benchmarks.pf_floor import late_update_floor

    model, prior_mean, prior_cov, (contexts, observations) = drift_data
    late_from = min(late_from, len(contexts) // 2)
    best_late, best_floor, resampled = math.inf, None, 0
    for _ in range(rounds):
        f = inf.make_filter("pf", model, prior_mean, prior_cov, drift=_robbins_monro(),
                            batch_shape=(runs,), num_particles=particles)
        elapsed, count, _, moved, _ = _time_late_updates(f, contexts, observations, runs,
                                                         late_from)
        resampled = round(moved / count)
        best_late = min(best_late, 1e3 * elapsed / count * RUNS / runs)
        d, k = prior_mean.shape[-1], observations[0].shape[-1]
        floor = late_update_floor(runs, particles, d, k, resampled, f.move.steps)
        floor = {part: ms * RUNS / runs for part, ms in floor.items()}
        if best_floor is None or floor["total"] < best_floor["total"]:
            best_floor = floor
    return best_late, best_floor, round(resampled * RUNS / runs), (late_from, len(contexts) - 1)


def _time_late_updates(f, contexts, observations, runs: int, late_from: int):
    """Replay the data through ``f`` (its first ``runs`` runs), timing the updates from
    ``late_from``: ``(seconds, updates, tempering stages (the slowest run's, each stage a pass
    over the whole batch), runs that resampled (once each per update), resampling events)``
    summed over those updates."""
    elapsed, count, stages, runs_moved, events = 0.0, 0, 0, 0, 0
    for t, (z, y) in enumerate(zip(contexts, observations, strict=True)):
        before = f.resample_count.clone()
        begin = time.perf_counter()
        f.update(y[:runs], z[:runs])
        if t >= late_from:
            elapsed += time.perf_counter() - begin
            count += 1
            stages += int(f.last_stages.max())
            runs_moved += int((f.resample_count > before).sum())
            events += int((f.resample_count - before).sum())
    return elapsed, count, stages, runs_moved, events


def _pf_direct_late_and_floor(direct_data, runs: int, particles: int, rounds: int):
    """The PF's late direct-problem updates (the second half; static, so tempered
    resample-move with the history move) beside their floor
    (:func:`~bcr_torch.benchmarks.pf_floor.direct_update_floor` at the stages and moves the run
    had), the best of ``rounds`` kept; times scaled to RUNS runs.

    Returns ``(late ms, floor parts in ms, cloud evaluations per update, (first, last))``.
    """
    from bcr_torch.benchmarks.pf_floor import direct_update_floor

    model, prior_mean, prior_cov, (contexts, observations) = direct_data
    late_from = len(contexts) // 2
    best_late, best_floor, evaluations = math.inf, None, 0.0
    for _ in range(rounds):
        f = inf.make_filter("pf", model, prior_mean, prior_cov, batch_shape=(runs,),
                            num_particles=particles)
        elapsed, count, stages, _, moved = _time_late_updates(f, contexts, observations, runs,
                                                              late_from)
        sweeps = f.move.steps
        evaluations = (stages + moved / runs * (1 + 2 * sweeps)) / count
        proposals = moved / runs * 2 * sweeps / count
        best_late = min(best_late, 1e3 * elapsed / count * RUNS / runs)
        floor = direct_update_floor(runs, particles, model.n, model.m, evaluations, proposals)
        floor = {part: ms * RUNS / runs for part, ms in floor.items()}
        if best_floor is None or floor["total"] < best_floor["total"]:
            best_floor = floor
    return best_late, best_floor, evaluations, (late_from, len(contexts) - 1)


def _kalman_backend() -> str:
    """Which step the float64 KroneckerObservation Kalman rows above ran."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the torch-path warning was printed at first use
        if _kalman_kernel.applies(None, torch.zeros(1, dtype=torch.float64)):
            return "compiled kernel (inference/csrc/kalman.cpp)"
    return "pure-torch step"


def _print_targets(rows, loop, pf_over_floor: float, direct_over_floor: float) -> None:
    """The issue's targets beside what this run measured."""
    got = {(problem, name): (ms, error, ratio) for problem, name, ms, _, error, ratio in rows}
    drift_pf = got["point mass, RM drift", "pf"]
    kalman, trusted = got["point mass (d=24)", "kalman"][0], got["point mass (d=24)", "kalman*"][0]
    targets = [
        ("Kalman update, 100 runs, d=24, ms (update / *)", f"{kalman:.2f} / {trusted:.2f}",
         "<= 0.3", kalman <= 0.3),
        ("PF, point mass, RM drift, ms per update", f"{drift_pf[0]:.0f}", "<= 100 (aim 50)",
         drift_pf[0] <= 100),
        ("PF late update over its floor, RM drift", f"{pf_over_floor:.2f}x", "<= 2x",
         pf_over_floor <= 2),
        ("PF error vs exact (sd) / sd ratio, RM drift", f"{drift_pf[1]:.3f} / {drift_pf[2]:.3f}",
         "<= 0.05 / 0.9-1.1", drift_pf[1] <= 0.05 and 0.9 <= drift_pf[2] <= 1.1),
        ("BCR gain error pf / kalman", f"{loop['pf'][0] / loop['kalman'][0]:.2f}x", "<= 1.2x",
         loop["pf"][0] <= 1.2 * loop["kalman"][0]),
        ("PF, direct, error vs IS (sd)", f"{got['direct (d=10)', 'pf'][1]:.2f}", "<= 0.5",
         got["direct (d=10)", "pf"][1] <= 0.5),
        ("PF late update over its floor, direct", f"{direct_over_floor:.2f}x", "<= 2x",
         direct_over_floor <= 2),
        ("ngvi, svi, direct, error (sd)", f"{got['direct (d=10)', 'ngvi'][1]:.2f}, "
         f"{got['direct (d=10)', 'svi'][1]:.2f}", "<= 0.25",
         max(got["direct (d=10)", "ngvi"][1], got["direct (d=10)", "svi"][1]) <= 0.25),
        ("SVI, point mass, error vs exact (sd), RM drift",
         f"{got['point mass, RM drift', 'svi'][1]:.3f}", "<= 0.1",
         got["point mass, RM drift", "svi"][1] <= 0.1),
        ("SVI, direct, error (sd)", f"{got['direct (d=10)', 'svi'][1]:.2f}", "<= 1.0",
         got["direct (d=10)", "svi"][1] <= 1.0),
        ("SVI ms per update (point mass)", f"{got['point mass (d=24)', 'svi'][0]:.1f}", "<= 30",
         got["point mass (d=24)", "svi"][0] <= 30),
        ("BCR gain error svi / kalman", f"{loop['svi'][0] / loop['kalman'][0]:.2f}x", "<= 1.2x",
         loop["svi"][0] <= 1.2 * loop["kalman"][0]),
    ]
    print("\ntargets:")
    print(f"  {'what':<48} {'measured':>17} {'target':>18}  met")
    for what, measured, target, met in targets:
        print(f"  {what:<48} {measured:>17} {target:>18}  {'yes' if met else 'NO'}")
