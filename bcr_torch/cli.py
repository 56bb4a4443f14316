"""The ``bcr`` command line.

    bcr list
    bcr run NAME|PATH.toml [--runs N] [--steps T] [--seed S] [--backend B]
            [--controllers ce,bcr] [--out DIR] [--set key=value ...] [--quiet]
    bcr reproduce [--quick] [--out DIR] [--jobs N] [--quiet]
    bcr plot DIR
    bcr sweep NAME|PATH.toml|SWEEP.toml [--grid KEY=V1,V2 ...] [--seeds 0-9] [--engine local|ray]
            [--workers N] [--address ADDR] [--retries K] --out DIR  (see docs/sweeps.md)
    bcr bench riccati|inference|svi-steps|loop|sweep|regimes|swingup|swingup-posterior|
              startup|command|peers|lqg|plan
        [--quick]

Every user error exits with code 2 and one line on stderr naming the problem, never a
traceback; Ctrl-C during a run saves a checkpoint and exits with code 130.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib
import json
import math
import os
import sys
import warnings
from pathlib import Path

BENCHMARKS = {
    "riccati": "bcr_torch.benchmarks.riccati",
    "inference": "bcr_torch.benchmarks.inference",
    "svi-steps": "bcr_torch.benchmarks.svi_steps",
    "loop": "bcr_torch.benchmarks.loop",
    "sweep": "bcr_torch.benchmarks.sweep",
    "regimes": "bcr_torch.benchmarks.regimes",
    "swingup": "bcr_torch.benchmarks.swingup",
    "swingup-posterior": "bcr_torch.benchmarks.swingup_posterior",
    "startup": "bcr_torch.benchmarks.startup",
    "command": "bcr_torch.benchmarks.command",
    "peers": "bcr_torch.benchmarks.peers",
    "lqg": "bcr_torch.benchmarks.lqg",
    "plan": "bcr_torch.benchmarks.plan",
}


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors as one line with exit code 2 (no usage dump)."""

    def error(self, message: str):
        self.exit(2, f"bcr: error: {message}\n")


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="bcr", description="Bayesian control rule for adaptive LQR.")
    threads_help = ("torch intra-op threads (default: $BCR_NUM_THREADS or 1; the batched "
                    "small-matrix work here gains nothing from more, and several threads "
                    "fighting for two cores are many times slower)")
    parser.add_argument("--threads", type=int, default=None, help=threads_help)
    # --threads is accepted after the subcommand too (SUPPRESS: absent there, the top-level
    # value stands).
    common = _Parser(add_help=False)
    common.add_argument("--threads", type=int, default=argparse.SUPPRESS, help=threads_help)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    sub.add_parser = functools.partial(sub.add_parser, parents=[common])

    sub.add_parser("list", help="the experiments, plant types and controllers, one line each")

    run = sub.add_parser("run", help="run one experiment")
    run.add_argument("experiment", help="experiment name (see `bcr list`) or a .toml path")
    run.add_argument("--runs", type=int)
    run.add_argument("--steps", type=int)
    run.add_argument("--seed", type=int)
    run.add_argument("--backend", help="inference backend: kalman, ukf, pf or svi")
    run.add_argument("--controllers", help="comma-separated controller keys, e.g. ce,bcr")
    run.add_argument("--out", help="output folder (checkpoints, results, figures); resumable")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a config field, e.g. --set posterior.alpha=0.1")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.add_argument("--figures", choices=("all", "summary", "none"), default="all",
                     help="with --out: every figure (default), the learning curves and "
                          "regret only, or none (draw them later with `bcr plot FOLDER`)")

    rep = sub.add_parser("reproduce", help="all paper experiments beside the paper's numbers")
    rep.add_argument("--quick", action="store_true", help="fewer runs and steps (minutes)")
    rep.add_argument("--out", default="results/reproduce", help="output folder")
    rep.add_argument("--jobs", type=int, default=1, metavar="N",
                     help="run the experiments in N worker processes (default 1: one after "
                          "another in this process); the same numbers either way")
    rep.add_argument("--quiet", action="store_true")

    from bcr_torch.sweep.command import add_sweep_parser

    add_sweep_parser(sub)

    from bcr_torch.suite.command import add_suite_parser

    add_suite_parser(sub)

    plot = sub.add_parser("plot", help="figures from a saved run or sweep folder")
    plot.add_argument("folder")

    bench = sub.add_parser("bench", help="speed benchmarks (print a table)")
    bench.add_argument("which", choices=sorted(BENCHMARKS), help="which benchmark")
    bench.add_argument("--quick", action="store_true", help="fewer sizes and repeats")
    return parser


