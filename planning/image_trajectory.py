"""A trajectory planned in the live 2D US image, mapped into the robot base (seed 004 eq. 1–5).

Seed 004 plans a biopsy in the ultrasound image itself: a target pixel
``p₀ = (u, v, 0)`` and a direction ``v₀ = (v_x, v_y, 0)`` in the image
(eq. 1, written as the 4 × 2 matrix ``Ψ = [[p₀, v₀], [1, 0]]``, a point and a
direction in homogeneous form). The chain of eq. 2,
``b_Ψ = b_from_c · c_from_p · p_from_i · i_Ψ``, takes it to the robot base,
with the camera located in the base through the flange and the end-effector
marker (eq. 3, ``b_from_c = b_from_f · f_from_m · m_from_c``). The guide
tube's centre line, from its end points ``P₁`` and ``P₂`` (eq. 4,
``Φ = [[P₂, (P₁ − P₂)/|P₁ − P₂|], [1, 0]]``), must coincide with it (eq. 5).

``p_from_i`` is a probe calibration with the pixel spacing in it (PLUS's
Image→Probe), so a mapped direction is renormalised: the spacing scales it.
The guide's position along the line and its roll about it are free in
eq. 5; :func:`pose_from_trajectory` fixes them as seed 003 does for its
needle (the frame of :func:`planning.needle_pose.needle_pose`, at a chosen
stand-off before the target), so both papers' plans drive the same arm code.
"""

from __future__ import annotations

import numpy as np

from calib.transforms import as_transform, check_rigid
from planning.needle_pose import NeedlePose, needle_pose

__all__ = [
    "image_trajectory",
    "map_trajectory",
    "base_from_camera",
    "guide_axis",
    "trajectory_misalignment",
    "pose_from_trajectory",
]


def _vector(values, n: int, name: str) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: expected {n} finite numbers, got {np.asarray(values).tolist()}")
    return v


def image_trajectory(target_px, direction) -> np.ndarray:
    """Eq. 1: the 4 × 2 ``Ψ`` of a target pixel ``(u, v)`` and an in-image direction."""
    p = _vector(target_px, 2, "target pixel")
    d = _vector(direction, 2, "direction")
    norm = np.linalg.norm(d)
    if norm < 1e-12:
        raise ValueError("direction: must not be zero")
    psi = np.zeros((4, 2))
    psi[:2, 0], psi[3, 0] = p, 1.0
    psi[:2, 1] = d / norm
    return psi


def _check_psi(psi, name: str = "trajectory") -> np.ndarray:
    m = np.asarray(psi, dtype=np.float64)
    if m.shape != (4, 2) or not np.all(np.isfinite(m)):
        raise ValueError(f"{name}: expected a finite 4x2 matrix [[point, direction], [1, 0]]")
    if abs(m[3, 0] - 1.0) > 1e-9 or abs(m[3, 1]) > 1e-9:
        raise ValueError(f"{name}: last row must be [1, 0] (a point and a direction)")
    if np.linalg.norm(m[:3, 1]) < 1e-12:
        raise ValueError(f"{name}: the direction is zero")
    return m


def map_trajectory(a_from_b, psi) -> np.ndarray:
    """Eq. 2: ``Ψ`` in frame ``a``; the direction renormalised (scaled image transforms)."""
    m = as_transform(a_from_b, "transform")
    out = m @ _check_psi(psi)
    norm = np.linalg.norm(out[:3, 1])
    if norm < 1e-12:
        raise ValueError("transform: maps the trajectory's direction to zero")
    out[:3, 1] /= norm
    return out


def base_from_camera(b_from_f, f_from_m, m_from_c) -> np.ndarray:
    """Eq. 3: the tracking camera in the robot base via the flange and the end-effector marker."""
    return (check_rigid(b_from_f, "b_from_f") @ check_rigid(f_from_m, "f_from_m (hand-eye)")
            @ check_rigid(m_from_c, "m_from_c"))


def guide_axis(p1, p2) -> np.ndarray:
    """Eq. 4: ``Φ`` of the guide tube's centre line from its end points ``P₁`` and ``P₂``."""
    a = _vector(p1, 3, "P1")
    b = _vector(p2, 3, "P2")
    length = np.linalg.norm(a - b)
    if length < 1e-9:
        raise ValueError("guide axis: P1 and P2 are the same point")
    phi = np.zeros((4, 2))
    phi[:3, 0], phi[3, 0] = b, 1.0
    phi[:3, 1] = (a - b) / length
    return phi


def trajectory_misalignment(phi, psi) -> tuple[float, float]:
    """How far eq. 5 is from holding: (angle between the lines in degrees, distance in mm).

    The distance is from ``Ψ``'s point (the target) to the guide's line, so a
    guide anywhere along the planned line counts as aligned, as eq. 5 means.
    """
    f = _check_psi(phi, "guide axis")
    p = _check_psi(psi, "trajectory")
    df = f[:3, 1] / np.linalg.norm(f[:3, 1])
    dp = p[:3, 1] / np.linalg.norm(p[:3, 1])
    angle = float(np.degrees(np.arccos(np.clip(df @ dp, -1.0, 1.0))))
    offset = p[:3, 0] - f[:3, 0]
    distance = float(np.linalg.norm(offset - (offset @ df) * df))
    return angle, distance


def pose_from_trajectory(psi_base, standoff_mm: float) -> NeedlePose:
    """Needle pose for ``Ψ`` in the base: the tip ``standoff_mm`` before the target, on the line.

    The trajectory's direction is the way the needle advances; the frame is
    :func:`planning.needle_pose.needle_pose`'s (Y back along the needle,
    X from eq. 11), and its ``depth`` is the stand-off.
    """
    p = _check_psi(psi_base, "trajectory")
    if not (np.isfinite(standoff_mm) and standoff_mm > 0):
        raise ValueError(f"standoff: must be a positive distance in mm, got {standoff_mm}")
    direction = p[:3, 1] / np.linalg.norm(p[:3, 1])
    target = p[:3, 0]
    return needle_pose(target - standoff_mm * direction, target)
