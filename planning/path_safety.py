"""Safety of a straight needle path on the CT: clearance to structures, tissue length, skin angle.

The clearance to each marked structure (vessels, bone, …) is read from its
Euclidean distance map (``scipy.ndimage.distance_transform_edt`` with the
voxel spacing, so in mm) sampled along the path by trilinear interpolation.
A path closer to a structure than the margin is refused with the distance
and the structure's name. Safer entries are searched among the skin voxels
around the planned entry and ranked by clearance, then by length.

Points are in the CT's physical space as SimpleITK reads it (LPS, mm).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from calib.transforms import as_points

__all__ = [
    "Structure",
    "PathSafety",
    "UnsafePathError",
    "physical_to_index",
    "index_to_physical",
    "structure_from_mask",
    "assess_path",
    "check_path",
    "suggest_entries",
]


class UnsafePathError(ValueError):
    """The path passes closer to a structure than the safety margin."""


def _geometry(image: sitk.Image):
    origin = np.asarray(image.GetOrigin(), dtype=np.float64)
    spacing = np.asarray(image.GetSpacing(), dtype=np.float64)
    direction = np.asarray(image.GetDirection(), dtype=np.float64).reshape(3, 3)
    return origin, spacing, direction


def physical_to_index(image: sitk.Image, points) -> np.ndarray:
    """Continuous (i, j, k) = (x, y, z) voxel indices of physical points, batched."""
    origin, spacing, direction = _geometry(image)
    p = as_points(points)
    return ((p - origin) @ direction) / spacing


def index_to_physical(image: sitk.Image, index) -> np.ndarray:
    """Physical points (mm) of continuous (i, j, k) voxel indices, batched."""
    origin, spacing, direction = _geometry(image)
    idx = np.asarray(index, dtype=np.float64).reshape(-1, 3)
    return origin + (idx * spacing) @ direction.T


@dataclass(frozen=True)
class Structure:
    """A marked structure: its name, the distance (mm) from it on the mask's grid, the grid."""

    name: str
    distance: np.ndarray  # (z, y, x) array, mm from the nearest voxel of the structure
    reference: sitk.Image  # geometry of the grid (a 1-voxel-deep copy is enough)


def structure_from_mask(mask: sitk.Image, name: str) -> Structure:
    """Distance map (mm) of a binary mask; refuses an empty mask."""
    arr = sitk.GetArrayViewFromImage(mask) > 0
    if not arr.any():
        raise ValueError(f"structure {name!r}: mask has no voxels")
    spacing = np.asarray(mask.GetSpacing())[::-1]
    distance = ndimage.distance_transform_edt(~arr, sampling=spacing)
    return Structure(name, distance.astype(np.float32), mask)


def _sample(structure: Structure, points: np.ndarray) -> np.ndarray:
    idx = physical_to_index(structure.reference, points)
    coords = idx[:, ::-1].T  # (z, y, x) order for the numpy array
    return ndimage.map_coordinates(structure.distance, coords, order=1, mode="nearest")


@dataclass(frozen=True)
class PathSafety:
    """Clearance (mm) to each structure along entry → target, and the path's geometry."""

    entry: np.ndarray
    target: np.ndarray
    length_mm: float
    clearance_mm: dict[str, float]
    closest_point: dict[str, np.ndarray]
    tissue_length_mm: float | None = None
    skin_angle_deg: float | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def min_clearance(self) -> tuple[str, float]:
        """The structure the path comes closest to and that distance."""
        name = min(self.clearance_mm, key=self.clearance_mm.get)
        return name, self.clearance_mm[name]


def _inside(image: sitk.Image, points: np.ndarray) -> np.ndarray:
    idx = physical_to_index(image, points)
    size = np.asarray(image.GetSize())
    return np.all((idx >= -0.5) & (idx <= size - 0.5), axis=1)


