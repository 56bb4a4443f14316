"""The ``bcr`` command line: benchmarks now; experiments and plots as they land.

Every user error exits with code 2 and one line on stderr naming the problem.
"""

from __future__ import annotations

import argparse
import sys

BENCHMARKS = {
    "riccati": "bcr_torch.benchmarks.riccati",
    "inference": "bcr_torch.benchmarks.inference",
    "loop": "bcr_torch.benchmarks.loop",
}


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors as one line with exit code 2 (no usage dump)."""

    def error(self, message: str):  # noqa: D401 - argparse hook
        self.exit(2, f"bcr: error: {message}\n")


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="bcr", description="Bayesian control rule for adaptive LQR.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    bench = sub.add_parser("bench", help="speed benchmarks (print a table)")
    bench.add_argument("which", choices=sorted(BENCHMARKS), help="which benchmark")
    bench.add_argument("--quick", action="store_true", help="fewer sizes and repeats")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    if args.command == "bench":
        import importlib

        module = importlib.import_module(BENCHMARKS[args.which])
        module.main(quick=args.quick)
        return 0
    parser.error(f"unknown command {args.command!r}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
