"""``bcr bench svi-steps``: what fewer (and wider) ELBO steps per update buy and cost in SVI.

The Pyro-SVI filter's time per update is mostly its ELBO steps (each a Pyro trace of model and
guide, a backward pass and an Adam step), so fewer steps with more vectorised draws each are
the obvious speed-up. This benchmark measures what that costs, on the three problems of
``bcr bench inference`` with their independent references (the exact posterior in closed form
for the point mass, without and with the Robbins-Monro drift; importance sampling for the
direct problem): ms per update for 100 runs (best of interleaved passes) and the error in
reference posterior sds, per setting, and on the direct problem the per-run paired difference
from the default setting with its standard error, for three filter seeds; then BCR's gain error
in closed loop on the point mass with each setting, beside the Kalman filter's (as in
``bcr bench inference``).
"""

from __future__ import annotations

import math

import torch

from bcr_torch.benchmarks import inference as problems
from bcr_torch.inference.options import DEFAULT_SEED
from bcr_torch.inference.svi import SVIOptions

DEFAULT = (SVIOptions.num_steps, SVIOptions.elbo_draws)
SETTINGS = [DEFAULT] + [s for s in [(3, 8), (2, 8), (2, 16), (1, 16)] if s != DEFAULT]
SEEDS = (0, 1, 2)
TARGET_MS = 30.0


def _error_per_run(f, reference) -> torch.Tensor:
    """`(runs,)` mean over coordinates of |mean - reference mean| / reference sd."""
    sd = reference.covariance.diagonal(dim1=-2, dim2=-1).sqrt()
    return ((f.mean - reference.mean).abs() / sd).mean(-1)


def measure(sizes: tuple[int, int, int], reference_draws: int, rounds: int,
            loop: tuple[int, int] | None = None) -> dict:
    """Per setting: ms per update and error on each problem, and the direct problem's
    per-run errors for each seed (the paired comparison). ``sizes``: the updates of the point
    mass, the RM-drift point mass and the direct problem; ``loop``: (runs, steps) of the
    closed-loop comparison, or None for none."""
    steps, drift_steps, direct_steps = sizes
    gen = torch.Generator().manual_seed(0)  # the data of bench inference, drawn as it does
    static = problems._point_mass_data(steps, gen)
    static_ref = problems._linear_reference(*static)
    drift = problems._point_mass_data(drift_steps, torch.Generator().manual_seed(1))
    drift_ref = problems._linear_reference(*drift, rm_alpha=problems.RM_ALPHA,
                                           drift_cov=problems.RM_OMEGA0)
    direct = problems._direct_data(direct_steps, gen)
    direct_ref, _ = problems._importance_reference(*direct, reference_draws)
    cases = {"point mass": (static, static_ref, None),
             "RM drift": (drift, drift_ref, problems._robbins_monro),
             "direct": (direct, direct_ref, None)}
    result = {s: {"ms": {}, "error": {}, "direct_runs": {}} for s in SETTINGS}
    for _ in range(rounds):  # interleaved over the settings: a load spike hits them alike
        for setting in SETTINGS:
            options = {"num_steps": setting[0], "elbo_draws": setting[1]}
            for case, (data, reference, make_drift) in cases.items():
                f, ms = problems._run("svi", *data, drift=make_drift() if make_drift else None,
                                      **options)
                best = result[setting]["ms"].get(case, math.inf)
                result[setting]["ms"][case] = min(best, ms)
                per_run = _error_per_run(f, reference)
                result[setting]["error"][case] = float(per_run.mean())
                if case == "direct":  # the filter's default seed: one of the paired seeds
                    result[setting]["direct_runs"][DEFAULT_SEED] = per_run
    for setting in SETTINGS:
        for seed in SEEDS:
            if seed in result[setting]["direct_runs"]:
                continue  # measured above, with the same seed and data
            f, _ = problems._run("svi", *direct, num_steps=setting[0], elbo_draws=setting[1],
                                 seed=seed)
            result[setting]["direct_runs"][seed] = _error_per_run(f, direct_ref)
    gain = {}
    if loop is not None:
        gain["kalman"] = problems._closed_loop_gain_error("kalman", *loop)[0]
        for setting in SETTINGS:
            gain[setting] = problems._closed_loop_gain_error(
                "svi", *loop, {"num_steps": setting[0], "elbo_draws": setting[1]})[0]
    return {"sizes": (steps, drift_steps, direct_steps), "rounds": rounds, "result": result,
            "loop": loop, "gain": gain}


def main(quick: bool = False) -> None:
    from bcr_torch.benchmarks.timing import pinned_threads
    from bcr_torch.running.runtime import flush_denormal

    with pinned_threads() as threads, flush_denormal():
        measured = measure((30, 30, 20) if quick else (60, 200, 40), 2000 if quick else 10000,
                           1 if quick else 2, (5, 200) if quick else (20, 1000))
    steps, drift_steps, direct_steps = measured["sizes"]
    result = measured["result"]
    print(f"Pyro SVI, {problems.RUNS} runs, float64, {threads}; updates: point mass {steps}, "
          f"RM drift {drift_steps}, direct {direct_steps}; ms/update: best of "
          f"{measured['rounds']} interleaved passes; error: reference posterior sds")
    print(f"{'num_steps':>9} {'elbo_draws':>10}  " + "  ".join(
        f"{case + ' ms':>14} {'error':>6}" for case in result[DEFAULT]["ms"]))
    for setting, row in result.items():
        mark = "  (default)" if setting == DEFAULT else ""
        print(f"{setting[0]:>9} {setting[1]:>10}  " + "  ".join(
            f"{row['ms'][case]:>14.1f} {row['error'][case]:>6.3f}" for case in row["ms"])
            + mark)
    print(f"direct problem, per-run paired error difference from the default (seeds "
          f"{', '.join(map(str, SEEDS))}), mean +- standard error:")
    for setting in SETTINGS[1:]:
        parts = []
        for seed in SEEDS:
            diff = result[setting]["direct_runs"][seed] - result[DEFAULT]["direct_runs"][seed]
            parts.append(f"{float(diff.mean()):+.3f} +- "
                         f"{float(diff.std() / math.sqrt(diff.numel())):.3f}")
        print(f"  {setting[0]} x {setting[1]}: " + ", ".join(parts))
    gain = measured["gain"]
    if gain:
        runs, steps = measured["loop"]
        print(f"BCR on the point mass (Robbins-Monro drift), {runs} runs x {steps} steps, gain "
              f"error: kalman {gain['kalman']:.3f}; svi " + ", ".join(
                  f"{s[0]} x {s[1]} {gain[s]:.3f} ({gain[s] / gain['kalman']:.2f}x)"
                  for s in SETTINGS))
    default_ms = result[DEFAULT]["ms"]["point mass"]
    print(f"target: <= {TARGET_MS:g} ms per point-mass update at the default's accuracy; the "
          f"default takes {default_ms:.1f} ms here "
          f"({'met' if default_ms <= TARGET_MS else 'NOT met'})")