def assess_path(entry, target, structures: list[Structure], body: sitk.Image | None = None,
                step_mm: float = 0.25) -> PathSafety:
    """Clearance, tissue length and skin angle of the straight path entry → target."""
    p_e = as_points(entry, "entry")[0]
    p_t = as_points(target, "target")[0]
    length = float(np.linalg.norm(p_t - p_e))
    if length < 1e-6:
        raise ValueError("entry and target: they are the same point")
    if not structures:
        raise ValueError("structures: need at least one structure to measure clearance to")
    for s in structures:
        outside = ~_inside(s.reference, np.vstack([p_e, p_t]))
        if outside.any():
            which = "entry" if outside[0] else "target"
            raise ValueError(f"{which}: point {np.round([p_e, p_t][int(not outside[0])], 2)}"
                             f" lies outside the CT grid of structure {s.name!r}")
    n = max(2, int(np.ceil(length / step_mm)) + 1)
    samples = p_e + np.linspace(0.0, 1.0, n)[:, None] * (p_t - p_e)
    clearance, closest = {}, {}
    for s in structures:
        d = _sample(s, samples)
        i = int(np.argmin(d))
        clearance[s.name] = float(d[i])
        closest[s.name] = samples[i]
    tissue = angle = None
    if body is not None:
        # Inside the body where the interpolated mask is at least one half: the skin at
        # the voxels' boundary, without a distance map of the whole body per path.
        arr = (sitk.GetArrayViewFromImage(body) > 0).astype(np.float32)
        coords = physical_to_index(body, samples)[:, ::-1].T
        inside = ndimage.map_coordinates(arr, coords, order=1, mode="constant") >= 0.5
        tissue = float(inside.mean() * length)
        angle = _skin_angle(body, p_e, (p_t - p_e) / length)
    return PathSafety(p_e, p_t, length, clearance, closest, tissue, angle)


def _skin_angle(body: sitk.Image, entry: np.ndarray, direction: np.ndarray) -> float:
    """Angle (degrees) between the needle and the skin's inward normal at the entry."""
    smooth = sitk.SmoothingRecursiveGaussian(sitk.Cast(body > 0, sitk.sitkFloat32),
                                             float(2 * max(body.GetSpacing())))
    arr = sitk.GetArrayFromImage(smooth)
    spacing = np.asarray(body.GetSpacing())[::-1]
    grads = np.gradient(arr, *spacing)  # z, y, x derivatives (index axes)
    idx = physical_to_index(body, entry)[0][::-1]
    g_index = np.array([ndimage.map_coordinates(g, idx[:, None], order=1, mode="nearest")[0]
                        for g in grads])[::-1]  # back to (x, y, z) index axes
    _, _, direction_matrix = _geometry(body)
    normal = direction_matrix @ g_index  # points into the body (mask increases inward)
    norm = np.linalg.norm(normal)
    if norm < 1e-12:
        return float("nan")
    cos = float(np.clip(normal @ direction / norm, -1.0, 1.0))
    return float(np.degrees(np.arccos(cos)))


def check_path(safety: PathSafety, margin_mm: float) -> PathSafety:
    """Return ``safety`` if every clearance is at least ``margin_mm``, else raise naming why."""
    if margin_mm < 0:
        raise ValueError(f"margin: must be non-negative, got {margin_mm}")
    name, distance = safety.min_clearance
    if distance < margin_mm:
        where = np.round(safety.closest_point[name], 1).tolist()
        raise UnsafePathError(f"path passes {distance:.1f} mm from {name} at {where} "
                              f"(margin {margin_mm:g} mm)")
    return safety


def suggest_entries(target, planned_entry, structures: list[Structure], body: sitk.Image,
                    radius_mm: float = 30.0, count: int = 5, margin_mm: float = 5.0,
                    max_candidates: int = 400, seed: int = 0) -> list[PathSafety]:
    """Skin points within ``radius_mm`` of the planned entry, safest first.

    Candidates are the body mask's boundary voxels in that radius (a random
    subset of ``max_candidates`` when there are more); paths below the margin
    are dropped; the rest are ranked by clearance (larger first), then by
    length (shorter first).
    """
    p_entry = as_points(planned_entry, "planned entry")[0]
    arr = sitk.GetArrayViewFromImage(body) > 0
    if not arr.any():
        raise ValueError("body: mask has no voxels")
    skin = arr & ~ndimage.binary_erosion(arr)
    zyx = np.argwhere(skin)
    pts = index_to_physical(body, zyx[:, ::-1].astype(np.float64))
    near = np.linalg.norm(pts - p_entry, axis=1) <= radius_mm
    pts = pts[near]
    if len(pts) == 0:
        raise ValueError(f"planned entry: no skin voxel within {radius_mm:g} mm")
    if len(pts) > max_candidates:
        pts = pts[np.random.default_rng(seed).choice(len(pts), max_candidates, replace=False)]
    found = []
    for p in pts:
        s = assess_path(p, target, structures, step_mm=0.5)
        if s.min_clearance[1] >= margin_mm:
            found.append(s)
    found.sort(key=lambda s: (-s.min_clearance[1], s.length_mm))
    return found[:count]
