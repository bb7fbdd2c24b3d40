"""Start transforms of rigid CPD (the multi-start of seed 003's vessel registration, §IV-B).

Robust start: both sets are centred, then rotations from the principal axes
(the four proper sign choices and the 24 rotations of the cube in that frame)
and the 24 cube rotations of the identity; :func:`fusion.cpd.rigid_cpd` runs
each on small random subsets and refines the start of highest
log-likelihood on the full sets.
"""

from __future__ import annotations

from itertools import permutations, product

import numpy as np

from calib import transforms as tf
from calib.registration import check_point_configuration

__all__ = ["initial_starts"]


def _cube_rotations() -> list[np.ndarray]:
    """The 24 proper rotations mapping the coordinate axes onto themselves."""
    out = []
    for perm in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            for i, j in enumerate(perm):
                m[i, j] = signs[i]
            if np.linalg.det(m) > 0:
                out.append(m)
    return out


def _principal_axes(points: np.ndarray) -> np.ndarray:
    cov = np.cov((points - points.mean(axis=0)).T)
    _, vec = np.linalg.eigh(cov)
    vec = vec[:, ::-1]
    if np.linalg.det(vec) < 0:
        vec[:, 2] *= -1
    return vec


def initial_starts(fixed, moving, kind: str = "robust") -> list[tuple[str, np.ndarray]]:
    """Named start transforms ``fixed_from_moving`` that centre the moving set on the fixed one.

    ``"centroid"``: centroids aligned, no rotation. ``"axes"``: plus the four
    proper principal-axis alignments. ``"robust"``: plus the 24 cube
    rotations in the principal-axes frame and the 23 other cube rotations of
    the identity (48 in all, duplicates dropped).
    """
    x = check_point_configuration(fixed, "fixed points")
    y = check_point_configuration(moving, "moving points")
    if kind not in ("centroid", "axes", "robust"):
        raise ValueError(f"starts: expected 'centroid', 'axes', 'robust' or a list of 4x4, "
                         f"got {kind!r}")
    cx, cy = x.mean(axis=0), y.mean(axis=0)
    ex, ey = _principal_axes(x), _principal_axes(y)
    rotations = [("centroid", np.eye(3))]
    if kind in ("axes", "robust"):
        for signs in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)):
            rotations.append((f"axes{''.join('+' if v > 0 else '-' for v in signs)}",
                              ex @ np.diag(signs) @ ey.T))
    if kind == "robust":
        cubes = _cube_rotations()
        for i, q in enumerate(cubes):
            rotations.append((f"axes·cube{i}", ex @ q @ ey.T))
        for i, q in enumerate(cubes):
            rotations.append((f"cube{i}", q))
    out: list[tuple[str, np.ndarray]] = []
    for name, rot in rotations:
        if any(tf.rotation_error(rot, o[:3, :3]) < 1e-6 for _, o in out):
            continue
        out.append((name, tf.make_transform(rot, cx - rot @ cy)))
    return out