def _overrides(args) -> list[str]:
    over = list(args.set)
    for name in ("runs", "steps", "seed"):
        value = getattr(args, name)
        if value is not None:
            if value < 1 and name != "seed":
                raise _UsageError(f"--{name} must be >= 1, got {value}")
            over.append(f"{name}={value}")
    if args.backend is not None:
        from bcr_torch.inference import BACKENDS
        from bcr_torch.support.registry import did_you_mean

        if args.backend not in BACKENDS:
            raise _UsageError(f"unknown backend {args.backend!r}"
                              f"{did_you_mean(args.backend, BACKENDS)}; valid: "
                              f"{', '.join(BACKENDS)}")
        over.append(f'posterior.backend="{args.backend}"')
    if args.controllers is not None:
        from bcr_torch.controllers.registry import split_controller_list

        keys = split_controller_list(args.controllers)  # labels may hold commas: KEY(a=1,b=2)
        if not keys:  # an empty list would mean every controller of the kind
            raise _UsageError(f"--controllers names no controller (got {args.controllers!r}); "
                              "give keys such as ce,bcr (bcr list shows them)")
        over.append("controllers=" + json.dumps(keys))
    return over


class _UsageError(Exception):
    pass


def _fmt(value, width: int = 0, spec: str = ".3f") -> str:
    """``value`` formatted by ``spec``, right-aligned in ``width`` (left-aligned if < 0)."""
    text = "nan" if value is None or value != value else format(value, spec)
    return f"{text:<{-width}}" if width < 0 else f"{text:>{width}}"


def _label_width(all_results: list[dict]) -> int:
    """The controller column's width: the longest label (``ce-explore(sigma0=0.3)``), at
    least 10."""
    return max([10, *(len(key) for res in all_results for key in res["controllers"])])


def _print_table(all_results: list[dict]) -> None:
    """Gain error (the paper's metric) per controller, then regret where the experiment has
    it. Means and s.e. are over the runs that did not diverge; "median all" counts a diverged
    run as infinitely bad."""
    w = _label_width(all_results)
    print("gain error |L - L*| over the summary window; mean +- s.e. and median [its 95% "
          "bootstrap CI] over the runs that did not diverge (diverged runs are left out); "
          "median all: over all runs, a diverged run counted as inf")
    print(f"{'experiment':<16} {'controller':<{w}} {'mean +- s.e.':>18} {'paper':>16} "
          f"{'median':>8} {'median 95% CI':>19} {'median all':>10} {'cost':>10} "
          f"{'cost/oracle':>11} {'failed':>7} {'diverged':>8}")
    for res in all_results:
        for key, r in res["controllers"].items():
            g = r["gain_error"]
            paper = res.get("paper", {}).get(key)
            ptxt = f"{paper[0]:.3f} +- {paper[1]:.3f}" if paper else "-"
            ci = f"[{_fmt(g['median_ci95'][0])}, {_fmt(g['median_ci95'][1])}]"
            print(f"{res['experiment']:<16} {key:<{w}} "
                  f"{_fmt(g['mean'], 9)} +- {_fmt(g['sem'], -6)} {ptxt:>16} "
                  f"{_fmt(g['median'], 8)} {ci:>19} {_fmt(g['median_all'], 10)} "
                  f"{_fmt(r['cost']['mean'], 10, '.4g')} "
                  f"{_fmt(r.get('cost_over_oracle'), 11, '.6g')} {r['failed_solves']:>7} "
                  f"{r['diverged_runs']:>8}")
        ratio = _ratio(res)
        if ratio:
            stats, paper = ratio
            texts, conclusive = [], []
            for name, (ours, low, high) in stats.items():
                texts.append(f"{name}s {ours:.2f}x [{low:.2f}, {high:.2f}]")
                conclusive.append(low > 1 or high < 1)
            note = "" if all(conclusive) else (
                "  <- not conclusive at this size: a paired 95% interval contains 1")
            print(f"{'':<16} {'ratio':<10} {stats and '; '.join(texts)} (paper {paper})"
                  f"{note}")
    if any("regret" in r or "regret_vs_oracle" in r
           for res in all_results for r in res["controllers"].values()):
        _print_regret_table(all_results)


