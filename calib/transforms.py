"""Rigid transforms as 4×4 float64 homogeneous matrices.

Every calibration and registration in usnav passes transforms around as plain
``(4, 4)`` float64 numpy arrays named ``<to>_from_<from>``, so a chain reads
like the paper (seed 003, eq. 1): ``us2d_from_ct = us2d_from_us3d @
us3d_from_ct``.

Parameterisations:

- Euler ``(rx, ry, rz, tx, ty, tz)`` with ``R = Rz @ Rx @ Ry``: the order of
  ITK's ``Euler3DTransform`` (``ComputeZYX`` off) and of seed 003's ``para``.
- Rotation vectors: axis × angle, as in the UR pose ``[x, y, z, rx, ry, rz]``.
- Unit quaternions ``(x, y, z, w)``, scalar last as in OpenIGTLink, ROS and
  scipy; ``scalar_first=True`` gives ``(w, x, y, z)``.

Rotation-vector and quaternion arithmetic goes through
:class:`scipy.spatial.transform.Rotation`, imported inside those functions:
the Euler path (every registration) then loads no SciPy, whose import costs a
few hundred milliseconds of a command's start (issue 21). The Euler order is
written here because scipy's intrinsic/extrinsic sequences need care to match
ITK's, and a test checks the result against SimpleITK itself.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "as_points",
    "as_transform",
    "make_transform",
    "invert",
    "apply",
    "apply_vectors",
    "orthonormalize",
    "check_rigid",
    "is_rigid",
    "rotation_x",
    "rotation_y",
    "rotation_z",
    "euler_to_rotation",
    "rotation_to_euler",
    "transform_from_euler",
    "euler_from_transform",
    "transform_from_rotvec",
    "rotvec_from_transform",
    "transform_from_quaternion",
    "quaternion_from_transform",
    "rotation_error",
    "translation_error",
    "pose_error",
]


def as_points(points, name: str = "points") -> np.ndarray:
    """Return ``points`` as a float64 (N, 3) array, or raise naming the input."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == 3:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected an (N, 3) array of points, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or infinite coordinates")
    return arr


