"""``bcr bench swingup-posterior``: the inference backends on swing-up data, against NUTS, and
the closed-loop swing-up each gives BCR.

Data: the oracle's first ``STEPS`` transitions (x_t, u_t -> x_{t+1}) of the first ``RUNS``
runs of ``pendulum-swingup``, where the pendulum leaves the bottom: the likelihood of
``phi = log(m, l, b)`` is a product of sines and parameters, and with a second of data the
posterior is far from Gaussian. Reference: Pyro's NUTS on the same prior and likelihood (two
chains started at the prior mean, a dense mass matrix for the correlated m and l, split
R-hat printed). Each backend (the experiment's
options per backend) filters the same transitions in order; printed per backend: the error of
its posterior mean in reference sd (mean over runs of the largest over the three
parameters), the mean |sd / reference sd - 1|, and milliseconds per update for the runs.

Closed loop: ``pendulum-swingup`` with ``controllers = ["bcr"]`` under each backend (same task,
same noise), success rate with its Wilson interval and the mean total cost with a 95%
bootstrap interval; the best backend by mean cost is named with the paired bootstrap interval
of its difference to each other backend (runs resampled together, 2000 resamples, seed 0).
One torch and one BLAS thread.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from bcr_torch.benchmarks.timing import pinned_threads
from bcr_torch.controllers.nonlinear import parameter_model
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import build_experiment
from bcr_torch.running.runtime import intra_op_threads
from bcr_torch.running.swingup import simulate_swingup

EXPERIMENT = "pendulum-swingup"
PF_TARGET = 0.1  # the issue's: the particle filter within 0.1 posterior sd of NUTS
BACKENDS = ("ukf", "pf", "svi", "ngvi")
RUNS, STEPS, CLOSED_LOOP_RUNS = 10, 20, 100
QUICK = {"runs": 3, "steps": 10, "closed_loop_runs": 8, "warmup": 150, "samples": 200}
FULL = {"runs": RUNS, "steps": STEPS, "closed_loop_runs": CLOSED_LOOP_RUNS, "warmup": 400,
        "samples": 800}


def swingup_data(runs: int, steps: int):
    """``(plant, contexts (steps, runs, n + m), observations (steps, runs, n))``: the oracle's
    first transitions on the experiment's task."""
    cfg = load_config(EXPERIMENT, [f"runs={runs}", 'controllers=["oracle"]'])
    built = build_experiment(cfg)
    result = simulate_swingup(built.task, built.controllers["oracle"], cfg.seed)
    x = torch.cat([built.task.start.expand(1, runs, -1), result.states])
    contexts = torch.cat([x[:steps], result.inputs[:steps]], dim=-1)
    return cfg, built.task.plant, contexts, x[1:steps + 1]


def nuts_reference(cfg, plant, contexts, observations, warmup: int, samples: int,
                   chains: int = 2):
    """NUTS draws of phi `(chains, samples, runs, p)` under the experiment's prior."""
    import pyro
    import pyro.distributions as dist
    from pyro.infer import MCMC, NUTS
    from pyro.infer.autoguide.initialization import init_to_value

    model = parameter_model(plant)
    p, runs = plant.param_dim, contexts.shape[1]
    mean = cfg.posterior.prior_mean_vector(p, torch.float64)
    std = cfg.posterior.prior_std_vector(p, torch.float64)
    steps = contexts.shape[0]

    def joint():
        with pyro.plate("runs", runs, dim=-1):
            phi = pyro.sample("phi", dist.Normal(mean, std).to_event(1))
        with pyro.plate("steps", steps, dim=-2), pyro.plate("runs_obs", runs, dim=-1):
            model.observe(phi.expand(steps, runs, p), contexts, observations)

    draws = []
    with _keep_rng():
        for chain in range(chains):
            pyro.set_rng_seed(chain + 1)
            kernel = NUTS(joint, max_tree_depth=8, full_mass=True, init_strategy=init_to_value(
                values={"phi": mean.expand(runs, p)}))
            mcmc = MCMC(kernel, num_samples=samples, warmup_steps=warmup, disable_progbar=True)
            mcmc.run()
            draws.append(mcmc.get_samples()["phi"])
    return torch.stack(draws)


class _keep_rng:
    """Pyro seeds torch's, numpy's and Python's global generators: put them back after."""

    def __enter__(self):
        import random

        # pyro.set_rng_seed seeds the legacy global numpy generator: that is the one to restore
        self.states = (torch.get_rng_state(), np.random.get_state(),  # noqa: NPY002
                       random.getstate())

    def __exit__(self, *exc):
        import random

        torch.set_rng_state(self.states[0])
        np.random.set_state(self.states[1])  # noqa: NPY002
        random.setstate(self.states[2])