def _print_regret_table(all_results: list[dict]) -> None:
    w = _label_width(all_results)
    print("\nregret after priming: sum_t (c_t - J*); vs oracle: sum_t (c_t - c_t of the oracle), "
          "same noise; expected: sum_t (J(L_t) - J*); slope: d log(mean regret) / d log t over "
          "the second half (sqrt(T) regret: 0.5)")
    print(f"{'experiment':<16} {'controller':<{w}} {'regret mean +- s.e.':>24} {'median':>10} "
          f"{'median all':>10} {'vs oracle mean +- s.e.':>24} {'expected':>10} {'slope':>6} "
          f"{'unstable':>8} {'models':>7}")
    for res in all_results:
        for key, r in res["controllers"].items():
            reg = r.get("regret")
            vs = r.get("regret_vs_oracle")
            regret = (f"{_fmt(reg['mean'], 11, '.4g')} +- {_fmt(reg['sem'], -9, '.3g')}"
                      if reg else "-")
            versus = (f"{_fmt(vs['mean'], 11, '.4g')} +- {_fmt(vs['sem'], -9, '.3g')}"
                      if vs else "-")
            median = _fmt(reg["median"], 10, ".4g") if reg else "-"
            median_all = _fmt(reg["median_all"], 10, ".4g") if reg else "-"
            expected = _fmt(r["expected_regret"]["mean"], 10, ".4g") \
                if "expected_regret" in r else "-"
            slope = _fmt(r["regret_slope"]["mean"], 6, ".2f") if "regret_slope" in r else "-"
            print(f"{res['experiment']:<16} {key:<{w}} {regret:>24} {median:>10} "
                  f"{median_all:>10} {versus:>24} {expected:>10} {slope:>6} "
                  f"{r.get('unstable_steps', '-'):>8} {r['new_models']:>7.0f}")
    for res in all_results:
        ref = res.get("reference")
        if ref is None:
            continue
        if isinstance(ref["J_star"], list):
            J = [v for v in ref["J_star"] if v is not None and math.isfinite(v)]
            rho = [v for v in ref["spectral_radius"] if v is not None and math.isfinite(v)]
            if J and rho:
                print(f"{res['experiment']}: J* per step {sum(J) / len(J):.4g} on average over "
                      f"the runs' plants ({min(J):.4g} to {max(J):.4g}); optimal closed loop "
                      f"spectral radius up to {max(rho):.3g}")
        else:
            steps = res["config"]["steps"]
            print(f"{res['experiment']}: J* per step {ref['J_star']:.4g}, so {steps} steps "
                  f"cost {ref['J_star'] * steps:.4g} at best; optimal closed loop spectral "
                  f"radius {ref['spectral_radius']:.3g} (K* in results.json)")


def _warn_undefined(res: dict) -> None:
    """One stderr line per controller whose numbers are undefined because every run
    diverged, so a table of nan is never the only sign."""
    runs = res["config"]["runs"]
    for key, r in res["controllers"].items():
        if r["diverged_runs"] == runs:
            print(f"bcr: warning: {res['experiment']}: {key} diverged in all {runs} runs; its "
                  "means are undefined (null in results.json)", file=sys.stderr)
        elif r["diverged_runs"] * 2 >= runs:
            print(f"bcr: warning: {res['experiment']}: {key} diverged in {r['diverged_runs']} "
                  f"of {runs} runs; its means cover the rest only", file=sys.stderr)
        if r.get("failed_solve_fraction", 0) > 0.5:
            print(f"bcr: warning: {res['experiment']}: {key} found no stabilizing gain in "
                  f"{100 * r['failed_solve_fraction']:.0f}% of its steps (failed_solve_fraction "
                  "in results.json)", file=sys.stderr)


