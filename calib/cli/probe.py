"""``usnav calibrate probe``: wire-phantom probe calibration from tracked recordings.

Reads the recordings and the phantom, runs
:func:`calib.probe_recording.run_probe_calibration` and writes the outputs
(JSON, ITK transform, PNG report) only once everything succeeded, each
atomically.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from calib.choices import BUILTIN_PHANTOM_NAMES, LABELLINGS, PROBE_METHODS

__all__ = ["add_calibrate_commands"]



# ---- command --------------------------------------------------------------------------------


def _check_outputs(args) -> None:
    from calib.io.atomic import check_output
    from calib.io.transform_files import ITK_SUFFIXES

    if args.transform_out and Path(args.transform_out).suffix.lower() not in ITK_SUFFIXES:
        raise ValueError(f"{args.transform_out}: not an ITK transform file name (expected "
                         f"{', '.join(ITK_SUFFIXES)})")
    if args.report and Path(args.report).suffix.lower() != ".png":
        raise ValueError(f"{args.report}: the report is a PNG image; name it .png")
    for flag, p in (("--out", args.out), ("--transform-out", args.transform_out),
                    ("--report", args.report)):
        if p:
            check_output(p, flag)


def _probe(args: argparse.Namespace) -> int:
    import cv2

    from calib.io import read_sequence
    from calib.io.atomic import atomic_path, atomic_write
    from calib.io.json_text import dumps
    from calib.io.transform_files import write_itk_transform
    from calib.probe_recording import draw_report, load_phantom_setup, run_probe_calibration
    from calib.wire_detection import SegmentationSettings

    _check_outputs(args)
    setup = load_phantom_setup(args.phantom, args.phantom_to_reference, args.divots)
    overrides = {"detector": args.detector}
    if args.segmentation_spacing is not None:
        overrides["spacing_mm"] = args.segmentation_spacing
    settings = SegmentationSettings.from_plus(setup.segmentation, **overrides)
    cal = read_sequence(args.calibration)
    val = read_sequence(args.validation) if args.validation else None
    run = run_probe_calibration(
        setup, cal, val, method=args.method, labelling=args.labelling, settings=settings,
        pixel_spacing=args.pixel_spacing, progress=not args.no_progress,
        names=(str(args.calibration), str(args.validation)))
    r = run.result
    doc = run.to_json({"phantom": str(args.phantom), "calibration": str(args.calibration),
                       "validation": None if val is None else str(args.validation),
                       "phantom_registration": setup.registration})
    figure = draw_report(run) if args.report else None
    # everything computed: now write, each file atomically
    written = []
    if args.out:
        text = dumps(doc) + "\n"
        with atomic_write(args.out) as fh:
            fh.write(text)
        written.append(str(args.out))
    if args.transform_out:
        write_itk_transform(args.transform_out, r.probe_from_image)
        written.append(str(args.transform_out))
    if figure is not None:
        with atomic_path(args.report) as tmp:
            if not cv2.imwrite(str(tmp), figure):
                raise ValueError(f"{args.report}: OpenCV could not write the PNG")
        written.append(str(args.report))
    sx, sy = r.pixel_spacing
    print(f"probe calibration ({r.method}) from {args.calibration}: pattern found in "
          f"{run.frames_segmented}/{run.frames_total} frames, {r.frames_used} used; labelling "
          f"{run.labelling[0]}/{run.labelling[1]}")
    print(f"pixel spacing {sx:.5f} x {sy:.5f} mm/pixel; {r.points_rejected} points rejected")
    print(f"PRE3D calibration {r.pre3d_mm['mean']:.3f} ± {r.pre3d_mm['std']:.3f} mm "
          "(best 95 % of middle-wire points)")
    if run.validation_pre3d is not None:
        v = run.validation_pre3d
        print(f"PRE3D validation  {v['mean']:.3f} ± {v['std']:.3f} mm "
              f"({run.validation_segmented}/{run.validation_total} frames)")
    if args.out is None:
        print(json.dumps(doc["image_to_probe"]))
    if written:
        print("wrote " + ", ".join(written))
    return 0


def add_calibrate_commands(what: argparse._SubParsersAction) -> None:
    """Register ``usnav calibrate probe``."""
    p = what.add_parser(
        "probe", help="ultrasound probe (pixel→probe) from tracked frames of a wire phantom",
        description="Probe calibration from tracked B-mode frames of a wire phantom: segments "
        "the wire points, labels them from the phantom geometry, computes the middle-wire "
        "points by similar triangles and solves for the Image→Probe transform (pixel spacing "
        "included, as PLUS's). Reports PRE3D (PLUS's definition) on the calibration and "
        "validation frames.")
    p.add_argument("--phantom", required=True, metavar="PHANTOM",
                   help="PLUS configuration .xml (phantom, Phantom→Reference, segmentation "
                   f"settings), our .json/.yaml, or a built-in: {', '.join(BUILTIN_PHANTOM_NAMES)}")
    p.add_argument("--calibration", required=True, metavar="CAL.igs.mha",
                   help="tracked calibration frames (PLUS sequence)")
    p.add_argument("--validation", metavar="VAL.igs.mha",
                   help="held-out tracked frames for the validation PRE3D")
    p.add_argument("--method", choices=PROBE_METHODS, default="linear",
                   help="svd: seed 003 (spacing known); linear: PLUS's least squares with 3σ "
                   "rejection (default); lm: seed 001's 8 parameters; five-wire: seed 004")
    p.add_argument("--phantom-to-reference", metavar="FILE",
                   help="reference_from_phantom transform file (overrides the XML's)")
    p.add_argument("--divots", metavar="DIVOTS.mrk.json",
                   help="stylus-touched phantom landmarks in the reference frame (Slicer "
                   "markups labelled with the landmark names): register the phantom to them")
    p.add_argument("--pixel-spacing", type=float, nargs=2, metavar=("SX", "SY"),
                   help="mm/pixel for --method svd (default: measured from the phantom)")
    p.add_argument("--detector", choices=("morphology", "seed003"), default="morphology",
                   help="spot detector: PLUS-style morphology (default) or seed 003's "
                   "core threshold + minimum enclosing circle")
    p.add_argument("--segmentation-spacing", type=float, metavar="MM",
                   help="approximate mm/pixel for the segmentation tolerances (default: the "
                   "XML's ApproximateSpacingMmPerPixel, else 0.078)")
    p.add_argument("--labelling", choices=LABELLINGS, default="auto",
                   help="which image line is the first pattern / which end its first wire "
                   "(default: the one that calibrates consistently)")
    p.add_argument("--out", metavar="result.json", help="write the result JSON")
    p.add_argument("--transform-out", metavar="ImageToProbe.tfm",
                   help="write probe_from_image as an ITK transform file (3D Slicer)")
    p.add_argument("--report", metavar="report.png",
                   help="write a figure: segmented points on a frame, PRE3D histogram")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=_probe)


