"""``bcr suite``: the field's systems x regimes x controllers in one command, and a scoreboard.

Kept apart from ``bcr_torch.cli`` so the CLI only registers it; importing this module is cheap.
"""

from __future__ import annotations

import sys

__all__ = ["add_suite_parser", "main"]

HELP = ("run a benchmark suite (systems x regimes x controllers x seeds) on the sweep "
        "machinery and write scoreboard.csv, .md and .png; rerun the same command to resume")


def _names(text: str | None):
    return None if text is None else text.split(",")


def add_suite_parser(sub) -> None:
    """Register ``bcr suite`` on the CLI's subparsers."""
    p = sub.add_parser("suite", help=HELP, description=HELP)
    p.add_argument("suite", nargs="?", default="default",
                   help="a suite of experiments/suites/ (default: default) or a suite .toml")
    p.add_argument("--quick", action="store_true",
                   help="the suite's smoke size ([quick] in its file; minutes)")
    p.add_argument("--systems", help="comma-separated systems (see `bcr list`)")
    p.add_argument("--regimes", help="comma-separated regimes (see `bcr list`)")
    p.add_argument("--controllers", help="comma-separated controller keys")
    p.add_argument("--explore-levels", metavar="LEVELS",
                   help="sigma0 levels of ce-explore, in units of the process noise's scale "
                   "(default: the suite's explore_levels, else 0.1,0.3,1)")
    p.add_argument("--statistic", default="mean",
                   help="the ratio scoreboard.png draws: mean (default) or median")
    p.add_argument("--seeds", help="seeds, e.g. 0-4 or 0,3,7 (default: the suite's)")
    p.add_argument("--runs", type=int, help="runs per cell and seed (default: the suite's)")
    p.add_argument("--steps", type=int, help="steps per run (default: the suite's)")
    p.add_argument("--engine", default="local", help="local (default) or ray")
    p.add_argument("--workers", type=int, help="cells at once (default: the cores)")
    p.add_argument("--address", help="ray: 'auto' or HOST:PORT of a running cluster")
    p.add_argument("--retries", type=int, default=1,
                   help="extra attempts for a cell that fails (default 1)")
    p.add_argument("--out", required=True, help="suite folder: cells/, scoreboard.*")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args) -> int:
    """Run ``bcr suite``; 0 when every cell finished, 1 when some failed (listed; a rerun
    retries them). Bad input raises SweepError (exit 2)."""
    from pathlib import Path

    from bcr_torch.analysis.scoring import STATISTICS
    from bcr_torch.controllers.registry import REGIME_FREE, parse_controller_label
    from bcr_torch.suite.plan import load_suite, plan_suite
    from bcr_torch.suite.scoreboard import write_scoreboard
    from bcr_torch.suite.targets import check_targets, overall_text, targets_text
    from bcr_torch.sweep.driver import run_sweep
    from bcr_torch.sweep.engines import make_engine
    from bcr_torch.sweep.grid import SweepError
    from bcr_torch.sweep.spec import ENGINES, SweepSpec

    if args.engine not in ENGINES:
        raise SweepError(f"--engine must be one of {', '.join(ENGINES)}; got {args.engine!r}")
    if args.workers is not None and args.workers < 1:
        raise SweepError(f"--workers must be >= 1, got {args.workers}")
    if args.address and args.engine != "ray":
        raise SweepError("--address joins a Ray cluster; it needs --engine ray")
    if args.retries < 0:
        raise SweepError(f"--retries must be >= 0, got {args.retries}")
    if args.statistic not in STATISTICS:
        raise SweepError(f"--statistic must be one of {', '.join(STATISTICS)}; got "
                         f"{args.statistic!r}")
    spec = load_suite(args.suite, args.quick, _names(args.systems), _names(args.regimes),
                      _names(args.controllers), args.seeds, args.explore_levels, args.runs,
                      args.steps)
    plan, skipped = plan_suite(spec)
    if args.quick:
        print(f"bcr: --quick: a smoke size ({spec.runs} runs x {spec.steps} steps, seeds "
              f"{','.join(map(str, spec.seeds))}); its numbers do not say which controller "
              "wins", file=sys.stderr)
    for entry in skipped:
        print(f"bcr: {entry['system']} x {entry['regime']} left out: {entry['reason']}",
              file=sys.stderr)
    flags = SweepSpec(plan.experiment, [], args.out, engine=args.engine, workers=args.workers,
                      address=args.address)  # the sweep's checks of these flags
    engine = make_engine(flags.engine, flags.workers, flags.address)
    report = run_sweep(plan, args.out, engine, args.retries, quiet=args.quiet)
    rows = write_scoreboard(Path(args.out), plan.to_dict(), spec.description or spec.name,
                            skipped, spec.quick, args.statistic)
    print((Path(args.out) / "scoreboard.md").read_text())
    labels = plan.to_dict()["controllers"]
    for label in labels:  # the regime-free key and each of its labels
        if parse_controller_label(label)[0] == REGIME_FREE:
            print("\n".join(targets_text(check_targets(rows, label), label)))
    print("\n".join(overall_text(rows, [label for label in labels if label != "oracle"])))
    done = len(report.skipped) + len(report.ran)
    print(f"{done} of {len(plan.cells)} cells finished ({len(report.ran)} now, "
          f"{len(report.skipped)} before); {len(rows)} scoreboard rows in {args.out}/"
          "scoreboard.csv, .md, .png")
    for failure in report.failed:
        print(f"bcr: cell {failure['cell']} failed after {failure['attempts']} attempt(s): "
              f"{failure['error']}", file=sys.stderr)
    if report.failed:
        print(f"bcr: error: {len(report.failed)} of {len(plan.cells)} cells failed; run the "
              "same command again to retry them", file=sys.stderr)
        return 1
    return 0
