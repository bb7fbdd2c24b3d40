"""Commands of the planning layer: ``usnav demo`` and the ``usnav bench`` group."""

from __future__ import annotations

import argparse

import numpy as np

from calib import cli as calib_cli
from fusion import cli as fusion_cli


def add_commands(sub: argparse._SubParsersAction) -> None:
    bench = sub.add_parser("bench", help="accuracy and speed benchmarks (table + JSON)",
                           description="Run a benchmark: it prints a markdown table with the "
                           "reference measured in the same run and writes JSON.")
    names = bench.add_subparsers(dest="bench", metavar="NAME")
    names.required = True
    calib_cli.add_benchmarks(names)
    fusion_cli.add_benchmarks(names)
    from planning import puncture

    puncture.add_benchmarks(names)
    demo = sub.add_parser(
        "demo", help="run the whole system on the built-in case against ground truth",
        description="Run every stage on the built-in synthetic case: the geometry checks, then "
        "seed 003's chain (probe, dual-arm and needle calibrations, 3D US-CT by vessel CPD, "
        "2D US-3D US slice registration at a breath hold, the plan, the robot pose, simulated "
        "punctures). "
        "Prints one table: each stage's result against ground truth and the paper's figure.")
    demo.add_argument("--seed", type=int, default=3, help="random seed of the case (default 3)")
    demo.add_argument("--out", metavar="DIR", help="write volumes, transforms, plan, markups "
                      "and figures into DIR")
    demo.add_argument("--size", choices=("paper", "small"), default="paper",
                      help="phantom resolution: paper (seed 003's voxels, default) or small "
                      "(coarser, quicker; the slice registration is less reliable there)")
    demo.set_defaults(func=_demo)
    _add_plan(sub)


def _parse_point(text: str, flag: str) -> list[float]:
    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise ValueError(f"{flag}: expected three numbers x,y,z, got {text!r}") from None
    if len(values) != 3:
        raise ValueError(f"{flag}: expected three numbers x,y,z, got {len(values)}")
    return values


def _add_plan(sub: argparse._SubParsersAction) -> None:
    plan = sub.add_parser(
        "plan", help="check a needle path on the CT and map it to the robot",
        description="Check the straight path from entry to target against marked structures "
        "and, with a transform chain, compute the needle pose in the puncture robot base "
        "(seed 003 eq. 8-11). Points are LPS mm as SimpleITK reads the CT (RAS with --ras).")
    plan.add_argument("--ct", required=True, help="CT volume (NIfTI, NRRD, MHA, ...)")
    plan.add_argument("--entry", help="entry point x,y,z (mm)")
    plan.add_argument("--target", help="target point x,y,z (mm)")
    plan.add_argument("--markups", help="Slicer point list with 'entry' and 'target'")
    plan.add_argument("--ras", action="store_true", help="--entry/--target are RAS, not LPS")
    plan.add_argument("--structures", nargs="*", default=[], metavar="[NAME=]MASK",
                      help="binary masks on the CT grid to keep clear of")
    plan.add_argument("--body", help="body mask (for tissue length and skin angle)")
    plan.add_argument("--margin", type=float, default=5.0, help="safety margin in mm (5)")
    plan.add_argument("--chain", help="JSON of <to>_from_<from> transforms linking ct to pb "
                      "(and pf_from_nt for the flange pose)")
    plan.add_argument("--out", help="plan JSON")
    plan.add_argument("--markups-out", help="Slicer point list of entry and target")
    plan.add_argument("--figure", help="PNG: three CT slices through the target")
    plan.set_defaults(func=_plan)


def _plan(args: argparse.Namespace) -> int:
    from pathlib import Path

    from calib.frames import FrameGraph
    from calib.io.markups import write_markups
    from calib.io.transform_files import read_transforms_json
    from planning import plan as planning

    if args.markups and (args.entry or args.target):
        raise ValueError("--markups: give either --markups or --entry/--target, not both")
    if args.markups:
        entry, target = planning.plan_from_markups(args.markups)
    elif args.entry and args.target:
        entry = _parse_point(args.entry, "--entry")
        target = _parse_point(args.target, "--target")
        if args.ras:
            entry, target = planning.ras_to_lps_point(entry), planning.ras_to_lps_point(target)
    else:
        raise ValueError("--entry/--target: both are needed (or --markups)")
    ct = planning.read_image(args.ct, "CT")
    structures = []
    for item in args.structures:
        name, _, path = item.rpartition("=")
        name = name or Path(path).name.split(".")[0]
        structures.append((name, planning.read_image(path, f"structure {name}")))
    body = planning.read_image(args.body, "body mask") if args.body else None
    chain = FrameGraph(read_transforms_json(args.chain)) if args.chain else None
    plan = planning.make_plan(ct, entry, target, structures, args.margin, chain, body)

    doc = planning.plan_to_dict(plan)
    print(f"depth {doc['depth_mm']:.1f} mm", end="")
    for name, value in doc["clearance_mm"].items():
        print(f"; clearance to {name} {value:.1f} mm", end="")
    print()
    if "robot" in doc and "urscript" in doc["robot"]:
        print(doc["robot"]["urscript"])
    if args.out:
        planning.write_plan_json(args.out, plan)
    if args.markups_out:
        write_markups(args.markups_out, np.vstack([plan.entry, plan.target]),
                      labels=["entry", "target"], name="plan")
    if args.figure:
        planning.plan_figure(args.figure, ct, plan, structures)
    return 0


def _demo(args: argparse.Namespace) -> int:
    from pathlib import Path

    from planning.demo import format_results, run_demo

    out = Path(args.out) if args.out else None
    if out is not None and out.exists() and not out.is_dir():
        raise ValueError(f"--out: {out} exists and is not a folder")
    results = run_demo(seed=args.seed, out=out, size=args.size)
    print(format_results(results))
    if out is not None:
        print(f"wrote the outputs into {out}/")
    failed = [r.stage for r in results if not r.ok]
    if failed:
        print(f"usnav demo: {len(failed)} stage(s) missed their ground truth: {', '.join(failed)}")
        return 1
    return 0
