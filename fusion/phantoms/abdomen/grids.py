"""Voxel grids of the CT and US volumes, and the anatomy rasterised on them as label maps.

:data:`SIZES` sets the CT voxel size and the US grid; :func:`_label_volume`
paints the body, liver, tumours, vessels and ribs into a label volume
(z, y, x) on any grid, the liver and its contents seen through
``ct_from_grid`` (they move with breathing), the rest through
``patient_from_grid``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import SimpleITK as sitk

from calib import transforms as tf
from fusion.phantoms.abdomen.anatomy import (
    BODY_SEMI_AXES,
    FAT_MM,
    LABELS,
    MUSCLE_MM,
    SPINE,
    VESSEL_LABELS,
    _Anatomy,
)

SIZES = {
    # CT voxel size (mm) and US grid (x lateral, y depth, z elevation) with its spacing.
    "paper": {"ct_spacing": (0.78, 0.78, 1.25), "us_shape": (460, 375, 128),
              "us_spacing": (0.34, 0.34, 0.66)},
    "small": {"ct_spacing": (1.5, 1.5, 2.0), "us_shape": (230, 188, 64),
              "us_spacing": (0.68, 0.68, 1.32)},
}
CT_EXTENT = ((-175.0, 175.0), (-130.0, 130.0), (-100.0, 100.0))


@dataclass(frozen=True)
class _Grid:
    """An axis-aligned voxel grid: ``physical = origin + spacing * index`` (x, y, z)."""

    shape: tuple[int, int, int]  # (nx, ny, nz)
    spacing: tuple[float, float, float]
    origin: tuple[float, float, float]

    def axis(self, k: int, lo: int = 0, hi: int | None = None) -> np.ndarray:
        hi = self.shape[k] if hi is None else hi
        return (self.origin[k] + self.spacing[k] * np.arange(lo, hi)).astype(np.float32)

    def index_box(self, lo_mm, hi_mm) -> tuple[tuple[int, int], ...] | None:
        """Index ranges (per x, y, z; half-open) covering a physical box, or None if outside."""
        out = []
        for k in range(3):
            i0 = max(int(math.floor((lo_mm[k] - self.origin[k]) / self.spacing[k])), 0)
            i1 = min(int(math.ceil((hi_mm[k] - self.origin[k]) / self.spacing[k])) + 1,
                     self.shape[k])
            if i1 <= i0:
                return None
            out.append((i0, i1))
        return tuple(out)

    def image(self, array_zyx: np.ndarray) -> sitk.Image:
        img = sitk.GetImageFromArray(array_zyx)
        img.SetSpacing([float(s) for s in self.spacing])
        img.SetOrigin([float(o) for o in self.origin])
        return img


def _ct_grid(spacing) -> _Grid:
    shape = tuple(int(round((hi - lo) / s)) + 1 for (lo, hi), s in zip(CT_EXTENT, spacing,
                                                                        strict=True))
    return _Grid(shape, tuple(spacing), tuple(lo for lo, _ in CT_EXTENT))


def _us_grid(shape, spacing) -> _Grid:
    # us3d frame: x lateral, y depth from the probe face, z elevation; origin at the
    # centre of the probe face.
    origin = (-(shape[0] - 1) / 2 * spacing[0], 0.0, -(shape[2] - 1) / 2 * spacing[2])
    return _Grid(tuple(shape), tuple(spacing), origin)


# --------------------------------------------------------------------------- rasterising


def _paint_segments(labels: np.ndarray, grid: _Grid, segs: np.ndarray, values,
                    allowed: tuple[int, ...] | None = None) -> None:
    """Set ``labels`` (z, y, x) to ``values`` inside tapered segments given in the grid's frame.

    Each segment is evaluated only inside its own bounding box; a voxel is
    inside when its distance to the axis is below the radius interpolated at
    the closest axis point.
    """
    values = np.broadcast_to(np.asarray(values), (len(segs),))
    for seg, value in zip(segs, values, strict=True):
        a, b, ra, rb = seg[0:3], seg[3:6], seg[6], seg[7]
        rmax = max(ra, rb)
        box = grid.index_box(np.minimum(a, b) - rmax, np.maximum(a, b) + rmax)
        if box is None:
            continue
        (i0, i1), (j0, j1), (k0, k1) = box
        x = grid.axis(0, i0, i1)[None, None, :] - a[0]
        y = grid.axis(1, j0, j1)[None, :, None] - a[1]
        z = grid.axis(2, k0, k1)[:, None, None] - a[2]
        ab = (b - a).astype(np.float32)
        l2 = max(float(ab @ ab), 1e-12)
        u = np.clip((x * ab[0] + y * ab[1] + z * ab[2]) / l2, 0.0, 1.0)
        d2 = (x - u * ab[0]) ** 2 + (y - u * ab[1]) ** 2 + (z - u * ab[2]) ** 2
        r = ra + u * (rb - ra)
        inside = d2 < r * r
        view = labels[k0:k1, j0:j1, i0:i1]
        if allowed is not None:
            inside &= np.isin(view, allowed)
        view[inside] = value


def _paint_ellipsoids(labels: np.ndarray, grid: _Grid, centres: np.ndarray,
                      axes: np.ndarray, value: int, allowed: tuple[int, ...]) -> None:
    for c, a in zip(centres, axes, strict=True):
        ext = np.linalg.norm(a, axis=1)  # half-extent along each grid axis
        box = grid.index_box(c - ext, c + ext)
        if box is None:
            continue
        (i0, i1), (j0, j1), (k0, k1) = box
        x = grid.axis(0, i0, i1)[None, None, :] - c[0]
        y = grid.axis(1, j0, j1)[None, :, None] - c[1]
        z = grid.axis(2, k0, k1)[:, None, None] - c[2]
        inv = np.linalg.inv(a).astype(np.float32)  # maps offsets to unit-sphere coordinates
        q = sum((inv[i, 0] * x + inv[i, 1] * y + inv[i, 2] * z) ** 2 for i in range(3))
        view = labels[k0:k1, j0:j1, i0:i1]
        view[(q < 1.0) & np.isin(view, allowed)] = value


def _transform_segments(m: np.ndarray, segs: np.ndarray) -> np.ndarray:
    if len(segs) == 0:
        return segs
    return np.hstack([tf.apply(m, segs[:, :3]), tf.apply(m, segs[:, 3:6]), segs[:, 6:]])


def _label_volume(grid: _Grid, anatomy: _Anatomy, patient_from_grid: np.ndarray,
                  ct_from_grid: np.ndarray, slab: int = 16) -> np.ndarray:
    """Labels (z, y, x) of the anatomy on ``grid``; liver content seen through ``ct_from_grid``."""
    nx, ny, nz = grid.shape
    labels = np.zeros((nz, ny, nx), dtype=np.uint8)
    ax, ay = BODY_SEMI_AXES
    (sx, sy), sr = SPINE
    xs, ys = grid.axis(0)[None, None, :], grid.axis(1)[None, :, None]
    m = patient_from_grid.astype(np.float32)
    for k0 in range(0, nz, slab):
        zs = grid.axis(2, k0, min(k0 + slab, nz))[:, None, None]
        px = m[0, 0] * xs + m[0, 1] * ys + m[0, 2] * zs + m[0, 3]
        py = m[1, 0] * xs + m[1, 1] * ys + m[1, 2] * zs + m[1, 3]
        view = labels[k0:k0 + zs.shape[0]]

        def inside(da, px=px, py=py):
            return (px / (ax - da)) ** 2 + (py / (ay - da)) ** 2 < 1.0

        view[inside(0.0)] = LABELS["fat"]
        view[inside(FAT_MM)] = LABELS["muscle"]
        view[inside(FAT_MM + MUSCLE_MM)] = LABELS["soft_tissue"]
        view[(px - sx) ** 2 + (py - sy) ** 2 < sr * sr] = LABELS["bone"]
    # Liver, inside its bounding box only.
    lo, hi = anatomy.liver.bounding_box()
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    grid_corners = tf.apply(tf.invert(ct_from_grid), corners)
    box = grid.index_box(grid_corners.min(axis=0), grid_corners.max(axis=0))
    if box is not None:
        (i0, i1), (j0, j1), (k0_, k1_) = box
        c = ct_from_grid.astype(np.float32)
        xs, ys = grid.axis(0, i0, i1)[None, None, :], grid.axis(1, j0, j1)[None, :, None]
        for k0 in range(k0_, k1_, slab):
            k1 = min(k0 + slab, k1_)
            zs = grid.axis(2, k0, k1)[:, None, None]
            qx = c[0, 0] * xs + c[0, 1] * ys + c[0, 2] * zs + c[0, 3]
            qy = c[1, 0] * xs + c[1, 1] * ys + c[1, 2] * zs + c[1, 3]
            qz = c[2, 0] * xs + c[2, 1] * ys + c[2, 2] * zs + c[2, 3]
            view = labels[k0:k1, j0:j1, i0:i1]
            view[(anatomy.liver.value(qx, qy, qz) < 0) & (view == LABELS["soft_tissue"])] = \
                LABELS["liver"]
    grid_from_ct = tf.invert(ct_from_grid)
    centres = tf.apply(grid_from_ct, anatomy.tumour_centres)
    axes = np.einsum("ij,tjk->tik", grid_from_ct[:3, :3], anatomy.tumour_axes)
    _paint_ellipsoids(labels, grid, centres, axes, LABELS["tumour"], (LABELS["liver"],))
    _paint_segments(labels, grid, _transform_segments(grid_from_ct, anatomy.segments),
                    anatomy.segment_label, allowed=(LABELS["liver"], *VESSEL_LABELS))
    if len(anatomy.ribs):
        _paint_segments(labels, grid, _transform_segments(tf.invert(patient_from_grid),
                                                          anatomy.ribs), LABELS["bone"])
    return labels
