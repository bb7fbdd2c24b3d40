"""Commands of the calib layer, mounted by ``usnav`` (:mod:`planning.cli`).

``usnav info``, the ``usnav calibrate WHAT`` group and the calib
benchmarks. A command module here provides ``add_calibrate_commands(what)``;
a benchmark in :mod:`calib.bench` provides ``add_benchmarks(bench)``; both
are imported below and registered in :func:`add_commands` /
:func:`add_benchmarks`, nowhere else.
"""

from __future__ import annotations

import argparse

from calib.bench import archive as archive_bench
from calib.bench import calibration as calibration_bench
from calib.bench import probe as probe_bench
from calib.cli import archive, probe, tools

COMMANDS = (archive,)
CALIBRATE_COMMANDS = (tools, probe)
BENCHMARKS = (calibration_bench, probe_bench, archive_bench)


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

    calibrate = sub.add_parser("calibrate", help="probe, needle, TCP, dual-arm and hand-eye "
                               "calibration")
    what = calibrate.add_subparsers(dest="what", metavar="WHAT")
    what.required = True
    for module in CALIBRATE_COMMANDS:
        module.add_calibrate_commands(what)
    for module in COMMANDS:
        module.add_commands(sub)


def add_benchmarks(bench: argparse._SubParsersAction) -> None:
    """Register this layer's ``usnav bench NAME`` entries."""
    for module in BENCHMARKS:
        module.add_benchmarks(bench)


def _info(args: argparse.Namespace) -> int:
    from calib.io.describe import describe_file

    texts = [describe_file(path) for path in args.files]
    print("\n\n".join(texts))
    return 0
