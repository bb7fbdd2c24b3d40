"""The ``usnav`` command: mounts every layer's subcommands and turns bad input into one line.

Each layer keeps its commands in ``<layer>/cli/`` and registers them in its
``<layer>/cli/__init__.py`` (``add_commands``, ``add_benchmarks``); this
module assembles them with planning's own (``plan``, ``demo``, ``bench
puncture``), so the import direction stays calib ← fusion ← planning.
"""

from __future__ import annotations

import argparse
import re
import sys
from importlib.metadata import PackageNotFoundError, version

from calib import cli as calib_cli
from fusion import cli as fusion_cli
from planning.bench import puncture as puncture_bench
from planning.cli import demo, plan


def _version() -> str:
    try:
        return version("usnav")
    except PackageNotFoundError:  # running from a source tree without install
        return "0+unknown"


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr and exit status 2.

    A value such as ``-120.5,60,-3`` (a point with a negative first coordinate)
    is taken as a value, not as an unknown option: argparse only recognises
    plain negative numbers, through its ``_negative_number_matcher``.
    """

    _NEGATIVE = re.compile(
        r"^-\d+$|^-\d*\.\d+$|^-[\d.]+([eE][+-]?\d+)?([,;]-?[\d.]+([eE][+-]?\d+)?){2}$")

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = self._NEGATIVE

    def error(self, message: str):  # noqa: D401 - argparse's hook
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="usnav",
        description="Ultrasound-guided robotic needle insertion: calibration, US/CT fusion, "
        "needle planning and femur reconstruction.",
    )
    parser.add_argument("--version", action="version", version=f"usnav {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    calib_cli.add_commands(sub)
    fusion_cli.add_commands(sub)
    _add_benchmarks(sub)
    demo.add_demo_command(sub)
    plan.add_plan_command(sub)
    return parser


def _add_benchmarks(sub: argparse._SubParsersAction) -> None:
    bench = sub.add_parser("bench", help="accuracy and speed benchmarks (table + JSON)",
                           description="Run a benchmark: it prints a markdown table with the "
                           "reference measured in the same run and writes JSON.")
    names = bench.add_subparsers(dest="bench", metavar="NAME")
    names.required = True
    calib_cli.add_benchmarks(names)
    fusion_cli.add_benchmarks(names)
    puncture_bench.add_benchmarks(names)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, OSError) as exc:
        # Bad input: one line naming the input and the problem, never a traceback.
        message = " ".join(str(exc).split()) or type(exc).__name__
        print(f"usnav {args.command}: error: {message}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"usnav {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