def _ratio(res: dict):
    """``({"mean": (ratio, low, high), "median": ...}, paper's ratio text)``: the baseline's
    gain error over bcr's (results.json's ``comparisons``: the paired bootstrap ratio of means
    and of medians with their 95% intervals); None without one."""
    comparison = (res.get("comparisons") or {}).get("gain_error_ratio")
    if not comparison:
        return None
    stats = {}
    for name in ("mean", "median"):
        entry = comparison[name]
        values = [entry["ratio"], *entry["ci95"]]
        # null in results.json: inf (a lost run) where the interval has one, else undefined.
        stats[name] = tuple(math.inf if v is None and values[0] is not None else
                            math.nan if v is None else v for v in values)
    if all(v[0] != v[0] for v in stats.values()):
        return None
    base = comparison["baseline"]
    paper = res.get("paper", {})
    paper_ratio = paper[base][0] / paper["bcr"][0] if base in paper and "bcr" in paper \
        and paper["bcr"][0] else None
    return stats, f"{paper_ratio:.2f}x" if paper_ratio else "-"


QUICK_RUNS = 20
QUICK_STEPS = {"pointmass": 1500, "random-plants": 300, "direct-massless": 1500,
               "direct-random": 1500}
REPRODUCE = ["pointmass", "random-plants", "direct-massless", "direct-random"]


def _reproduce(args) -> int:
    from bcr_torch.running.config import load_config
    from bcr_torch.sweep.reproduce import run_experiments

    if args.jobs < 1:
        raise _UsageError(f"--jobs must be >= 1, got {args.jobs}")
    units = []
    for name in REPRODUCE:
        over = [f"runs={QUICK_RUNS}", f"steps={QUICK_STEPS[name]}"] if args.quick else []
        folder = Path(args.out) / ("quick" if args.quick else "full") / name
        units.append((load_config(name, over), folder))
    all_results = run_experiments(units, jobs=args.jobs, quiet=args.quiet)
    print()
    _print_table(all_results)
    for res in all_results:
        _warn_undefined(res)
    if args.quick:
        print(f"\nquick sizes ({QUICK_RUNS} runs, {min(QUICK_STEPS.values())}-"
              f"{max(QUICK_STEPS.values())} steps) are a smoke test of the pipeline, not the "
              "paper's sizes: a ratio can differ from the full run's (direct-massless above all: "
              "BCR's Q-function posterior needs the full run's steps); `bcr reproduce` runs the "
              "paper's sizes, whose numbers are in docs/reproduction.md")
    print(f"\nfigures and results.json in {Path(args.out) / ('quick' if args.quick else 'full')}")
    return 0


def _run(args) -> int:
    from bcr_torch.running.config import load_config
    from bcr_torch.running.experiment import run_experiment

    cfg = load_config(args.experiment, _overrides(args))
    res = run_experiment(cfg, args.out, quiet=args.quiet, threads=None)
    if args.out and args.figures != "none":
        from bcr_torch.running.plots import plot_folder

        plot_folder(args.out, args.figures)
    if res.get("kind") == "swingup":
        from bcr_torch.running.swingup import format_summary

        print("swing-up: success = upright by the time limit and held; 95% CI: Wilson; "
              "t_up: median time to success over the runs that succeeded; cost: total over "
              "the episode; /oracle: mean cost over the oracle's")
        print(format_summary(res["controllers"]))
        print(f"wall time {res['wall_seconds']:.1f} s" + (f"; results in {args.out}"
                                                          if args.out else ""))
        return 0
    _print_table([res])
    _warn_undefined(res)
    print(f"wall time {res['wall_seconds']:.1f} s" + (f"; results in {args.out}"
                                                      if args.out else ""))
    return 0


MAX_THREADS = 1024  # torch crashes far above any real core count


