"""Safety of a straight needle path on the CT: clearance to structures, tissue length, skin angle.

The clearance to each marked structure (vessels, bone, …) is read from its
Euclidean distance map (``scipy.ndimage.distance_transform_edt`` with the
voxel spacing, so in mm) sampled along the path by trilinear interpolation.
A path closer to a structure than the margin is refused with the distance
and the structure's name. Safer entries are searched among the skin voxels
around the planned entry and ranked by clearance, then by length.

A distance map over the whole CT takes seconds at clinical voxel size, so a
single path can have its maps computed in its neighbourhood only
(``structure_from_mask(mask, name, around=[entry, target], reach_mm=R)``):
on the voxels that interpolation along the path reads, every distance up to
``R`` equals the whole-volume map's value bit for bit (the map is computed
on that box grown by ``R`` plus a voxel diagonal, and the distance map is
1-Lipschitz), and a structure farther away than ``R`` is reported at ``R``
and flagged "at least" (:attr:`PathSafety.at_least`). A cropped map used on
a path outside its box is refused, never extrapolated. The body mask is
read only around the path and the entry in the same way.

Points are in the CT's physical space as SimpleITK reads it (LPS, mm).
"""

from __future__ import annotations

import math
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
    "skin_angle",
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
    """A marked structure: its name, the distance (mm) from it on the mask's grid, the grid.

    A cropped map (``structure_from_mask(..., around=...)``) covers the voxels
    from ``offset`` on, and is exact up to ``limit_mm`` on the voxels of
    ``exact`` (inclusive (x, y, z) index ranges on ``reference``'s grid).
    """

    name: str
    distance: np.ndarray  # (z, y, x) array, mm from the nearest voxel of the structure
    reference: sitk.Image  # geometry of the grid (the mask itself)
    offset: tuple[int, int, int] = (0, 0, 0)  # (x, y, z) index of distance[0, 0, 0]
    limit_mm: float = math.inf  # distances up to this are exact; larger ones are at least it
    exact: tuple[tuple[int, ...], tuple[int, ...]] | None = None  # None: the whole grid


