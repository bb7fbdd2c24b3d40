"""``usnav plan``: check a needle path on the CT; with a transform chain, map it to the robot."""

from __future__ import annotations

import argparse

from calib.io.numbers import parse_numbers


def add_plan_command(sub: argparse._SubParsersAction) -> None:
    """Register ``usnav plan``."""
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

    import numpy as np

    from calib.frames import FrameGraph
    from calib.io.atomic import check_output
    from calib.io.markups import write_markups
    from calib.io.transform_files import read_transforms_json
    from planning import plan as planning

    if args.markups and (args.entry or args.target):
        raise ValueError("--markups: give either --markups or --entry/--target, not both")
    for flag, path in (("--out", args.out), ("--markups-out", args.markups_out),
                       ("--figure", args.figure)):
        if path:
            check_output(path, flag)  # fail now, not after reading the CT and planning
    if args.markups:
        entry, target = planning.plan_from_markups(args.markups)
    elif args.entry and args.target:
        entry = parse_numbers(args.entry, "--entry", 3).tolist()
        target = parse_numbers(args.target, "--target", 3).tolist()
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
        at_least = "≥ " if name in doc["clearance_at_least"] else ""
        print(f"; clearance to {name} {at_least}{value:.1f} mm", end="")
    print(f"\nneedle axis (CT, LPS) {np.round(doc['needle_axis'], 4).tolist()}")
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
