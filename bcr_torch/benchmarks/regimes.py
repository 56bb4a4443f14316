"""``bcr bench regimes``: regret of every indirect controller in the five regimes, against the
strongest certainty-equivalence baseline chosen in hindsight.

Regimes (``experiments/``): the Laplacian at Q = 1e-3 I and 10 I under Dean et al.'s priming
(``laplacian``, ``laplacian-q10``), and three where identification limits, all unprimed:
``laplacian-unprimed``, ``laplacian-one-noise`` (noise on the first state only) and
``stable-unprimed`` (a stable plant, G unknown). Each regime runs its experiment's controllers
with ``ce-explore`` at each sigma0 of the suite's grid (0.1, 0.3, 1, in units of the process
noise's scale, ``explore.scale = "noise"``), each an ordinary controller with its own label
and random stream, on the same task and noise (common random numbers), with one torch and
one BLAS thread. The measure is the paired ``regret_vs_oracle`` per run; per statistic (mean,
median) the best CE baseline is the one among ``ce`` and the ``ce-explore`` levels with the
lowest value in that regime, and every controller's ratio to it carries a paired bootstrap
95% interval (:func:`~bcr_torch.analysis.scoring.paired_ratio`: runs resampled together,
2000 resamples, seed 0). A run that diverged counts as infinitely bad (in the ratio and in the
choice of the best baseline); a run the oracle lost is excluded from every pairing and
counted; the mean +- s.e. and median columns are over the runs that did not diverge.
"""

from __future__ import annotations

import copy
import time

import numpy as np
import torch

from bcr_torch.analysis.scoring import STATISTICS, as_scores, best_baseline, paired_ratio
from bcr_torch.controllers import build_controller
from bcr_torch.controllers.registry import REGIME_FREE
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import build_task
from bcr_torch.running.runtime import intra_op_threads, thread_counts
from bcr_torch.running.simulate import simulate
from bcr_torch.suite.plan import EXPLORE_LEVELS, expand_controllers

PRIMED = ("laplacian", "laplacian-q10")
UNPRIMED = ("laplacian-unprimed", "laplacian-one-noise", "stable-unprimed")
BAYESIAN = ("ts", "bcr", "ofu", "ofu-anneal", "ofu-auto", "bayes-lqr")
# Dean et al. 2018, CE with exploration, regret over 1000 steps (their Figure/Table): the
# issue's cited numbers for the two primed Laplacian experiments.
PUBLISHED_CE_EXPLORE = {"laplacian": 29.9, "laplacian-q10": 181.0}


def regime_labels(cfg) -> list[str]:
    """The regime's controllers but the oracle, ``ce-explore`` expanded into its levels."""
    return [label for label in expand_controllers(list(cfg.controllers), EXPLORE_LEVELS)
            if label != "oracle"]


def run_regime(name: str, quick: bool) -> dict:
    """Per-run regret vs the oracle `(B,)` per controller label (NaN where it diverged) and
    the runs the oracle lost, `(B,)` bool."""
    overrides = ["runs=10", "steps=200"] if quick else []
    cfg = load_config(name, overrides)
    task = build_task(cfg)
    oracle = simulate(task, build_controller("oracle", cfg), cfg.steps, cfg.seed,
                      progress=False, expected_cost=False, stream="oracle")
    regrets, seconds = {}, {}
    for label in regime_labels(cfg):
        controller = build_controller(label, copy.deepcopy(cfg))
        start = time.perf_counter()
        trace = simulate(task, controller, cfg.steps, cfg.seed, progress=False,
                         expected_cost=False, stream=label)
        seconds[label] = time.perf_counter() - start
        regret = (trace.cost - oracle.cost).sum(0)
        regrets[label] = torch.where(trace.diverged, torch.nan, regret).numpy()
    return {"config": cfg, "regrets": regrets, "seconds": seconds,
            "excluded": oracle.diverged.numpy()}


def _print_regime(name: str, result: dict) -> dict:
    regrets = result["regrets"]
    scored = {k: as_scores(v, excluded=result["excluded"]) for k, v in regrets.items()}
    best = {stat: best_baseline(scored, statistic=stat) for stat in STATISTICS}
    cfg = result["config"]
    excluded = int(result["excluded"].sum())
    print(f"\n{name}: {cfg.description} ({cfg.runs} runs x {cfg.steps} steps, seed {cfg.seed}"
          f", {excluded} excluded); best CE baseline: {best['mean']} by mean, "
          f"{best['median']} by median")
    print(f"{'controller':<24}{'mean +- s.e.':>22}{'median':>10}{'div.':>5}"
          f"{'mean ratio [95% CI]':>26}{'median ratio [95% CI]':>26}{'s':>7}")
    ratios = {}
    for label, values in regrets.items():
        v = values[np.isfinite(values) & ~result["excluded"]]  # the runs that did not diverge
        mean = v.mean() if len(v) else np.nan
        sem = v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else np.nan
        median = np.median(v) if len(v) else np.nan
        ratios[label] = {stat: paired_ratio(scored[label], scored[best[stat]], stat)
                         for stat in STATISTICS}
        texts = [f"{r.ratio:>10.3f} [{r.low:.3f}, {r.high:.3f}]" for r in ratios[label].values()]
        mark = "  <- regime-free" if label == REGIME_FREE else (
            "  <- best CE baseline" if label in best.values() else "")
        print(f"{label:<24}{mean:>11.4g} +- {sem:<7.3g}{median:>10.4g}"
              f"{int(np.isinf(scored[label]).sum()):>5}{texts[0]:>26}{texts[1]:>26}"
              f"{result['seconds'][label]:>7.1f}{mark}")
    return {"best": best, "ratios": ratios, "seconds": result["seconds"],
            "means": {k: float(np.nanmean(v)) for k, v in scored.items()}}


def main(quick: bool = False) -> None:
    with intra_op_threads(1, blas=True):  # restored afterwards: no global setting kept
        print(f"threads: {thread_counts()}")
        summary = {}
        for name in PRIMED + UNPRIMED:
            summary[name] = _print_regime(name, run_regime(name, quick))
    print("\ntargets (the controller built to need no knowledge of the regime: "
          + REGIME_FREE + ")")
    for name in PRIMED + UNPRIMED:
        limit = 1.1 if name in PRIMED else 0.5
        for stat, (ratio, low, high) in summary[name]["ratios"][REGIME_FREE].items():
            verdict = "met" if ratio <= limit else "NOT met"
            print(f"  {name:<22} {REGIME_FREE} / best CE baseline, ratio of {stat}s = "
                  f"{ratio:.3f} [{low:.3f}, {high:.3f}]  (target <= {limit}: {verdict})")
    for name in PRIMED + UNPRIMED:
        seconds = summary[name]["seconds"]
        ratio = seconds[REGIME_FREE] / seconds["ce"]
        print(f"  {name:<22} {REGIME_FREE} simulation time {seconds[REGIME_FREE]:.2f} s, ce's "
              f"{seconds['ce']:.2f} s: {ratio:.2f}x (target <= 2: "
              f"{'met' if ratio <= 2 else 'NOT met'})")
    for name, published in PUBLISHED_CE_EXPLORE.items():
        means = summary[name]["means"]
        best = min(BAYESIAN, key=lambda k: means.get(k, np.inf))
        verdict = "met" if means[best] <= published else "NOT met"
        print(f"  {name:<22} best Bayesian ({best}) {means[best]:.4g} vs published "
              f"CE-with-exploration {published:g} (target <=: {verdict})")
    if quick:
        print("(--quick: 10 runs x 200 steps, not the targets' sizes)")
