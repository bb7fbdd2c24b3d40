"""Commands of the calib layer, mounted by ``usnav`` (planning.cli).

``usnav info``, the ``usnav calibrate WHAT`` group and the calib
benchmarks. Modules that add a calibration register it in
:data:`CALIBRATE_MODULES` (each has ``add_calibrate_commands(subparsers)``)
and a benchmark in :data:`BENCHMARK_MODULES` (``add_benchmarks(subparsers)``).
"""

from __future__ import annotations

import argparse
import importlib

# module paths, imported only when the parser is built
CALIBRATE_MODULES: list[str] = ["calib.tool_commands", "calib.probe_commands"]
BENCHMARK_MODULES: list[str] = ["calib.calibration_bench", "calib.probe_commands"]


def parse_numbers(text: str, flag: str) -> tuple[float, ...]:
    """Comma-separated numbers of an option (``"0,0.5,1"``); empty items are skipped."""
    try:
        return tuple(float(v) for v in str(text).split(",") if v.strip())
    except ValueError:
        raise ValueError(f"{flag}: expected comma-separated numbers, got {text!r}") from None


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register this layer's subcommands on the ``usnav`` parser."""
    info = sub.add_parser(
        "info",
        help="summarise a sequence, volume, transform or phantom file",
        description="Summarise a PLUS sequence (.igs.mha, .seq.nrrd), a volume (NIfTI, NRRD, "
        "MHA, DICOM folder), a transform (.tfm, .h5, .txt, .json), a PLUS configuration "
        "(.xml) or a phantom definition (.json, .yaml).",
    )
    info.add_argument("files", nargs="+", metavar="FILE")
    info.set_defaults(func=_info)

    if CALIBRATE_MODULES:
        calibrate = sub.add_parser("calibrate", help="probe, needle, TCP, dual-arm and hand-eye "
                                   "calibration")
        what = calibrate.add_subparsers(dest="what", metavar="WHAT")
        what.required = True
        for name in CALIBRATE_MODULES:
            importlib.import_module(name).add_calibrate_commands(what)


def add_benchmarks(bench: argparse._SubParsersAction) -> None:
    """Register this layer's ``usnav bench NAME`` entries."""
    for name in BENCHMARK_MODULES:
        importlib.import_module(name).add_benchmarks(bench)


def _info(args: argparse.Namespace) -> int:
    from calib.io.describe import describe_file

    texts = [describe_file(path) for path in args.files]
    print("\n\n".join(texts))
    return 0
