"""``usnav calibrate pivot|tcp|dual-arm|hand-eye|instrument-plane``: tool and robot calibrations.

Each command reads its recordings (see :mod:`calib.pose_table` for the file
forms), runs the calibration, and writes a JSON document: the transforms in
the form :func:`calib.io.transform_files.read_transforms_json` reads
(``{"transforms": {"a_from_b": {"matrix", "units"}}}``), the error
statistics, the held-out validation error where the data allow one, and the
poses used and rejected. Without ``--out`` the JSON goes to stdout; with it, a
short summary does. ``--transform-out`` also writes the main transform as an
ITK transform file for 3D Slicer. Nothing is written unless the calibration
succeeded; bad input is one line on stderr and exit status 1 (planning.cli).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from calib.choices import ALL_HAND_EYE_METHODS, HAND_EYE_SETUPS

__all__ = ["add_calibrate_commands"]


# ---------------------------------------------------------------- output

def _check_output_paths(args: argparse.Namespace) -> None:
    """Refuse unusable output names before any work is done."""
    from calib.io.atomic import check_output
    from calib.io.transform_files import ITK_SUFFIXES

    for flag, path in (("--out", args.out), ("--transform-out", args.transform_out)):
        if path is not None:
            check_output(path, flag)
    if args.transform_out is not None and Path(args.transform_out).suffix.lower() not in \
            ITK_SUFFIXES:
        raise ValueError(f"--transform-out {args.transform_out}: not an ITK transform file name "
                         f"(expected {', '.join(ITK_SUFFIXES)})")


def _emit(args: argparse.Namespace, doc: dict, main_transform: str, summary: list[str]) -> int:
    from calib.io.atomic import atomic_write
    from calib.io.json_text import dumps, jsonable
    from calib.io.transform_files import write_itk_transform

    doc = jsonable(doc)
    text = dumps(doc) + "\n"
    matrix = doc["transforms"][main_transform]["matrix"]
    if args.out is None:
        if args.transform_out is not None:
            write_itk_transform(args.transform_out, matrix)
        sys.stdout.write(text)
        return 0
    # the JSON is renamed into place only after the ITK file was written: both or neither
    with atomic_write(args.out) as fh:
        fh.write(text)
        if args.transform_out is not None:
            write_itk_transform(args.transform_out, matrix)
    for line in summary:
        print(line)
    print(f"wrote {args.out}" + (f" and {args.transform_out} ({main_transform})"
                                 if args.transform_out else ""))
    return 0


def _about(where, fn, *args, **kwargs):
    """Run a calibration; a ValueError it raises is re-raised naming the input file(s)."""
    try:
        return fn(*args, **kwargs)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def _transforms(**named) -> dict:
    return {name: {"matrix": m, "units": "mm"} for name, m in named.items()}


def _fmt_vec(v) -> str:
    return "[" + ", ".join(f"{float(x):.3f}" for x in v) + "]"


def _add_outputs(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--out", metavar="FILE.json",
                   help="write the result JSON here (default: print it to stdout)")
    p.add_argument("--transform-out", metavar="FILE.tfm",
                   help=f"also write {what} as an ITK transform file (.tfm, .txt, .h5)")


# ---------------------------------------------------------------- pivot

def _pivot(args: argparse.Namespace) -> int:
    from calib import pivot as pv
    from calib.pose_table import read_poses

    _check_output_paths(args)
    if args.method == "joint":
        return _pivot_joint(args)
    poses = read_poses(args.poses, args.transform, args.units)
    res = _about(args.poses, pv.pivot_calibration, poses.poses, args.method,
                 min_spread_deg=args.min_spread)
    rejected = list(poses.skipped)
    for i in res.rejected:
        d = float(pv.pivot_distances(poses.poses[i:i + 1], res.tip, res.pivot)[0])
        rejected.append({"pose": poses.labels[i],
                         "reason": f"{d:.3f} mm from the pivot point (outlier)"})
    validation = None
    if len(res.used) >= 6:
        validation = pv.pivot_cross_validation(poses.poses[res.used],
                                               "algebraic" if args.method == "robust"
                                               else args.method)
    doc = {
        "calibration": "pivot", "method": args.method, "input": poses.source,
        "transforms": _transforms(marker_from_tip=res.marker_from_tip),
        "tip_mm": res.tip, "pivot_mm": res.pivot,
        "errors": {"rms_mm": res.rms_mm, "mean_distance_mm": res.mean_distance_mm,
                   "max_distance_mm": res.max_distance_mm,
                   "rotation_spread_deg": res.rotation_spread_deg,
                   "distances_mm": res.distances},
        "validation": validation,
        "poses_used": [poses.labels[i] for i in res.used],
        "poses_rejected": rejected,
    }
    summary = [f"pivot ({args.method}): tip {_fmt_vec(res.tip)} mm in the marker frame, pivot "
               f"{_fmt_vec(res.pivot)} mm",
               f"  rms {res.rms_mm:.3f} mm, mean distance {res.mean_distance_mm:.3f} mm, max "
               f"{res.max_distance_mm:.3f} mm over {len(res.used)} poses ({len(rejected)} "
               f"rejected), rotation spread {res.rotation_spread_deg:.1f}°"]
    if validation:
        summary.append(f"  held-out rms {validation['validation_rms_mm']:.3f} mm "
                       f"({validation['folds']}-fold)")
    return _emit(args, doc, "marker_from_tip", summary)


def _pivot_joint(args: argparse.Namespace) -> int:
    import numpy as np

    from calib import pivot as pv
    from calib.io.errors import FileFormatError

    path = Path(args.poses)
    if not path.is_file() or path.suffix.lower() != ".json":
        raise FileFormatError(path, "the joint method reads a JSON file with 'markers' (frames × "
                              "markers × 3) and 'design' (markers × 3)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        markers = np.array(data["markers"], dtype=np.float64)
        design = np.array(data["design"], dtype=np.float64)
        tip0 = data.get("tip_estimate")
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FileFormatError(path, f"not valid JSON ({exc})") from None
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise FileFormatError(path, f"expected keys 'markers' and 'design' holding numbers "
                              f"({type(exc).__name__}: {exc})") from None
    res = _about(path, pv.pivot_joint_template, markers, design, tip0, solver=args.solver,
                 min_spread_deg=args.min_spread)
    if not res.converged:
        raise ValueError(f"{path}: the {args.solver} solver did not converge in "
                         f"{res.iterations} iterations")
    p = res.pivot
    doc = {
        "calibration": "pivot", "method": "joint", "solver": args.solver, "input": str(path),
        "transforms": _transforms(marker_from_tip=p.marker_from_tip),
        "tip_mm": p.tip, "pivot_mm": p.pivot, "template_mm": res.template,
        "errors": {"rms_mm": p.rms_mm, "mean_distance_mm": p.mean_distance_mm,
                   "max_distance_mm": p.max_distance_mm,
                   "rotation_spread_deg": p.rotation_spread_deg,
                   "template_rms_mm": res.template_rms_mm, "design_fre_mm": res.design_fre_mm},
        "iterations": res.iterations,
        "poses_used": [f"frame {i}" for i in range(len(markers))], "poses_rejected": [],
    }
    summary = [f"pivot (joint template, {args.solver}): tip {_fmt_vec(p.tip)} mm in the design "
               f"frame; rms {p.rms_mm:.3f} mm, mean distance {p.mean_distance_mm:.3f} mm over "
               f"{len(markers)} frames; template rms {res.template_rms_mm:.3f} mm, design FRE "
               f"{res.design_fre_mm:.3f} mm; iterations {res.iterations}"]
    return _emit(args, doc, "marker_from_tip", summary)


# ---------------------------------------------------------------- TCP

def _tcp(args: argparse.Namespace) -> int:
    import numpy as np

    from calib import tcp
    from calib.pose_table import parse_point, read_points, read_poses
    from calib.transforms import check_rigid

    _check_output_paths(args)
    if args.postures is not None:
        poses = read_poses(args.postures, args.transform, args.units)
        res = _about(args.postures, tcp.tcp_four_posture, poses.poses,
                     min_spread_deg=args.min_spread)
        validation = None
        if len(res.validation):
            validation = {"leave_one_out_rms_mm": float(np.sqrt(np.mean(res.validation**2))),
                          "leave_one_out_max_mm": float(np.max(res.validation)),
                          "leave_one_out_mm": res.validation}
        doc = {"calibration": "tcp", "method": "four-posture", "input": poses.source,
               "transforms": _transforms(flange_from_tcp=res.flange_from_tcp),
               "tcp_mm": res.tcp, "point_mm": res.point,
               "errors": {"rms_mm": res.rms_mm, "mean_distance_mm": res.mean_distance_mm,
                          "max_distance_mm": res.max_distance_mm,
                          "rotation_spread_deg": res.rotation_spread_deg,
                          "distances_mm": res.distances},
               "validation": validation or "none: 4 postures leave no redundancy for a held-out "
                                           "error; record 5 or more",
               "poses_used": poses.labels, "poses_rejected": poses.skipped}
        summary = [f"tcp (four-posture): tool tip {_fmt_vec(res.tcp)} mm in the flange frame, "
                   f"touched point {_fmt_vec(res.point)} mm in the base",
                   f"  rms {res.rms_mm:.3f} mm, mean distance {res.mean_distance_mm:.3f} mm "
                   f"over {len(poses.poses)} postures, spread {res.rotation_spread_deg:.1f}°"]
        return _emit(args, doc, "flange_from_tcp", summary)

    if len(args.points) == 1:
        pts = read_points(args.points[0], "TCP points")
    else:
        pts = np.array([parse_point(t, f"P{i + 1}") for i, t in enumerate(args.points)])
    if len(pts) != 3:
        raise ValueError(f"--points: expected three points P1 P2 P3, got {len(pts)}")
    marker = None
    if args.marker_pose is not None:
        from calib.io.transform_files import read_transform

        marker = check_rigid(read_transform(args.marker_pose), f"{args.marker_pose}")
    res = _about("--points", tcp.tcp_from_three_points, *pts, tracker_from_marker=marker)
    name = f"{res.frame}_from_tcp"
    doc = {"calibration": "tcp", "method": "three-point", "points_mm": pts,
           "transforms": _transforms(**{name: res.frame_from_tcp}),
           "tube_length_mm": res.tube_length_mm, "p3_offset_mm": res.p3_offset_mm,
           "validation": "none: three points define the frame exactly, with no redundancy for "
                         "a held-out error",
           "poses_used": ["P1", "P2", "P3"], "poses_rejected": []}
    summary = [f"tcp (three points, seed 004 eq. 25-28): {name} origin "
               f"{_fmt_vec(res.frame_from_tcp[:3, 3])} mm, axis "
               f"{_fmt_vec(res.frame_from_tcp[:3, 2])}; tube {res.tube_length_mm:.1f} mm, P3 "
               f"{res.p3_offset_mm:.1f} mm off the axis"]
    return _emit(args, doc, name, summary)


# ---------------------------------------------------------------- dual arm

def _read_pairs(path) -> tuple:  # (ib, pb), each (N, 3)
    import numpy as np

    from calib.io.errors import FileFormatError, require_file
    from calib.pose_table import read_table

    path = Path(path)
    if path.suffix.lower() == ".json":
        require_file(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            ib = np.array(data["ib"], dtype=np.float64)
            pb = np.array(data["pb"], dtype=np.float64)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise FileFormatError(path, f"not valid JSON ({exc})") from None
        except (KeyError, TypeError, ValueError) as exc:
            raise FileFormatError(path, "expected keys 'ib' and 'pb', each a list of [x, y, z] "
                                  f"({type(exc).__name__}: {exc})") from None
        return ib, pb
    arr = read_table(path, (6,), "touch-point pairs: ib_x ib_y ib_z pb_x pb_y pb_z")
    return arr[:, :3], arr[:, 3:]


def _dual_arm(args: argparse.Namespace) -> int:
    from calib.dual_arm import dual_arm_calibration

    _check_output_paths(args)
    ib, pb = _read_pairs(args.pairs)
    res = _about(args.pairs, dual_arm_calibration, ib, pb, symmetry_tol_mm=args.symmetry_tol)
    doc = {"calibration": "dual-arm", "method": "paired-point SVD", "input": str(args.pairs),
           "transforms": _transforms(pb_from_ib=res.pb_from_ib),
           "errors": {"fre_mm": res.fre_mm, "max_residual_mm": res.max_residual_mm,
                      "residuals_mm": res.residuals},
           "validation": {"leave_one_out_rms_mm": res.validation_rms_mm,
                          "leave_one_out_mm": res.leave_one_out},
           "poses_used": [f"pair {i + 1}" for i in range(len(ib))], "poses_rejected": []}
    summary = [f"dual-arm: pb_from_ib from {len(ib)} touch points; FRE {res.fre_mm:.3f} mm, max "
               f"residual {res.max_residual_mm:.3f} mm, leave-one-out "
               f"{res.validation_rms_mm:.3f} mm RMS"]
    return _emit(args, doc, "pb_from_ib", summary)


# ---------------------------------------------------------------- hand-eye

def _hand_eye(args: argparse.Namespace) -> int:
    from calib import hand_eye as he
    from calib.pose_table import pair_poses, read_poses

    _check_output_paths(args)
    robot = read_poses(args.robot, args.robot_transform, args.robot_units)
    tracker = read_poses(args.tracker, args.tracker_transform, "mm")
    where = f"{args.robot} and {args.tracker}"
    b, a, labels, skipped = _about(where, pair_poses, robot, tracker, "robot poses",
                                   "tracker poses")
    limits = {"max_rotation_rms_deg": args.max_rotation_residual,
              "max_translation_rms_mm": args.max_translation_residual}
    extra = {}
    validation = None
    if args.method == "trajectory":
        if args.setup != "eye-to-hand":
            raise ValueError("--method trajectory: seed 004's method is for a fixed tracker "
                             "watching a marker on the flange (--setup eye-to-hand)")
        segments = _about(where, he.split_trajectory, b, a)
        res = _about(where, he.hand_eye_trajectory, segments, args.rotation_fit, **limits)
        extra["segments"] = {k: len(v[0]) for k, v in segments.items()}
    else:
        res = _about(where, he.hand_eye_calibration, b, a, args.setup, args.method, **limits)
        if len(b) >= 6 and res.plausible:
            validation = he.hand_eye_cross_validation(b, a, args.setup, args.method)
    hard = [p for p in res.problems if "NaN" in p or "not a rotation" in p]
    if hard:
        raise ValueError(f"hand-eye ({res.method}): {'; '.join(hard)}; try another --method")
    if args.setup == "eye-to-hand":
        x_name, y_name = "flange_from_marker", "base_from_tracker"
    else:
        x_name, y_name = "flange_from_sensor", "base_from_target"
    doc = {"calibration": "hand-eye", "method": res.method, "setup": args.setup,
           "input": {"robot": robot.source, "tracker": tracker.source},
           "transforms": _transforms(**{x_name: res.flange_from_mounted,
                                        y_name: res.base_from_fixed}),
           "errors": {"rotation_rms_deg": res.rotation_rms_deg,
                      "translation_rms_mm": res.translation_rms_mm,
                      "rotation_residuals_deg": res.rotation_residuals_deg,
                      "translation_residuals_mm": res.translation_residuals_mm},
           "plausible": res.plausible, "problems": list(res.problems),
           "validation": validation, **extra,
           "poses_used": labels, "poses_rejected": skipped}
    summary = [f"hand-eye ({res.method}, {args.setup}) from {len(b)} pose pairs: {x_name} "
               f"translation {_fmt_vec(res.flange_from_mounted[:3, 3])} mm",
               f"  residual {res.rotation_rms_deg:.3f}° / {res.translation_rms_mm:.3f} mm RMS"
               + (f"; held-out {validation['validation_rotation_rms_deg']:.3f}° / "
                  f"{validation['validation_translation_rms_mm']:.3f} mm" if validation else "")]
    if not res.plausible:
        print(f"usnav calibrate hand-eye: warning: implausible result ({'; '.join(res.problems)})",
              file=sys.stderr)
    return _emit(args, doc, x_name, summary)


# ---------------------------------------------------------------- seed 000

def _instrument_plane(args: argparse.Namespace) -> int:
    import numpy as np

    from calib import instrument_plane as ip
    from calib.pose_table import read_poses, read_table

    _check_output_paths(args)
    robot = read_poses(args.robot, args.robot_transform, args.robot_units)
    blobs = read_table(args.blobs, (2,), "blob centroids u v (pixels)")
    if len(blobs) != robot.total:
        raise ValueError(f"blobs and robot poses: counts differ ({len(blobs)} blobs in "
                         f"{args.blobs}, {robot.total} robot poses in {args.robot})")
    blobs = blobs[robot.index]
    fi = None
    if args.instrument is not None:
        from calib.io.transform_files import read_transform

        fi = read_transform(args.instrument)
    n = len(blobs)
    if args.holdout_every < 0 or args.holdout_every == 1:
        raise ValueError(f"--holdout-every: expected 0 (no validation) or K ≥ 2, got "
                         f"{args.holdout_every}")
    held = (np.arange(n) % args.holdout_every == args.holdout_every - 1
            if args.holdout_every >= 2 else np.zeros(n, dtype=bool))
    res = _about(f"{args.robot} and {args.blobs}", ip.instrument_plane_calibration,
                 robot.poses[~held], blobs[~held], fi)
    validation = None
    if np.any(held):
        validation = ip.instrument_plane_errors(robot.poses[held], blobs[held],
                                                res.us2d_from_base, res.pixels_per_mm, fi)
    doc = {"calibration": "instrument-plane", "method": "seed 000 line-plane model",
           "input": {"robot": robot.source, "blobs": str(args.blobs)},
           "transforms": _transforms(us2d_from_base=res.us2d_from_base,
                                     base_from_img=res.base_from_img),
           "pixels_per_mm": res.pixels_per_mm, "mm_per_pixel": 1.0 / res.pixels_per_mm,
           "errors": res.errors, "validation": validation,
           "iterations": res.iterations,
           "poses_used": [robot.labels[i] for i in np.flatnonzero(~held)],
           "poses_validation": [robot.labels[i] for i in np.flatnonzero(held)],
           "poses_rejected": robot.skipped}
    e = res.errors
    summary = [f"instrument-plane (seed 000) from {int(np.sum(~held))} poses: scales "
               f"{res.pixels_per_mm[0]:.4f}, {res.pixels_per_mm[1]:.4f} pixel/mm; image error "
               f"mean {e['mean_distance_mm']:.3f} mm, max {e['max_distance_mm']:.3f} mm"]
    if validation:
        summary.append(f"  held-out ({validation['poses']} poses): mean "
                       f"{validation['mean_distance_mm']:.3f} mm, max "
                       f"{validation['max_distance_mm']:.3f} mm")
    return _emit(args, doc, "base_from_img", summary)


# ---------------------------------------------------------------- parsers

_POSE_FILES = ("a PLUS sequence (.igs.mha, .seq.nrrd), a folder of 4x4 .txt matrices, a CSV "
               "(16 numbers, x y z rx ry rz, or x y z qx qy qz qw per row) or a JSON list of poses")


def _add_pose_source(p: argparse.ArgumentParser, flag: str, what: str,
                     units_help: str = "translation units of a CSV/JSON (default mm)") -> None:
    """``--<flag>`` (a pose file), ``--<flag>-transform`` and ``--<flag>-units``."""
    p.add_argument(f"--{flag}", required=True, metavar=f"{flag.upper()}_POSES",
                   help=f"{what}: {_POSE_FILES}")
    p.add_argument(f"--{flag}-transform", metavar="NAME",
                   help=f"transform of a {flag} sequence file")
    p.add_argument(f"--{flag}-units", choices=("mm", "m"), default="mm", help=units_help)


def _add_spread_and_units(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--min-spread", type=float, default=5.0, metavar="DEG",
                   help=f"refuse {what} whose orientations spread less (default 5°)")
    p.add_argument("--units", choices=("mm", "m"), default="mm",
                   help="translation units of a CSV/JSON (default mm; a UR controller gives m)")


def add_calibrate_commands(what: argparse._SubParsersAction) -> None:
    """Register pivot, tcp, dual-arm, hand-eye and instrument-plane under ``usnav calibrate``."""
    p = what.add_parser("pivot", help="needle/stylus tip from poses pivoting about it",
                        description="Tip of a tracked tool from poses taken while the tip rests "
                        f"in a divot. POSES is {_POSE_FILES}; for --method joint, a JSON file "
                        "with 'markers' (frames x markers x 3, mm) and 'design' (markers x 3).")
    p.add_argument("--poses", required=True, metavar="POSES")
    p.add_argument("--transform", metavar="NAME",
                   help="tool transform of a sequence file, e.g. StylusToReference (computed "
                   "from StylusToTracker and ReferenceToTracker when needed)")
    p.add_argument("--method", choices=("algebraic", "sphere", "robust", "joint"),
                   default="algebraic")
    p.add_argument("--solver", choices=("lm", "gradient-descent"), default="lm",
                   help="joint method: Levenberg-Marquardt or seed 001's fixed-step descent")
    _add_spread_and_units(p, "poses")
    _add_outputs(p, "marker_from_tip")
    p.set_defaults(func=_pivot)

    p = what.add_parser("tcp", help="tool centre point: three digitised points or four postures",
                        description="Tool centre point from three digitised points P1, P2 (tube "
                        "axis, origin at P2) and P3 (on the guide), seed 004 eq. 25-28, or from "
                        "N >= 4 flange postures touching one point (seed 003).")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--points", nargs="+", metavar="P",
                     help="P1 P2 P3 as x,y,z (mm, tracker frame), or one file with three points")
    src.add_argument("--postures", metavar="POSES", help=f"flange poses: {_POSE_FILES}")
    p.add_argument("--marker-pose", metavar="FILE",
                   help="tracker_from_marker when the points were digitised: gives "
                   "marker_from_tcp (eq. 28)")
    p.add_argument("--transform", metavar="NAME", help="transform of a sequence file")
    _add_spread_and_units(p, "postures")
    _add_outputs(p, "the TCP transform")
    p.set_defaults(func=_tcp)

    p = what.add_parser("dual-arm", help="one arm's base in the other's from shared touch points",
                        description="pb_from_ib from N >= 4 asymmetric points touched by both "
                        "arms' tool tips and recorded in both bases (seed 003), by the "
                        "paired-point SVD, with the leave-one-out error.")
    p.add_argument("--pairs", required=True, metavar="PAIRS",
                   help="CSV rows ib_x ib_y ib_z pb_x pb_y pb_z (mm), or JSON with lists 'ib' "
                   "and 'pb' of [x, y, z]")
    p.add_argument("--symmetry-tol", type=float, default=2.0, metavar="MM",
                   help="refuse points whose distance patterns agree within this (default 2 mm)")
    _add_outputs(p, "pb_from_ib")
    p.set_defaults(func=_dual_arm)

    p = what.add_parser("hand-eye", help="marker or sensor on the flange, and the fixed frame",
                        description="Hand-eye calibration. eye-to-hand: a fixed tracker sees a "
                        "marker on the flange; gives flange_from_marker and base_from_tracker. "
                        "eye-in-hand: a sensor on the flange sees a fixed target; gives "
                        "flange_from_sensor and base_from_target. tsai, park, horaud, andreff, "
                        "daniilidis: OpenCV calibrateHandEye (AX = XB); shah, li: OpenCV "
                        "calibrateRobotWorldHandEye (AX = ZB); trajectory: seed 004 without "
                        "AX = XB (straight moves along the base x, y, z axes, then rotations).")
    _add_pose_source(p, "robot", "base_from_flange per pose")
    p.add_argument("--tracker", required=True, metavar="TRACKER_POSES",
                   help="sensor_from_target per pose (tracker_from_marker for eye-to-hand)")
    p.add_argument("--tracker-transform", metavar="NAME",
                   help="transform of a tracker sequence file, e.g. MarkerToTracker")
    p.add_argument("--setup", choices=HAND_EYE_SETUPS, default="eye-to-hand")
    p.add_argument("--method", choices=ALL_HAND_EYE_METHODS, default="tsai")
    p.add_argument("--rotation-fit", choices=("mean", "paper"), default="mean",
                   help="trajectory method: chordal mean or seed 004 eq. 20-21 as written")
    p.add_argument("--max-rotation-residual", type=float, default=2.0, metavar="DEG",
                   help="flag the result implausible above this RMS residual (default 2°)")
    p.add_argument("--max-translation-residual", type=float, default=5.0, metavar="MM",
                   help="flag the result implausible above this RMS residual (default 5 mm)")
    _add_outputs(p, "flange_from_marker (or flange_from_sensor)")
    p.set_defaults(func=_hand_eye)

    p = what.add_parser("instrument-plane",
                        help="fixed probe in the robot base from a robot-held instrument's blobs",
                        description="Seed 000: the robot-held instrument's axis crosses the "
                        "image plane where its blob appears; identifies us2d_from_base and the "
                        "two pixel scales (8 parameters) by iterated linearised least squares, "
                        "validated on held-out poses.")
    p.add_argument("--blobs", required=True, metavar="BLOBS.csv",
                   help="one row u v (pixels: column, row) per robot pose")
    _add_pose_source(p, "robot", "base_from_flange per blob")
    p.add_argument("--instrument", metavar="FILE",
                   help="flange_from_instrument (the axis is its z axis; default: the flange's)")
    p.add_argument("--holdout-every", type=int, default=5, metavar="K",
                   help="hold every K-th pose out of the fit for validation (default 5; 0: none)")
    _add_outputs(p, "base_from_img (pixels to base mm)")
    p.set_defaults(func=_instrument_plane)