def as_transform(matrix, name: str = "transform") -> np.ndarray:
    """Return ``matrix`` as a finite float64 (4, 4) homogeneous matrix, or raise."""
    arr = np.asarray(matrix, dtype=np.float64)
    if arr.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4x4 matrix, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    if not np.allclose(arr[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError(f"{name}: last row is {arr[3].tolist()}, expected [0, 0, 0, 1]")
    return arr


def make_transform(rotation=None, translation=None) -> np.ndarray:
    """Build a 4×4 transform from a 3×3 rotation (default identity) and a translation."""
    out = np.eye(4)
    if rotation is not None:
        r = np.asarray(rotation, dtype=np.float64)
        if r.shape != (3, 3):
            raise ValueError(f"rotation: expected a 3x3 matrix, got shape {r.shape}")
        out[:3, :3] = r
    if translation is not None:
        t = np.asarray(translation, dtype=np.float64).reshape(-1)
        if t.shape != (3,):
            raise ValueError(f"translation: expected 3 values, got {t.shape[0]}")
        out[:3, 3] = t
    return out


def invert(transform) -> np.ndarray:
    """Inverse of a 4×4 transform.

    Rigid transforms use the exact ``[Rᵀ | −Rᵀt]``; anything else (a pixel→probe
    map with scale) falls back to a general matrix inverse.
    """
    m = as_transform(transform)
    if is_rigid(m):
        r = m[:3, :3]
        out = np.eye(4)
        out[:3, :3] = r.T
        out[:3, 3] = -r.T @ m[:3, 3]
        return out
    return np.linalg.inv(m)


def apply(transform, points) -> np.ndarray:
    """Map (N, 3) points (or one 3-vector) by a 4×4 transform; returns (N, 3)."""
    m = as_transform(transform)
    p = as_points(points)
    return p @ m[:3, :3].T + m[:3, 3]


def apply_vectors(transform, vectors) -> np.ndarray:
    """Map (N, 3) direction vectors (rotation/scale only, no translation)."""
    m = as_transform(transform)
    v = as_points(vectors, "vectors")
    return v @ m[:3, :3].T


def orthonormalize(rotation) -> np.ndarray:
    """Nearest rotation matrix (Frobenius norm) to a noisy 3×3, determinant forced to +1.

    Accepts a 3×3 or a 4×4 (then returns a 4×4 with the same translation).
    """
    m = np.asarray(rotation, dtype=np.float64)
    if m.shape == (4, 4):
        out = m.copy()
        out[:3, :3] = orthonormalize(m[:3, :3])
        out[3] = [0.0, 0.0, 0.0, 1.0]
        return out
    if m.shape != (3, 3):
        raise ValueError(f"rotation: expected a 3x3 or 4x4 matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("rotation: contains NaN or infinite values")
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    if d == 0:
        d = 1.0
    return u @ np.diag([1.0, 1.0, d]) @ vt


def is_rigid(transform, tol: float = 1e-6) -> bool:
    """True when the 3×3 block is a proper rotation (orthonormal, det +1) within ``tol``."""
    m = np.asarray(transform, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        return False
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        return False
    r = m[:3, :3]
    return bool(np.allclose(r.T @ r, np.eye(3), atol=tol) and np.linalg.det(r) > 0)


def check_rigid(transform, name: str = "transform", tol: float = 1e-4) -> np.ndarray:
    """Return ``transform`` as a float64 4×4 if it is rigid, else raise a ValueError.

    The message says how far from rigid the matrix is (largest deviation of
    ``RᵀR`` from identity, the determinant), so a user can tell a scaled
    pixel→probe matrix from a corrupted one.
    """
    m = as_transform(transform, name)
    r = m[:3, :3]
    dev = float(np.max(np.abs(r.T @ r - np.eye(3))))
    det = float(np.linalg.det(r))
    if dev > tol or det <= 0:
        raise ValueError(
            f"{name}: not a rigid transform (max |RᵀR − I| = {dev:.3g}, det R = {det:.4g}); "
            "expected a rotation and a translation"
        )
    return m


def rotation_x(angle: float) -> np.ndarray:
    """3×3 rotation about x by ``angle`` radians."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_y(angle: float) -> np.ndarray:
    """3×3 rotation about y by ``angle`` radians."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rotation_z(angle: float) -> np.ndarray:
    """3×3 rotation about z by ``angle`` radians."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_to_rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    """``R = Rz(rz) @ Rx(rx) @ Ry(ry)`` (ITK Euler3DTransform order), radians."""
    return rotation_z(rz) @ rotation_x(rx) @ rotation_y(ry)


def rotation_to_euler(rotation) -> tuple[float, float, float]:
    """Angles ``(rx, ry, rz)`` with ``R = Rz @ Rx @ Ry``; inverse of :func:`euler_to_rotation`.

    ``rx`` lies in [−π/2, π/2]. At the singularity (``|rx| = π/2``) ``rz`` is
    set to 0 and the whole remaining rotation goes to ``ry``, as ITK does.
    """
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape == (4, 4):
        r = r[:3, :3]
    if r.shape != (3, 3):
        raise ValueError(f"rotation: expected a 3x3 matrix, got shape {r.shape}")
    rx = float(np.arcsin(np.clip(r[2, 1], -1.0, 1.0)))
    c = np.cos(rx)
    if abs(c) > 1e-9:
        ry = float(np.arctan2(-r[2, 0], r[2, 2]))
        rz = float(np.arctan2(-r[0, 1], r[1, 1]))
    else:
        rz = 0.0
        ry = float(np.arctan2(r[0, 2], r[0, 0]))
    return rx, ry, rz


def transform_from_euler(params) -> np.ndarray:
    """4×4 from ``(rx, ry, rz, tx, ty, tz)`` (radians, millimetres), R = Rz·Rx·Ry."""
    p = np.asarray(params, dtype=np.float64).reshape(-1)
    if p.shape != (6,):
        raise ValueError(f"params: expected 6 values (rx, ry, rz, tx, ty, tz), got {p.shape[0]}")
    return make_transform(euler_to_rotation(p[0], p[1], p[2]), p[3:])


def euler_from_transform(transform) -> np.ndarray:
    """``(rx, ry, rz, tx, ty, tz)`` of a rigid 4×4; inverse of :func:`transform_from_euler`."""
    m = check_rigid(transform)
    return np.array([*rotation_to_euler(m[:3, :3]), *m[:3, 3]])


def transform_from_rotvec(pose) -> np.ndarray:
    """4×4 from a pose ``[x, y, z, rx, ry, rz]`` whose rotation is an axis-angle vector.

    Units are whatever the pose uses for ``x, y, z``; a UR controller's pose is
    in metres, so scale by 1000 for usnav's millimetres.
    """
    from scipy.spatial.transform import Rotation

    p = np.asarray(pose, dtype=np.float64).reshape(-1)
    if p.shape != (6,):
        raise ValueError(f"pose: expected 6 values [x, y, z, rx, ry, rz], got {p.shape[0]}")
    return make_transform(Rotation.from_rotvec(p[3:]).as_matrix(), p[:3])


def rotvec_from_transform(transform) -> np.ndarray:
    """Pose ``[x, y, z, rx, ry, rz]`` (rotation vector, angle in [0, π]) of a rigid 4×4."""
    from scipy.spatial.transform import Rotation

    m = check_rigid(transform)
    return np.concatenate([m[:3, 3], Rotation.from_matrix(m[:3, :3]).as_rotvec()])


def transform_from_quaternion(quaternion, translation=None, scalar_first: bool = False):
    """4×4 from a quaternion (normalised here) and an optional translation."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(quaternion, dtype=np.float64).reshape(-1)
    if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-12:
        raise ValueError(f"quaternion: expected 4 finite values, not all zero, got {q.tolist()}")
    rot = Rotation.from_quat(q, scalar_first=scalar_first)
    return make_transform(rot.as_matrix(), translation)


def quaternion_from_transform(transform, scalar_first: bool = False) -> np.ndarray:
    """Unit quaternion of a rigid 4×4's rotation, with a non-negative scalar part."""
    from scipy.spatial.transform import Rotation

    m = check_rigid(transform)
    q = Rotation.from_matrix(m[:3, :3]).as_quat(canonical=True, scalar_first=scalar_first)
    return q


def rotation_error(a, b) -> float:
    """Angle (radians) of the relative rotation ``R_a @ R_bᵀ``; 0 when equal."""
    from scipy.spatial.transform import Rotation

    ra = np.asarray(a, dtype=np.float64)[:3, :3]
    rb = np.asarray(b, dtype=np.float64)[:3, :3]
    rel = ra @ rb.T
    # arccos of the trace is ill-conditioned near 0; the axis-angle norm is not.
    return float(np.linalg.norm(Rotation.from_matrix(orthonormalize(rel)).as_rotvec()))


def translation_error(a, b) -> float:
    """Euclidean distance (same units as the translations) between the two origins."""
    ta = np.asarray(a, dtype=np.float64)[:3, 3]
    tb = np.asarray(b, dtype=np.float64)[:3, 3]
    return float(np.linalg.norm(ta - tb))


def pose_error(a, b) -> tuple[float, float]:
    """``(rotation_error, translation_error)`` between two transforms."""
    return rotation_error(a, b), translation_error(a, b)