def _voxel_box(image: sitk.Image, points, grow_mm: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(x, y, z) index range ``[lo, hi)`` that linear interpolation at (and between) ``points``
    reads, grown by ``grow_mm`` (plus one voxel) on each side, clipped to the image."""
    idx = physical_to_index(image, points)
    size = np.asarray(image.GetSize())
    grow = np.ceil(grow_mm / np.asarray(image.GetSpacing())) + 1 if grow_mm > 0 else 0
    lo = np.clip(np.floor(idx.min(axis=0)) - grow, 0, size - 1).astype(int)
    hi = np.clip(np.floor(idx.max(axis=0)) + 2 + grow, 1, size).astype(int)
    return lo, hi


def structure_from_mask(mask: sitk.Image, name: str, around=None,
                        reach_mm: float = math.inf) -> Structure:
    """Distance map (mm) of a binary mask; refuses an empty mask.

    Over the whole grid by default. With ``around`` (points, e.g. a path's
    entry and target) and a finite ``reach_mm``, only around the box those
    points span: there :func:`assess_path` gives every clearance up to
    ``reach_mm`` exactly as the whole-grid map does, and a larger one as
    ``reach_mm`` flagged "at least".
    """
    view = sitk.GetArrayViewFromImage(mask)
    if not view.any():
        raise ValueError(f"structure {name!r}: mask has no voxels")
    spacing = np.asarray(mask.GetSpacing())
    if around is None or math.isinf(reach_mm):
        distance = ndimage.distance_transform_edt(~(view > 0), sampling=spacing[::-1])
        return Structure(name, distance.astype(np.float32), mask)
    if not reach_mm >= 0:
        raise ValueError(f"reach: must be a non-negative distance in mm, got {reach_mm}")
    points = as_points(around, "around")
    outside = ~_inside(mask, points)
    if outside.any():
        raise ValueError(f"around: point {np.round(points[outside][0], 2).tolist()} lies "
                         f"outside the grid of structure {name!r}")
    size = np.asarray(mask.GetSize())
    exact_lo, exact_hi = _voxel_box(mask, points)
    # Interpolated values up to reach_mm read voxels within a voxel diagonal more (the map
    # is 1-Lipschitz); their nearest structure voxel lies within that distance again.
    lo, hi = _voxel_box(mask, points, reach_mm + float(np.linalg.norm(spacing)))
    arr = view[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]] > 0
    if arr.any():
        distance = ndimage.distance_transform_edt(~arr, sampling=spacing[::-1])
    else:  # nothing within reach: any value beyond it will do
        distance = np.full(arr.shape, 2.0 * reach_mm + 1.0)
    exact = (tuple(np.where(lo == 0, 0, exact_lo).tolist()),
             tuple(np.where(hi == size, size - 1, exact_hi - 1).tolist()))
    return Structure(name, distance.astype(np.float32), mask, tuple(lo.tolist()),
                     float(reach_mm), exact)


def _sample(structure: Structure, points: np.ndarray) -> np.ndarray:
    idx = physical_to_index(structure.reference, points)
    if structure.exact is not None:
        base = np.floor(idx)
        top = np.asarray(structure.reference.GetSize()) - 1
        lo, hi = (np.asarray(e) for e in structure.exact)
        if np.any(np.clip(base, 0, top) < lo) or np.any(np.clip(base + 1, 0, top) > hi):
            raise ValueError(f"structure {structure.name!r}: its distance map was cropped "
                             "around another path; build it around this one or over the "
                             "whole CT (structure_from_mask without around)")
    # (z, y, x) order for the numpy array; an integer offset keeps the weights bit-identical
    coords = (idx - np.asarray(structure.offset))[:, ::-1].T
    return ndimage.map_coordinates(structure.distance, coords, order=1, mode="nearest")


@dataclass(frozen=True)
class PathSafety:
    """Clearance (mm) to each structure along entry → target, and the path's geometry.

    A structure in :attr:`at_least` (beyond its cropped map's reach) has its
    reach as clearance and no closest point.
    """

    entry: np.ndarray
    target: np.ndarray
    length_mm: float
    clearance_mm: dict[str, float]
    closest_point: dict[str, np.ndarray]
    tissue_length_mm: float | None = None
    skin_angle_deg: float | None = None
    notes: list[str] = field(default_factory=list)
    clearance_limit_mm: dict[str, float] = field(default_factory=dict)  # cropped maps' reach

    @property
    def min_clearance(self) -> tuple[str, float]:
        """The structure the path comes closest to and that distance."""
        name = min(self.clearance_mm, key=self.clearance_mm.get)
        return name, self.clearance_mm[name]

    @property
    def at_least(self) -> list[str]:
        """Structures beyond their cropped map's reach: the clearance given is a lower bound."""
        return [name for name, limit in self.clearance_limit_mm.items()
                if self.clearance_mm[name] >= limit]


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
        if outside.any():  # (a cropped map's own box is checked when it is sampled)
            which = "entry" if outside[0] else "target"
            raise ValueError(f"{which}: point {np.round([p_e, p_t][int(not outside[0])], 2)}"
                             f" lies outside the CT grid of structure {s.name!r}")
    n = max(2, int(np.ceil(length / step_mm)) + 1)
    samples = p_e + np.linspace(0.0, 1.0, n)[:, None] * (p_t - p_e)
    clearance, closest, limits = {}, {}, {}
    for s in structures:
        d = _sample(s, samples)
        i = int(np.argmin(d))
        if math.isfinite(s.limit_mm):
            limits[s.name] = s.limit_mm
        if float(d[i]) >= s.limit_mm:  # beyond a cropped map's reach: at least the limit
            clearance[s.name] = s.limit_mm
            continue
        clearance[s.name] = float(d[i])
        closest[s.name] = samples[i]
    tissue = angle = None
    if body is not None:
        # Inside the body where the interpolated mask is at least one half: the skin at
        # the voxels' boundary, without a distance map of the whole body per path. Only
        # the voxels around the path are read; the integer offset keeps the weights exact.
        lo, hi = _voxel_box(body, np.vstack([p_e, p_t]))
        view = sitk.GetArrayViewFromImage(body)[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]]
        arr = (view > 0).astype(np.float32)
        coords = (physical_to_index(body, samples) - lo)[:, ::-1].T
        inside = ndimage.map_coordinates(arr, coords, order=1, mode="constant") >= 0.5
        tissue = float(inside.mean() * length)
        angle = skin_angle(body, p_e, (p_t - p_e) / length)
    return PathSafety(p_e, p_t, length, clearance, closest, tissue, angle,
                      clearance_limit_mm=limits)


def skin_angle(body: sitk.Image, entry, direction, crop_mm: float | None = 30.0) -> float:
    """Angle (degrees) between the needle and the skin's inward normal at the entry.

    The normal is the gradient of the body mask smoothed by a Gaussian of σ =
    2 × its largest voxel size. Only the box ``±crop_mm`` around the entry is
    smoothed (the recursive Gaussian's reach is a few σ); ``None`` smooths the
    whole mask, as before (seconds at clinical voxel size).
    """
    entry = as_points(entry, "entry")
    direction = as_points(direction, "direction")[0]
    if crop_mm is not None:
        lo, hi = _voxel_box(body, entry, crop_mm)
        body = body[int(lo[0]):int(hi[0]), int(lo[1]):int(hi[1]), int(lo[2]):int(hi[2])]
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
    if distance < margin_mm and name in safety.at_least:
        raise ValueError(f"structure {name!r}: its distance map reaches only {distance:g} mm "
                         f"from the path, less than the margin {margin_mm:g} mm")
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
    length (shorter first). The structures' maps must cover every candidate
    path: whole-grid ones (a map cropped around one path is refused).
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
