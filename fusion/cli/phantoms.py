"""``usnav phantom femur`` and ``usnav phantom abdomen``: digital phantoms with their truth.

The simulators live in :mod:`fusion.phantoms` (seed 002's robot-swept femur,
seed 003's abdomen); these commands write a case into a folder.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fusion.choices import FEMUR_SIZES, FEMUR_STYLES

__all__ = ["add_phantom_commands"]


def add_phantom_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``usnav phantom femur`` and ``usnav phantom abdomen``."""
    _add_femur(sub)
    _add_abdomen(sub)


def _cmd_femur(args: argparse.Namespace) -> int:
    from calib.io import check_output
    from fusion.phantoms.femur import SLICE_SPACING_MM, make_femur_case, write_femur_case

    check_output(args.out, "--out", folder=True)
    case = make_femur_case(seed=args.seed, size=args.size, n_slices=args.slices,
                           style=args.style)
    files = write_femur_case(case, args.out)
    cols, rows = case.sequence.image_size
    print(f"femur phantom (seed {case.seed}, {len(case.sequence)} slices of {cols}×{rows} px, "
          f"{case.pixel_mm} mm/px, {SLICE_SPACING_MM} mm apart) in {case.seconds:.1f} s")
    for key, path in files.items():
        print(f"  {key:15s} {path}")
    return 0


def _add_femur(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "femur", help="robot-swept B-mode slices of a thigh with the true femur surface",
        description="Simulate seed 002's acquisition: a robot sweeps a probe along a thigh in "
        "slices 0.6061 mm apart; writes the tracked sequence, the Image→Probe calibration, the "
        "robot chain and the true bone surface (STL, LPS).")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--seed", type=int, default=2, help="random seed (default 2)")
    p.add_argument("--size", choices=sorted(FEMUR_SIZES), default="paper",
                   help="paper: 297 slices of 720×576 px (default); small/tiny for tests")
    p.add_argument("--slices", type=int, default=None, help="number of slices (default: size's)")
    p.add_argument("--style", choices=FEMUR_STYLES, default="digital",
                   help="digital: seed 002's images (default); fascia: bright fascia lines, a grey "
                   "shadow and black columns beside the field, like the real L14 bone recording")
    p.set_defaults(func=_cmd_femur)


def _add_abdomen(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "abdomen", help="digital abdomen: CT + 3D US of a liver with vessels, tumours, truth",
        description="Simulate a CT (HU) and a 3D US (B-mode, seed 003's 460x375x128 voxels of "
        "0.34x0.34x0.66 mm) of one liver with portal and hepatic vessel trees and tumours, the "
        "US taken at a breath hold of seed 003 eq. 7; write the volumes (NRRD), label masks, "
        "the true us3d_from_ct (JSON and .tfm) and the tumour centroids (Slicer .mrk.json).")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--seed", type=int, default=3, help="anatomy seed (default 3)")
    p.add_argument("--breath-hold", type=float, default=0.0, metavar="T",
                   help="breath hold of the US in seconds, eq. 7 (default 0 = the CT's)")
    p.add_argument("--size", choices=("paper", "small"), default="paper",
                   help="paper: clinical CT voxels and seed 003's US grid (default); small: "
                   "same fields of view, coarser voxels")
    p.add_argument("--no-ribs", action="store_true", help="leave the ribs (and their shadows) out")
    p.add_argument("--tumours", type=int, default=6, help="number of tumours (default 6)")
    p.set_defaults(func=_phantom_abdomen)


def _phantom_abdomen(args: argparse.Namespace) -> int:
    import numpy as np

    from calib.io import check_output
    from fusion.phantoms.abdomen import make_abdomen_case, write_abdomen_case

    check_output(args.out, "--out", folder=True)
    case = make_abdomen_case(args.seed, args.breath_hold, args.size, ribs=not args.no_ribs,
                             n_tumours=args.tumours)
    files = write_abdomen_case(case, args.out)
    print(f"abdomen seed {case.seed}, breath hold {case.breath_hold_s:g} s (liver moved "
          f"{np.round(case.displacement_mm, 2).tolist()} mm), {len(case.landmarks_ct)} tumours, "
          f"simulated in {case.seconds:.1f} s")
    print(f"CT {case.ct.GetSize()} at {case.ct.GetSpacing()} mm; US {case.us3d.GetSize()} at "
          f"{case.us3d.GetSpacing()} mm")
    print(f"wrote {len(files)} files to {Path(args.out)}")
    return 0
