"""The ``usnav`` command: mounts every layer's subcommands and turns bad input into one line.

Each layer keeps its commands in ``<layer>/cli/`` and registers them in its
``<layer>/cli/__init__.py`` (``add_commands``, ``add_benchmarks``); this
module assembles them with planning's own (``plan``, ``demo``, ``bench
puncture``, ``bench plan``), so the import direction stays calib ← fusion ← planning.
"""

from __future__ import annotations

import argparse
import re
import sys

# The layers' commands are imported in build_parser, so that ``usnav --version`` needs none of
# them; every command and benchmark module keeps its top level light (argparse, the standard
# library, calib.choices / fusion.choices) and imports numpy, torch, SimpleITK, OpenCV and the
# library when it runs: ``usnav --help`` starts in a few tenths of a second
# (tests/planning/cli/test_startup.py).


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version  # ~50 ms: only when asked

    try:
        return version("usnav")
    except PackageNotFoundError:  # running from a source tree without install
        return "0+unknown"


class _VersionAction(argparse.Action):
    """argparse's ``action="version"``, with the version looked up only when asked."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS,
                 help="show program's version number and exit"):
        super().__init__(option_strings, dest=dest, default=argparse.SUPPRESS, nargs=0,
                         help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"usnav {_version()}")
        parser.exit()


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
    from calib import cli as calib_cli
    from fusion import cli as fusion_cli
    from planning.cli import demo, plan

    parser = _Parser(
        prog="usnav",
        description="Ultrasound-guided robotic needle insertion: calibration, US/CT fusion, "
        "needle planning and femur reconstruction.",
    )
    parser.add_argument("--version", action=_VersionAction)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    calib_cli.add_commands(sub)
    fusion_cli.add_commands(sub)
    _add_benchmarks(sub)
    demo.add_demo_command(sub)
    plan.add_plan_command(sub)
    return parser


def _add_benchmarks(sub: argparse._SubParsersAction) -> None:
    from calib import cli as calib_cli
    from fusion import cli as fusion_cli
    from planning.bench import plan as plan_bench
    from planning.bench import puncture as puncture_bench

    bench = sub.add_parser("bench", help="accuracy and speed benchmarks (table + JSON)",
                           description="Run a benchmark: it prints a markdown table with the "
                           "reference measured in the same run and writes JSON.")
    names = bench.add_subparsers(dest="bench", metavar="NAME")
    names.required = True
    calib_cli.add_benchmarks(names)
    fusion_cli.add_benchmarks(names)
    puncture_bench.add_benchmarks(names)
    plan_bench.add_benchmarks(names)


def main(argv: list[str] | None = None) -> int:
    if (sys.argv[1:] if argv is None else list(argv)) == ["--version"]:
        print(f"usnav {_version()}")  # as the parser's --version, without building the parser
        sys.exit(0)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "bench":  # every benchmark's --out follows calib.bench.report's rule
            from calib.bench.report import check_report_out

            check_report_out(getattr(args, "out", None))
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
