"""Hand-eye calibration: where a sensor or a marker sits on the flange, and the fixed frame.

Frames and conventions (all transforms ``<to>_from_<from>``, mm):

- ``base_from_flange_i``: the robot's flange pose i, as its controller reports it.
- ``sensor_from_target_i``: what the sensor (optical tracker, camera, probe
  tracker) measures of the target (a marker, a calibration pattern) at pose i.
- **eye-to-hand**: the sensor is fixed in the room and the target is mounted on
  the flange — an optical tracker watching a reference frame clamped to the end
  effector (seed 004, Fig. 3). Then ``mounted = target``, ``fixed = sensor``:
  ``sensor_from_target_i = inv(base_from_fixed) · base_from_flange_i · flange_from_mounted``.
- **eye-in-hand**: the sensor is mounted on the flange and the target is fixed:
  ``sensor_from_target_i = inv(flange_from_mounted) · inv(base_from_flange_i) · base_from_fixed``.

Either way the result is ``flange_from_mounted`` (the hand-eye X) and
``base_from_fixed`` (the other unknown: the tracker in the robot base for
eye-to-hand, the target in the base for eye-in-hand).

Methods:

- OpenCV ``calibrateHandEye`` (AX = XB over pose pairs): R. Tsai, R. Lenz,
  IEEE TRA 5(3) 1989, doi:10.1109/70.34770; F. Park, B. Martin, IEEE TRA 10(5)
  1994, doi:10.1109/70.326576; R. Horaud, F. Dornaika, IJRR 14(3) 1995,
  doi:10.1177/027836499501400301; N. Andreff, R. Horaud, B. Espiau, 3DIM 1999,
  doi:10.1109/IM.1999.805374; K. Daniilidis, IJRR 18(3) 1999,
  doi:10.1177/02783649922066213. OpenCV's "gripper2base" is ``base_from_flange``
  and "target2cam" is ``sensor_from_target`` for eye-in-hand; for eye-to-hand
  the robot poses are passed inverted and its "cam2gripper" output is then
  ``base_from_fixed`` (OpenCV's documented eye-to-hand use).
- OpenCV ``calibrateRobotWorldHandEye`` (AX = ZB, both unknowns at once):
  M. Shah, J. Mechanisms Robotics 5(3) 2013, doi:10.1115/1.4024473;
  A. Li, L. Wang, D. Wu, Int. J. Phys. Sci. 5(10) 2010. Its equation
  ``cTw · wTb = cTg · gTb`` is fed ``sensor_from_target`` and
  ``flange_from_base`` (eye-in-hand) or ``target_from_sensor`` and
  ``flange_from_base`` (eye-to-hand).
- ``trajectory``: seed 004's method without AX = XB (section 3.2): the
  tracker's axes in the base from three straight flange moves along the base
  axes (eq. 17–18, SVD orthogonalisation), the marker's rotation on the flange
  as a least squares over every recorded pose (eq. 19–21), its translation
  from flange rotations (eq. 22–24), see :func:`hand_eye_trajectory`.

Every result carries the residual of its equation over the poses: the
observed target pose against the one the calibration predicts, as an angle
and a distance at the target's origin. :func:`plausibility_problems` flags a
method that returned NaN, a matrix that is not a rotation, or residuals too
large to be noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calib import choices
from calib.pose_sets import (
    as_pose_stack,
    check_rotation_spread,
    mean_rotation,
    rotation_residuals,
)
from calib.transforms import invert, make_transform, orthonormalize

__all__ = [
    "HAND_EYE_METHODS",
    "ROBOT_WORLD_METHODS",
    "ALL_METHODS",
    "SETUPS",
    "HandEyeResult",
    "hand_eye_calibration",
    "hand_eye_residuals",
    "plausibility_problems",
    "hand_eye_cross_validation",
    "hand_eye_trajectory",
    "split_trajectory",
]

# the names are calib.choices' (the command line lists them without loading OpenCV):
# "tsai" is cv2.CALIB_HAND_EYE_TSAI, "shah" cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, ...
HAND_EYE_METHODS = {name: getattr(cv2, f"CALIB_HAND_EYE_{name.upper()}")
                    for name in choices.HAND_EYE_METHODS}
ROBOT_WORLD_METHODS = {name: getattr(cv2, f"CALIB_ROBOT_WORLD_HAND_EYE_{name.upper()}")
                       for name in choices.ROBOT_WORLD_METHODS}
ALL_METHODS = choices.ALL_HAND_EYE_METHODS
SETUPS = choices.HAND_EYE_SETUPS


@dataclass(frozen=True)
class HandEyeResult:
    """``flange_from_mounted`` (X) and ``base_from_fixed`` with the per-pose residuals.

    ``rotation_residuals_deg`` / ``translation_residuals_mm``: angle and
    distance between each observed ``sensor_from_target`` and the one the
    result predicts (at the target's origin). ``problems`` lists why the
    result is implausible (empty when ``plausible``).
    """

    flange_from_mounted: np.ndarray
    base_from_fixed: np.ndarray
    setup: str
    method: str
    rotation_residuals_deg: np.ndarray
    translation_residuals_mm: np.ndarray
    rotation_rms_deg: float
    translation_rms_mm: float
    plausible: bool
    problems: tuple


def _check_setup(setup: str) -> None:
    if setup not in SETUPS:
        raise ValueError(f"setup: expected one of {', '.join(SETUPS)}, got {setup!r}")


def _check_pairs(base_from_flange, sensor_from_target, min_poses: int = 3,
                 min_spread_deg: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    b = as_pose_stack(base_from_flange, "robot poses")
    a = as_pose_stack(sensor_from_target, "tracker poses")
    if len(a) != len(b):
        raise ValueError(f"robot and tracker poses: counts differ ({len(b)} robot poses, "
                         f"{len(a)} tracker poses); they must be recorded in pairs")
    if len(b) < min_poses:
        raise ValueError(f"robot poses: hand-eye calibration needs at least {min_poses} pose "
                         f"pairs, got {len(b)}")
    check_rotation_spread(b, min_spread_deg, "robot poses",
                          "rotate the flange about at least two different axes")
    return b, a


def _mean_transform(stack: np.ndarray) -> np.ndarray:
    return make_transform(mean_rotation(stack), stack[:, :3, 3].mean(axis=0))


def predicted_observations(base_from_flange, flange_from_mounted, base_from_fixed,
                           setup: str) -> np.ndarray:
    """``sensor_from_target_i`` that the two transforms predict for each robot pose."""
    b = np.asarray(base_from_flange, dtype=np.float64)
    if setup == "eye-to-hand":
        return invert(base_from_fixed) @ b @ flange_from_mounted
    return invert(flange_from_mounted) @ np.linalg.inv(b) @ base_from_fixed


def hand_eye_residuals(base_from_flange, sensor_from_target, flange_from_mounted,
                       base_from_fixed, setup: str) -> tuple[np.ndarray, np.ndarray]:
    """Per-pose (rotation radians, translation mm) between observed and predicted target poses."""
    pred = predicted_observations(base_from_flange, flange_from_mounted, base_from_fixed, setup)
    obs = np.asarray(sensor_from_target, dtype=np.float64)
    rel = np.einsum("nji,njk->nik", pred[:, :3, :3], obs[:, :3, :3])
    rot = rotation_residuals(rel, np.eye(3))
    trans = np.linalg.norm(pred[:, :3, 3] - obs[:, :3, 3], axis=1)
    return rot, trans


def plausibility_problems(flange_from_mounted, base_from_fixed, rotation_rms_deg: float,
                          translation_rms_mm: float, max_rotation_rms_deg: float = 2.0,
                          max_translation_rms_mm: float = 5.0) -> list[str]:
    """Reasons a hand-eye result cannot be trusted (empty list when none)."""
    problems = []
    for name, m in (("flange_from_mounted", flange_from_mounted),
                    ("base_from_fixed", base_from_fixed)):
        m = np.asarray(m, dtype=np.float64)
        if not np.all(np.isfinite(m)):
            problems.append(f"{name} contains NaN or infinite values")
            continue
        r = m[:3, :3]
        dev = float(np.max(np.abs(r.T @ r - np.eye(3))))
        if dev > 1e-6 or np.linalg.det(r) <= 0:
            problems.append(f"{name} is not a rotation (max |RᵀR − I| = {dev:.2g}, det "
                            f"{np.linalg.det(r):.3g})")
    if not problems:
        if not rotation_rms_deg <= max_rotation_rms_deg:
            problems.append(f"rotation residual {rotation_rms_deg:.3g}° RMS exceeds "
                            f"{max_rotation_rms_deg:g}°")
        if not translation_rms_mm <= max_translation_rms_mm:
            problems.append(f"translation residual {translation_rms_mm:.3g} mm RMS exceeds "
                            f"{max_translation_rms_mm:g} mm")
    return problems


def _finish(b, a, x, y, setup, method, max_rotation_rms_deg, max_translation_rms_mm):
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if np.all(np.isfinite(x)) and np.all(np.isfinite(y)):
        rot, trans = hand_eye_residuals(b, a, x, y, setup)
    else:
        rot = trans = np.full(len(b), np.nan)
    rot_rms = float(np.degrees(np.sqrt(np.mean(rot**2))))
    trans_rms = float(np.sqrt(np.mean(trans**2)))
    problems = plausibility_problems(x, y, rot_rms, trans_rms, max_rotation_rms_deg,
                                     max_translation_rms_mm)
    return HandEyeResult(flange_from_mounted=x, base_from_fixed=y, setup=setup, method=method,
                         rotation_residuals_deg=np.degrees(rot), translation_residuals_mm=trans,
                         rotation_rms_deg=rot_rms, translation_rms_mm=trans_rms,
                         plausible=not problems, problems=tuple(problems))


def _rt(stack: np.ndarray) -> tuple[list, list]:
    return ([m[:3, :3].copy() for m in stack], [m[:3, 3].reshape(3, 1).copy() for m in stack])


def hand_eye_calibration(base_from_flange, sensor_from_target, setup: str = "eye-to-hand",
                         method: str = "tsai", min_spread_deg: float = 5.0,
                         max_rotation_rms_deg: float = 2.0,
                         max_translation_rms_mm: float = 5.0) -> HandEyeResult:
    """Classic hand-eye calibration through OpenCV (see the module docstring for the frames).

    ``method``: one of :data:`HAND_EYE_METHODS` (AX = XB; the second unknown
    is then the mean of its per-pose estimates) or :data:`ROBOT_WORLD_METHODS`
    (AX = ZB). Needs ≥ 3 pose pairs whose rotations spread ≥ ``min_spread_deg``
    about two axes. A result with NaN, a non-rotation or residuals above the
    limits comes back with ``plausible=False`` and the ``problems`` listed.
    """
    _check_setup(setup)
    b, a = _check_pairs(base_from_flange, sensor_from_target, 3, min_spread_deg)
    b_inv = np.linalg.inv(b)
    if method in HAND_EYE_METHODS:
        robot = b if setup == "eye-in-hand" else b_inv
        r_out, t_out = cv2.calibrateHandEye(*_rt(robot), *_rt(a),
                                            method=HAND_EYE_METHODS[method])
        out = make_transform(np.asarray(r_out), np.asarray(t_out).reshape(3))
        if setup == "eye-in-hand":   # out = flange_from_sensor; base_from_target = B_i X A_i
            x = out
            y = _mean_transform(b @ x @ a) if np.all(np.isfinite(x)) else np.full((4, 4), np.nan)
        else:                        # out = base_from_tracker; flange_from_marker = B_i⁻¹ Y A_i
            y = out
            x = (_mean_transform(b_inv @ y @ a) if np.all(np.isfinite(y))
                 else np.full((4, 4), np.nan))
    elif method in ROBOT_WORLD_METHODS:
        obs = a if setup == "eye-in-hand" else np.linalg.inv(a)
        r_bw, t_bw, r_gc, t_gc = cv2.calibrateRobotWorldHandEye(
            *_rt(obs), *_rt(b_inv), method=ROBOT_WORLD_METHODS[method])
        world_from_base = make_transform(np.asarray(r_bw), np.asarray(t_bw).reshape(3))
        cam_from_gripper = make_transform(np.asarray(r_gc), np.asarray(t_gc).reshape(3))
        # cam = the mounted frame, world = the fixed frame, in both setups
        x = _safe_inverse(cam_from_gripper)
        y = _safe_inverse(world_from_base)
    elif method == "trajectory":
        raise ValueError("method: 'trajectory' needs the recorded moves; use "
                         "hand_eye_trajectory (or split_trajectory) instead")
    else:
        raise ValueError(f"method: unknown hand-eye method {method!r} (choose from "
                         f"{', '.join(ALL_METHODS)})")
    return _finish(b, a, x, y, setup, method, max_rotation_rms_deg, max_translation_rms_mm)


def _safe_inverse(m: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(m)):
        return np.full((4, 4), np.nan)
    try:
        return np.linalg.inv(m)
    except np.linalg.LinAlgError:
        return np.full((4, 4), np.nan)


def hand_eye_cross_validation(base_from_flange, sensor_from_target, setup: str = "eye-to-hand",
                              method: str = "tsai", folds: int = 5) -> dict:
    """Held-out residuals: fit on all folds but one, predict the held-out observations.

    Returns ``{"validation_rotation_rms_deg", "validation_translation_rms_mm",
    "validation_translation_max_mm", "folds"}``.
    """
    b, a = _check_pairs(base_from_flange, sensor_from_target, 3, 0.0)
    folds = int(min(folds, len(b)))
    if len(b) < 2 * 3 or folds < 2:
        raise ValueError(f"robot poses: cross-validation needs at least 6 pose pairs, got "
                         f"{len(b)}")
    rot, trans = [], []
    for k in range(folds):
        test = np.arange(k, len(b), folds)
        train = np.setdiff1d(np.arange(len(b)), test)
        fit = hand_eye_calibration(b[train], a[train], setup, method, min_spread_deg=0.0)
        r, t = hand_eye_residuals(b[test], a[test], fit.flange_from_mounted,
                                  fit.base_from_fixed, setup)
        rot.append(r)
        trans.append(t)
    rot = np.concatenate(rot)
    trans = np.concatenate(trans)
    return {"validation_rotation_rms_deg": float(np.degrees(np.sqrt(np.mean(rot**2)))),
            "validation_translation_rms_mm": float(np.sqrt(np.mean(trans**2))),
            "validation_translation_max_mm": float(np.max(trans)), "folds": folds}


# ---------------------------------------------------------------- seed 004

_AXES = {"x": 0, "y": 1, "z": 2}


def _segment(segments: dict, name: str) -> tuple[np.ndarray, np.ndarray]:
    if name not in segments:
        raise ValueError(f"trajectory: no {name!r} segment (seed 004's method needs straight "
                         "moves along the base x, y and z axes and a set of flange rotations)")
    b, a = segments[name]
    return _check_pairs(b, a, 3 if name in _AXES else 4, 0.0)


def _axis_direction(b, a, name, max_orientation_change_deg, max_axis_angle_deg) -> np.ndarray:
    axis = _AXES[name]
    turn = np.degrees(rotation_residuals(b, mean_rotation(b)).max())
    if turn > max_orientation_change_deg:
        raise ValueError(f"trajectory segment {name!r}: the flange orientation changes by "
                         f"{turn:.2f}° during the move; seed 004 needs straight moves at a fixed "
                         f"orientation (at most {max_orientation_change_deg:g}°)")
    flange = b[:, :3, 3] - b[:, :3, 3].mean(axis=0)
    _, s, vt = np.linalg.svd(flange, full_matrices=False)
    if s[0] < 1.0:
        raise ValueError(f"trajectory segment {name!r}: the flange moves only {s[0]:.2g} mm")
    angle = np.degrees(np.arccos(min(1.0, abs(vt[0, axis]))))
    if angle > max_axis_angle_deg:
        raise ValueError(f"trajectory segment {name!r}: the flange moves {angle:.1f}° away from "
                         f"the base {name} axis (at most {max_axis_angle_deg:g}°)")
    marker = a[:, :3, 3] - a[:, :3, 3].mean(axis=0)
    _, _, vt_m = np.linalg.svd(marker, full_matrices=False)
    direction = vt_m[0]  # least-squares line through every recorded marker position
    if direction @ (marker.T @ flange[:, axis]) < 0:
        direction = -direction
    return direction


def hand_eye_trajectory(segments: dict, rotation_fit: str = "mean",
                        min_spread_deg: float = 5.0, max_orientation_change_deg: float = 0.5,
                        max_axis_angle_deg: float = 5.0, max_rotation_rms_deg: float = 2.0,
                        max_translation_rms_mm: float = 5.0) -> HandEyeResult:
    """Seed 004's hand-eye calibration without AX = XB (section 3.2, eq. 17–24), eye-to-hand.

    ``segments`` maps ``"x"``, ``"y"``, ``"z"`` (straight flange moves along
    that base axis at a fixed orientation) and ``"rotation"`` (flange rotations,
    ideally about its origin) to ``(base_from_flange, tracker_from_marker)``
    stacks.

    1. ``tracker_from_base`` rotation: the least-squares line through each
       straight move's marker positions gives the base axis in the tracker
       (``r_tx, r_ty, r_tz``, eq. 17), orthogonalised by SVD (eq. 18).
    2. ``flange_from_marker`` rotation from every recorded pose,
       ``R^i = flange_from_base^i · base_from_tracker · tracker_from_marker^i``
       (eq. 19), combined by least squares: ``rotation_fit="mean"`` minimises
       ``Σ |R − R^i|²_F`` (the chordal mean, then SVD); ``"paper"`` solves
       eq. 20–21 as written (each column ``r`` from ``r^iᵀ r = 1``, then SVD),
       a system whose rows are nearly parallel and so worse conditioned. In
       simulation the two differ by about 10 % in rotation error, both
       dominated by the error of step 1 (``usnav bench calibration-methods``).
    3. Translations from eq. 23 over every recorded pose,
       ``t_m^i − R_cb t_bf^i = R_cb R_bf^i t_fm + t_cb``, linear in the marker
       offset ``t_fm`` and the base origin ``t_cb``. With the flange origin
       fixed during the rotations this is eq. 24; using the reported flange
       positions keeps it exact when it is not.

    Returns a :class:`HandEyeResult` with ``setup="eye-to-hand"``,
    ``flange_from_mounted = flange_from_marker``, ``base_from_fixed =
    base_from_tracker``, residuals over every recorded pose.
    """
    if rotation_fit not in ("mean", "paper"):
        raise ValueError(f"rotation_fit: expected 'mean' or 'paper', got {rotation_fit!r}")
    parts = {name: _segment(segments, name) for name in ("x", "y", "z", "rotation")}
    cols = [_axis_direction(*parts[n], n, max_orientation_change_deg, max_axis_angle_deg)
            for n in "xyz"]
    r_cb = orthonormalize(np.column_stack(cols))  # eq. 17–18
    check_rotation_spread(parts["rotation"][0], min_spread_deg, "trajectory segment 'rotation'",
                          "turn the flange about at least two different axes")
    b = np.concatenate([parts[n][0] for n in ("x", "y", "z", "rotation")])
    a = np.concatenate([parts[n][1] for n in ("x", "y", "z", "rotation")])
    r_bf = b[:, :3, :3]
    per_pose = np.einsum("nji,jk,nkl->nil", r_bf, r_cb.T, a[:, :3, :3])  # eq. 19
    if rotation_fit == "mean":
        r_fm = mean_rotation(per_pose)
    else:  # eq. 20–21: rows (r_c^i)ᵀ β_c = 1 for each column c, solved by least squares
        beta = [np.linalg.lstsq(per_pose[:, :, c], np.ones(len(per_pose)), rcond=None)[0]
                for c in range(3)]
        r_fm = orthonormalize(np.column_stack(beta))
    # eq. 23 over every pose: [R_cb R_bf^i | I] [t_fm; t_cb] = t_m^i − R_cb t_bf^i
    n = len(b)
    lhs = np.zeros((3 * n, 6))
    lhs[:, :3] = np.einsum("ij,njk->nik", r_cb, r_bf).reshape(3 * n, 3)
    lhs[:, 3:] = np.tile(np.eye(3), (n, 1))
    rhs = (a[:, :3, 3] - b[:, :3, 3] @ r_cb.T).reshape(3 * n)
    sol, *_ = np.linalg.lstsq(lhs, rhs, rcond=None)
    flange_from_marker = make_transform(r_fm, sol[:3])
    tracker_from_base = make_transform(r_cb, sol[3:])
    return _finish(b, a, flange_from_marker, invert(tracker_from_base), "eye-to-hand",
                   f"trajectory ({rotation_fit})", max_rotation_rms_deg, max_translation_rms_mm)


def split_trajectory(base_from_flange, tracker_from_marker, rotation_tol_deg: float = 0.5,
                     max_axis_angle_deg: float = 5.0, min_move_mm: float = 5.0) -> dict:
    """Split one recording into seed 004's segments: straight moves along x, y, z and rotations.

    A step between consecutive poses is a move along a base axis when the
    flange keeps its orientation (within ``rotation_tol_deg``) and its
    displacement lies within ``max_axis_angle_deg`` of that axis; consecutive
    steps along one axis form a move, kept when it spans ≥ 3 poses and
    ≥ ``min_move_mm`` (moves along the same axis are joined; the pose where
    one move ends and the next starts may belong to both). Every pose in no
    move belongs to the rotation segment. Returns the ``segments`` dict of
    :func:`hand_eye_trajectory`.
    """
    b, a = _check_pairs(base_from_flange, tracker_from_marker, 3, 0.0)
    labels = []
    for i in range(1, len(b)):
        d = b[i, :3, 3] - b[i - 1, :3, 3]
        turn = np.degrees(rotation_residuals(b[i:i + 1], b[i - 1])[0])
        label = None
        if turn <= rotation_tol_deg and np.linalg.norm(d) > 1e-3:
            axis = int(np.argmax(np.abs(d)))
            off = np.degrees(np.arccos(min(1.0, abs(d[axis]) / np.linalg.norm(d))))
            if off <= max_axis_angle_deg:
                label = axis
        labels.append(label)
    lines = {name: [] for name in _AXES}
    i = 0
    while i < len(labels):
        j = i
        while j + 1 < len(labels) and labels[j + 1] == labels[i]:
            j += 1
        if labels[i] is not None:
            run = np.arange(i, j + 2)  # steps i..j join poses i..j+1
            pos = b[run, :3, 3]
            if len(run) >= 3 and np.ptp(pos[:, labels[i]]) >= min_move_mm:
                lines["xyz"[labels[i]]].append(run)
        i = j + 1
    in_line = np.zeros(len(b), dtype=bool)
    segments = {}
    for name, found in lines.items():
        if not found:
            raise ValueError(f"robot poses: found no straight move along the base {name} axis at "
                             "a fixed flange orientation; seed 004's trajectory method needs "
                             "moves along x, y and z, then flange rotations")
        idx = np.unique(np.concatenate(found))
        in_line[idx] = True
        segments[name] = (b[idx], a[idx])
    rest = np.flatnonzero(~in_line)
    if len(rest) < 4:
        raise ValueError(f"robot poses: only {len(rest)} poses outside the straight moves; the "
                         "rotation segment needs at least 4")
    segments["rotation"] = (b[rest], a[rest])
    return segments