def backend_accuracy(cfg, plant, contexts, observations, reference) -> dict[str, dict]:
    """Each backend's posterior after the data against the reference draws."""
    flat = reference.reshape(-1, *reference.shape[2:])  # (draws, runs, p)
    ref_mean, ref_sd = flat.mean(0), flat.std(0)
    model = parameter_model(plant)
    out = {}
    for name in BACKENDS:
        spec = dataclasses.replace(cfg.posterior, backend=name)
        f = spec.build(model, contexts.shape[1], torch.float64)
        start = time.perf_counter()
        for t in range(contexts.shape[0]):
            f.update(observations[t], contexts[t])
        ms = 1000 * (time.perf_counter() - start) / contexts.shape[0]
        sd = f.covariance.diagonal(dim1=-2, dim2=-1).clamp_min(0).sqrt()
        error = (f.mean - ref_mean).abs() / ref_sd  # (runs, p)
        out[name] = {"mean_error_sd": float(error.amax(-1).mean()),
                     "mean_error_sd_average": float(error.mean()),
                     "sd_ratio_error": float((sd / ref_sd - 1).abs().mean()),
                     "ms_per_update": ms, "ok": bool(f.ok.all())}
    return out


def closed_loop(runs: int, overrides: tuple[str, ...] = ()) -> dict:
    """BCR's swing-up episodes under each backend, on one task and noise (``overrides``:
    further ``KEY=VALUE`` settings, e.g. a shorter episode)."""
    out = {}
    for name in BACKENDS:
        cfg = load_config(EXPERIMENT, [f"runs={runs}", 'controllers=["bcr"]',
                                       f'posterior.backend="{name}"', *overrides])
        built = build_experiment(cfg)
        out[name] = simulate_swingup(built.task, built.controllers["bcr"], cfg.seed)
    return out


def _bootstrap(values: np.ndarray, resamples: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95% percentile interval of the mean of ``values`` `(runs,)` or of paired rows."""
    gen = np.random.default_rng(seed)
    picks = gen.integers(0, len(values), size=(resamples, len(values)))
    means = values[picks].mean(1)
    return float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))


def _print_closed_loop(runs: int) -> None:
    from bcr_torch.running.swingup import wilson_interval

    results = closed_loop(runs)
    costs = {name: r.cost.sum(0).numpy() for name, r in results.items()}
    print(f"\nBCR on {EXPERIMENT}, {runs} runs, per backend (same task and noise)")
    print(f"{'backend':<8} {'success':>8} {'95% CI':>15} {'cost mean':>10} {'95% CI':>19} "
          f"{'ms/step':>8}")
    for name, r in results.items():
        wins = int(r.success.sum())
        low, high = wilson_interval(wins, runs)
        c_low, c_high = _bootstrap(costs[name])
        print(f"{name:<8} {wins / runs:>8.2f} [{low:5.2f}, {high:5.2f}] "
              f"{costs[name].mean():>10.1f} [{c_low:8.1f}, {c_high:8.1f}] "
              f"{1000 * r.seconds_per_step:>8.1f}")
    best = min(costs, key=lambda name: costs[name].mean())
    print(f"best by mean cost: {best}; paired difference (other - {best}), 95% bootstrap CI:")
    for name in costs:
        if name != best:
            low, high = _bootstrap(costs[name] - costs[best])
            verdict = "better" if low > 0 else "not distinguishable"
            print(f"  {name:<8} {float((costs[name] - costs[best]).mean()):>8.1f} "
                  f"[{low:8.1f}, {high:8.1f}]  ({best} {verdict})")


def main(quick: bool = False) -> None:
    sizes = QUICK if quick else FULL
    with intra_op_threads(1), pinned_threads() as threads:  # one torch and BLAS thread
        print(f"{EXPERIMENT}: posteriors after the oracle's first {sizes['steps']} steps "
              f"of {sizes['runs']} runs; {threads}")
        cfg, plant, contexts, observations = swingup_data(sizes["runs"], sizes["steps"])
        start = time.perf_counter()
        reference = nuts_reference(cfg, plant, contexts, observations, sizes["warmup"],
                                   sizes["samples"])
        _print_reference(reference, time.perf_counter() - start)
        accuracy = backend_accuracy(cfg, plant, contexts, observations, reference)
        print("mean error: |posterior mean - NUTS mean| in NUTS sd, the largest of the "
              "three parameters (max) or their average (avg), averaged over the runs")
        print(f"{'backend':<8} {'mean err max':>13} {'mean err avg':>13} "
              f"{'|sd ratio - 1|':>15} {'ms/update':>10}")
        for name, a in accuracy.items():
            print(f"{name:<8} {a['mean_error_sd']:>13.3f} {a['mean_error_sd_average']:>13.3f} "
                  f"{a['sd_ratio_error']:>15.3f} {a['ms_per_update']:>10.2f}"
                  + ("" if a["ok"] else "  (rejected updates)"))
        print(f"  target: pf within {PF_TARGET} reference sd: "
              f"{'met' if accuracy['pf']['mean_error_sd'] <= PF_TARGET else 'NOT met'} "
              "(by the max over parameters)")
        _print_closed_loop(sizes["closed_loop_runs"])
    if quick:
        print("(--quick: small sizes, not the targets')")


def _print_reference(reference, seconds: float) -> None:
    from pyro.ops.stats import split_gelman_rubin

    rhat = float(split_gelman_rubin(reference.reshape(*reference.shape[:2], -1), 0, 1).max())
    print(f"NUTS: {reference.shape[0]} chains x {reference.shape[1]} draws, largest split "
          f"R-hat {rhat:.3f}, {seconds:.0f} s")
