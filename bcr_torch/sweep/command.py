"""``bcr sweep``: the subcommand's flags, its run and its printed table.

Kept apart from ``bcr_torch.cli`` so the CLI only registers it; importing this module is
cheap (torch loads when the sweep runs).
"""

from __future__ import annotations

import sys

__all__ = ["add_sweep_parser", "main"]

HELP = ("run an experiment over a grid of config values x seeds, on all cores (--engine local) "
        "or a Ray cluster (--engine ray); rerun the same command to resume")


def add_sweep_parser(sub) -> None:
    """Register ``bcr sweep`` on the CLI's subparsers."""
    p = sub.add_parser("sweep", help=HELP, description=HELP)
    p.add_argument("experiment", help="experiment name, experiment .toml, or a sweep .toml")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="a swept config key and its values (repeat for a product grid)")
    p.add_argument("--seeds", help="seeds, e.g. 0-9 or 0,3,7 (default: the experiment's)")
    p.add_argument("--controllers", help="comma-separated controller keys, e.g. bcr,ce-explore")
    p.add_argument("--runs", type=int, help="runs per cell")
    p.add_argument("--steps", type=int, help="steps per run")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a config override for every cell, as in bcr run")
    p.add_argument("--engine", help="local (default) or ray")
    p.add_argument("--workers", type=int,
                   help="cells at once (default: local: the cores; ray: the cluster's CPUs)")
    p.add_argument("--address", help="ray: 'auto' or HOST:PORT of a running cluster (default: "
                                     "start a local Ray instance)")
    p.add_argument("--retries", type=int,
                   help="extra attempts for a cell that fails or whose worker dies (default 1)")
    p.add_argument("--out", help="sweep folder: cells/, sweep.csv, summary.json, figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args) -> int:
    """Run ``bcr sweep``; 0 when every cell finished, 1 when some failed (they are listed in
    summary.json and a rerun retries them). Bad input raises SweepError (exit 2)."""
    from bcr_torch.sweep.driver import run_sweep
    from bcr_torch.sweep.grid import plan_sweep
    from bcr_torch.sweep.spec import spec_from_args

    spec = spec_from_args(args)
    from bcr_torch.sweep.engines import make_engine

    engine = make_engine(spec.engine, spec.workers, spec.address)
    plan = plan_sweep(spec.experiment, spec.axes, spec.seeds, spec.fixed)
    report = run_sweep(plan, spec.out, engine, spec.retries, quiet=args.quiet)
    from bcr_torch.sweep.plots import plot_sweep

    figures = plot_sweep(spec.out)
    print_summary(report.summary)
    done = len(report.skipped) + len(report.ran)
    print(f"\n{done} of {len(plan.cells)} cells finished ({len(report.ran)} now, "
          f"{len(report.skipped)} before); sweep.csv, summary.json and {len(figures)} "
          f"figure(s) in {spec.out}")
    for failure in report.failed:
        print(f"bcr: cell {failure['cell']} failed after {failure['attempts']} attempt(s): "
              f"{failure['error']}", file=sys.stderr)
    if report.failed:
        print(f"bcr: error: {len(report.failed)} of {len(plan.cells)} cells failed (errors in "
              f"{spec.out}/summary.json); run the same command again to retry them",
              file=sys.stderr)
        return 1
    return 0


def _fmt(value, spec: str = ".4g") -> str:
    return "-" if value is None else format(value, spec)


def print_summary(summary: dict) -> None:
    """Per grid setting and controller: mean [95% CI] over seeds of the gain error (and
    regret; a swing-up's success rate and episode cost), then per pair of controllers the
    paired bootstrap ratio over every (seed, run) (a swing-up, which has no runs.csv: the
    per-seed paired differences of the episode cost)."""
    metrics = [m for m in ("gain_error_mean", "regret_mean", "regret_vs_oracle_mean",
                           "cost_mean", "success_rate", "episode_cost_mean")
               if m in summary["metrics"]]
    paired = "gain_error_mean" if "gain_error_mean" in metrics else "episode_cost_mean"
    print("mean [95% CI] over seeds of each cell's mean over runs (the between-seed spread); "
          "ratio 'a / b': the paired bootstrap over every (seed, run), same plants and noise")
    header = f"{'setting':<34} {'controller':<11} {'seeds':>5}" + "".join(
        f" {m:>31}" for m in metrics) + f" {'diverged':>8}"
    print(header)
    for group in summary["groups"]:
        setting = ", ".join(f"{k.split('.')[-1]}={v}" for k, v in group["settings"].items()) \
            or "-"
        for key, entry in group["controllers"].items():
            cells = ""
            for m in metrics:
                s = entry[m]
                ci = s["ci95"]
                text = _fmt(s["mean"]) + (f" [{_fmt(ci[0])}, {_fmt(ci[1])}]" if ci else "")
                cells += f" {text:>31}"
            diverged = entry["diverged_runs"]["mean"]
            print(f"{setting:<34} {key:<11} {entry[metrics[0]]['n']:>5}{cells} "
                  f"{_fmt(diverged, '.1f'):>8}")
        ratios = group.get("ratios")
        if ratios:
            for pair, entry in ratios["pairs"].items():
                texts = []
                for name in ("mean", "median"):
                    r = entry[name]
                    low, high = r["ci95"]
                    texts.append(f"{name}s {_fmt(r['ratio'], '.3g')} [{_fmt(low, '.3g')}, "
                                 f"{_fmt(high, '.3g')}]")
                excluded = entry["mean"]["excluded_runs"]
                note = f", {excluded} runs excluded" if excluded else ""
                print(f"{setting:<34} {pair:<23} {ratios['metric']} ratio of "
                      f"{'; of '.join(texts)} ({entry['mean']['runs']} paired runs{note})")
            continue
        for pair, entry in group["paired"].items():
            if paired == "gain_error_mean" and "oracle" in pair.split(" - "):
                continue  # the oracle's gain error is 0: the difference says nothing
            s = entry[paired]
            ci = s["ci95"]
            share = s["share_first_lower"]
            text = _fmt(s["mean"]) + (f" [{_fmt(ci[0])}, {_fmt(ci[1])}]" if ci else "")
            lower = "-" if share is None else f"{share:.0%} lower"
            what = "gain error" if paired == "gain_error_mean" else "episode cost"
            print(f"{setting:<34} {pair:<23} {what} diff {text}, {lower}")
