"""``bcr bench regimes``: regret of every indirect controller in the five regimes, against the
strongest certainty-equivalence baseline chosen in hindsight.

Regimes (``experiments/``): the Laplacian at Q = 1e-3 I and 10 I under Dean et al.'s priming
(``laplacian``, ``laplacian-q10``), and three where identification limits, all unprimed:
``laplacian-unprimed``, ``laplacian-one-noise`` (noise on the first state only) and
``stable-unprimed`` (a stable plant, G unknown). Each regime runs its experiment's controllers
plus ``ce-explore`` at sigma0 = 0.3 and 1 (besides its default 0.1) on the same task and
noise (common random numbers), with one torch and one BLAS thread. The measure is the paired
``regret_vs_oracle`` per run; the best CE baseline is the one among ``ce`` and the three
``ce-explore`` levels with the lowest mean in that regime, and every controller's ratio to it
carries a paired bootstrap 95% interval (runs resampled together, 2000 resamples, seed 0).
A run that diverged counts as infinitely bad in the ratio (and in the choice of the best
baseline); the mean +- s.e. and median columns are over the runs that did not diverge.
"""

from __future__ import annotations

import copy
import time

import numpy as np
import torch
from threadpoolctl import threadpool_info, threadpool_limits

from bcr_torch.analysis.scoring import as_scores, best_baseline, paired_ratio
from bcr_torch.controllers import build_controller
from bcr_torch.controllers.indirect import ExploringCertaintyEquivalent
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import build_task
from bcr_torch.running.simulate import simulate

PRIMED = ("laplacian", "laplacian-q10")
UNPRIMED = ("laplacian-unprimed", "laplacian-one-noise", "stable-unprimed")
EXPLORE_LEVELS = (0.1, 0.3, 1.0)
RECOMMENDED = "ofu-anneal"
BAYESIAN = ("ts", "bcr", "ofu", "ofu-anneal", "bayes-lqr")
# Dean et al. 2018, CE with exploration, regret over 1000 steps (their Figure/Table): the
# issue's cited numbers for the two primed Laplacian experiments.
PUBLISHED_CE_EXPLORE = {"laplacian": 29.9, "laplacian-q10": 181.0}


def _controllers(cfg):
    """``(label, controller)`` for the regime's controllers and the extra exploration levels."""
    out = []
    for key in cfg.controllers:
        if key == "ce-explore":
            for sigma0 in EXPLORE_LEVELS:
                out.append((f"ce-explore {sigma0:g}", ExploringCertaintyEquivalent(
                    cfg.posterior, sigma0, cfg.explore.tau, cfg.bcr.noise_floor)))
        elif key != "oracle":
            out.append((key, build_controller(key, copy.deepcopy(cfg))))
    return out


def run_regime(name: str, quick: bool) -> dict:
    """Per-run regret vs the oracle `(B,)` (NaN where diverged) per controller label."""
    overrides = ["runs=10", "steps=200"] if quick else []
    cfg = load_config(name, overrides)
    task = build_task(cfg)
    oracle = simulate(task, build_controller("oracle", cfg), cfg.steps, cfg.seed,
                      progress=False, expected_cost=False)
    regrets, seconds = {}, {}
    for label, controller in _controllers(cfg):
        start = time.perf_counter()
        trace = simulate(task, controller, cfg.steps, cfg.seed, progress=False,
                         expected_cost=False)
        seconds[label] = time.perf_counter() - start
        regret = (trace.cost - oracle.cost).sum(0)
        lost = trace.diverged | oracle.diverged
        regrets[label] = torch.where(lost, torch.nan, regret).numpy()
    return {"config": cfg, "regrets": regrets, "seconds": seconds}


def _print_regime(name: str, result: dict) -> dict:
    regrets = result["regrets"]
    # A diverged run is infinitely bad: a baseline that lost any run cannot be the best.
    scored = {k: as_scores(v) for k, v in regrets.items()}
    best = best_baseline(scored)
    cfg = result["config"]
    print(f"\n{name}: {cfg.description} ({cfg.runs} runs x {cfg.steps} steps, seed {cfg.seed}); "
          f"best CE baseline: {best}")
    print(f"{'controller':<16}{'mean +- s.e.':>24}{'median':>11}{'diverged':>9}"
          f"{'ratio to best [95% CI]':>28}{'seconds':>9}")
    ratios = {}
    for label, values in regrets.items():
        v = values[np.isfinite(values)]  # the runs that did not diverge
        mean = v.mean() if len(v) else np.nan
        sem = v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else np.nan
        median = np.median(v) if len(v) else np.nan
        ratio, low, high = paired_ratio(scored[label], scored[best])
        ratios[label] = (ratio, low, high)
        mark = "  <- recommended" if label == RECOMMENDED else (
            "  <- best CE baseline" if label == best else "")
        print(f"{label:<16}{mean:>13.4g} +- {sem:<8.3g}{median:>11.4g}"
              f"{int((~np.isfinite(values)).sum()):>9}"
              f"{ratio:>12.3f} [{low:.3f}, {high:.3f}]{result['seconds'][label]:>9.1f}{mark}")
    return {"best": best, "ratios": ratios,
            "means": {k: float(v.mean()) for k, v in scored.items()}}


def main(quick: bool = False) -> None:
    torch.set_num_threads(1)
    with threadpool_limits(limits=1):
        blas = sorted({(i["internal_api"], i["num_threads"]) for i in threadpool_info()})
        print(f"threads: torch {torch.get_num_threads()}, BLAS {blas}")
        summary = {}
        for name in PRIMED + UNPRIMED:
            summary[name] = _print_regime(name, run_regime(name, quick))
    print("\ntargets (recommended controller: " + RECOMMENDED + ")")
    for name in PRIMED + UNPRIMED:
        ratio, low, high = summary[name]["ratios"][RECOMMENDED]
        limit = 1.1 if name in PRIMED else 0.5
        verdict = "met" if ratio <= limit else "NOT met"
        print(f"  {name:<22} {RECOMMENDED} / best CE baseline = {ratio:.3f} [{low:.3f}, "
              f"{high:.3f}]  (target <= {limit}: {verdict})")
    for name, published in PUBLISHED_CE_EXPLORE.items():
        means = summary[name]["means"]
        best = min(BAYESIAN, key=lambda k: means.get(k, np.inf))
        verdict = "met" if means[best] <= published else "NOT met"
        print(f"  {name:<22} best Bayesian ({best}) {means[best]:.4g} vs published "
              f"CE-with-exploration {published:g} (target <=: {verdict})")
    if quick:
        print("(--quick: 10 runs x 200 steps, not the targets' sizes)")