def main(argv: list[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    threads = args.threads
    if threads is None:
        try:
            threads = int(os.environ.get("BCR_NUM_THREADS", "1"))
        except ValueError:
            parser.error(f"BCR_NUM_THREADS must be an integer, got "
                         f"{os.environ['BCR_NUM_THREADS']!r}")
    if not 1 <= threads <= MAX_THREADS:
        parser.error(f"--threads / BCR_NUM_THREADS must be between 1 and {MAX_THREADS}, got "
                     f"{threads}")
    from bcr_torch.running.kernels import load_defaults
    from bcr_torch.running.runtime import intra_op_threads

    try:  # the kernels' process defaults, read once here rather than mid-run
        load_defaults()
    except ValueError as error:  # InputError, InferenceInputError
        parser.error(str(error))

    with warnings.catch_warnings(), _terminate_as_interrupt(), intra_op_threads(threads):
        warnings.simplefilter("always", UserWarning)
        warnings.showwarning = _one_line_warning  # restored when the block ends
        try:
            return _dispatch(args)
        except BrokenPipeError:  # `bcr list | head`: the reader left; not an error of ours
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 0


@contextlib.contextmanager
def _terminate_as_interrupt():
    """SIGTERM handled as Ctrl-C in every command (:class:`~bcr_torch.errors.Terminated`, a
    KeyboardInterrupt): the step loop checkpoints at the next step, a sweep's driver stops
    its workers the same way; the previous handler comes back afterwards."""
    import signal
    import threading

    from bcr_torch.errors import Terminated

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Terminated()

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Print a warning at once, one line, as every other message of the CLI."""
    print(f"bcr: warning: {message}", file=sys.stderr)


def _dispatch(args) -> int:

    from bcr_torch.errors import (
        ExperimentFailed,
        InputError,
        Interrupted,
        OutputError,
        Terminated,
        WorkerDied,
    )
    from bcr_torch.inference import InferenceInputError
    from bcr_torch.inference.errors import KernelUnavailable

    try:
        if args.command == "list":
            from bcr_torch.controllers import CONTROLLERS
            from bcr_torch.controllers.registry import RECOMMENDED, REGIME_FREE
            from bcr_torch.running.config import list_experiments, load_config
            from bcr_torch.systems.plant_types import PLANT_TYPES

            print("experiments (bcr run NAME):")
            for name in list_experiments():
                print(f"  {name:<16} {load_config(name).description}")
            print("\nplant types ([plant] type = ...):")
            for name, plant_type in PLANT_TYPES.items():
                print(f"  {name:<16} {plant_type.kind:<10} {plant_type.description}")
            from bcr_torch.suite.regimes import REGIMES
            from bcr_torch.systems.catalogue import SYSTEMS

            print("\nsystems (bcr suite --systems; the matrix ones are plant types too):")
            for name, system in SYSTEMS.items():
                print(f"  {name:<18} {system.description}\n  {'':<18} source: {system.source}")
            print("\nregimes (bcr suite --regimes):")
            for name, regime in REGIMES.items():
                print(f"  {name:<21} {regime.description}")
            print("\ncontrollers (--controllers, per experiment kind):")
            for kind, entries in CONTROLLERS.items():
                for key, entry in entries.items():
                    mark = ""
                    if kind == "indirect" and key == RECOMMENDED:
                        mark = "recommended: "
                    elif kind == "indirect" and key == REGIME_FREE:
                        mark = "built to need no knowledge of the regime (its targets: "\
                               "docs/regret.md): "
                    print(f"  {kind:<10} {key:<11} {mark}{entry.description}")
            return 0
        if args.command == "run":
            return _run(args)
        if args.command == "reproduce":
            return _reproduce(args)
        if args.command == "sweep":
            from bcr_torch.sweep.command import main as sweep_main

            return sweep_main(args)
        if args.command == "suite":
            from bcr_torch.suite.command import main as suite_main

            return suite_main(args)
        if args.command == "plot":
            from bcr_torch.running.plots import plot_folder
            from bcr_torch.sweep.plots import is_sweep_folder, plot_sweep

            plot = plot_sweep if is_sweep_folder(args.folder) else plot_folder
            for path in plot(args.folder):
                print(path)
            return 0
        module = importlib.import_module(BENCHMARKS[args.which])
        module.main(quick=args.quick)
        return 0
    except (InputError, InferenceInputError, _UsageError, FileNotFoundError,
            OutputError, KernelUnavailable) as error:
        print(f"bcr: error: {error}", file=sys.stderr)
        return 2
    except Interrupted as stop:
        print(f"bcr: {stop}; run the same command again to resume", file=sys.stderr)
        return 128 + stop.signum
    except (WorkerDied, ExperimentFailed) as error:
        print(f"bcr: error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as stop:  # Ctrl-C or SIGTERM outside the step loop
        what = "stopped by SIGTERM" if isinstance(stop, Terminated) else "interrupted"
        print(f"bcr: {what}; every file written is whole, run the same command again to "
              "resume", file=sys.stderr)
        return 143 if isinstance(stop, Terminated) else 130


if __name__ == "__main__":
    sys.exit(main())
