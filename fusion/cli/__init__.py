"""Commands of the fusion layer, mounted by ``usnav`` (:mod:`planning.cli`).

Groups ``usnav phantom KIND``, ``usnav register WHAT``, ``usnav reconstruct
WHAT``, ``usnav session WHAT``, the ``usnav serve`` command and the fusion
benchmarks (:mod:`fusion.bench`). Every command module is imported below and
registered here, nowhere else; heavy imports (torch, SimpleITK) wait until a
command runs.
"""

from __future__ import annotations

import argparse

from fusion.bench import cpd as cpd_bench
from fusion.bench import prepare as prepare_bench
from fusion.bench import reconstruction as reconstruction_bench
from fusion.bench import segmentation as segmentation_bench
from fusion.bench import service as service_bench
from fusion.bench import slices as slice_bench
from fusion.cli import phantoms, reconstruct, segment, service, slices, vessels

BENCHMARKS = (service_bench, reconstruction_bench, cpd_bench, slice_bench, prepare_bench,
              segmentation_bench)


def _group(sub, name: str, help_text: str, adders) -> None:
    parser = sub.add_parser(name, help=help_text)
    what = parser.add_subparsers(dest=name + "_what", metavar="WHAT")
    what.required = True
    for add in adders:
        add(what)


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register this layer's subcommands on the ``usnav`` parser."""
    _group(sub, "phantom", "make a digital phantom case with its ground truth",
           [phantoms.add_phantom_commands])
    _group(sub, "register", "register point sets, volumes and slices",
           [vessels.add_register_commands, slices.add_register_commands])
    _group(sub, "reconstruct", "rebuild bone surfaces and volumes from tracked slices",
           [reconstruct.add_reconstruct_commands])
    _group(sub, "session", "assemble and check registration-service sessions",
           [service.add_session_commands])
    _group(sub, "segment", "segment volumes (vessels of a CT or 3D US)",
           [segment.add_segment_commands])
    _group(sub, "train", "train the learned segmentations on the digital phantoms",
           [segment.add_train_commands])
    service.add_serve_command(sub)


def add_benchmarks(bench: argparse._SubParsersAction) -> None:
    """Register this layer's ``usnav bench NAME`` entries."""
    for module in BENCHMARKS:
        module.add_benchmarks(bench)
