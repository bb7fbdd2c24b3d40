"""A digital abdomen's 3D US cut to a field that sees part of the CT's vessels, with the truth.

The volume pipeline's version of the partial-overlap protocol of
:mod:`fusion.phantoms.vessel_pairs`: there the point sets are drawn
directly; here the US *volume* of a digital abdomen case
(:func:`fusion.phantoms.abdomen.make_abdomen_case`) is cut to a smaller box
so that the field holds a given fraction of the CT vessel tree, and both
volumes then go through a segmenter, so the missing branches and the
clutter are the segmenter's own. :func:`cut_field` finds the box by
bisection on its scale (the US volume's aspect, centred on the tumours so
that they stay in view, kept inside the volume); :func:`field_start` draws
a start ``us3d_from_ct`` from the truth as the point-set protocol does (a
rotation of at most ``max_deg`` about the field's centre and a shift of at
most ``max_mm``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import SimpleITK as sitk

from calib import transforms as tf
from fusion.phantoms.vessel_pairs import draw_start

__all__ = ["VesselField", "cut_field", "field_start"]


@dataclass
class VesselField:
    """A US volume cut from a case's 3D US, what it holds of the CT tree, and its landmarks."""

    us3d: sitk.Image            # the cut volume (same frame and spacing as the case's US)
    overlap: float              # share of the CT vessel surface points inside the field
    box_mm: np.ndarray          # (2, 3) low and high corner in the US frame
    landmarks_ct: np.ndarray    # (L, 3) tumour centroids inside the field, CT frame
    landmarks_us3d: np.ndarray  # (L, 3) the same, US frame
    us3d_from_ct: np.ndarray    # the truth

    @property
    def centre_mm(self) -> np.ndarray:
        return self.box_mm.mean(axis=0)


def _corners(image: sitk.Image) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    o, sp = np.array(image.GetOrigin()), np.array(image.GetSpacing())
    size = np.array(image.GetSize())
    if not np.allclose(np.array(image.GetDirection()).reshape(3, 3), np.eye(3)):
        raise ValueError("us3d: expected an axis-aligned volume (identity direction)")
    return o, o + sp * (size - 1), sp, size


def _inside(points: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    return np.all((points >= low) & (points <= high), axis=1)


def cut_field(case, overlap: float) -> VesselField:
    """``case``'s 3D US cut to a box holding ``overlap`` of the CT vessel surface points.

    ``case`` is an :class:`fusion.phantoms.abdomen.AbdomenCase`; the share is
    counted on the surface points of its CT vessel labels mapped by the
    truth. Raises ``ValueError`` when the whole US field holds less than
    ``overlap``.
    """
    from fusion.pointsets import surface_points

    overlap = float(overlap)
    if not 0.05 <= overlap <= 0.95:
        raise ValueError(f"overlap: expected a fraction in [0.05, 0.95], got {overlap!r}")
    lo, hi, sp, size = _corners(case.us3d)
    tree = tf.apply(case.us3d_from_ct, surface_points(case.ct_vessel_mask(), name="CT vessels"))
    centre = np.median(case.landmarks_us3d, axis=0)

    def box(scale: float) -> tuple[np.ndarray, np.ndarray]:
        half = 0.5 * (hi - lo) * scale
        c = np.clip(centre, lo + half, hi - half)
        return c - half, c + half

    def share(scale: float) -> float:
        return float(np.mean(_inside(tree, *box(scale))))

    if share(1.0) < overlap:
        raise ValueError(f"overlap: the whole US field holds {share(1.0):.0%} of the CT vessels, "
                         f"less than the {overlap:.0%} asked")
    s_lo, s_hi = 0.0, 1.0
    for _ in range(40):
        s = 0.5 * (s_lo + s_hi)
        s_lo, s_hi = (s, s_hi) if share(s) < overlap else (s_lo, s)
    a, b = box(s_hi)
    i0 = np.clip(np.floor((a - lo) / sp).astype(int), 0, size - 1)
    i1 = np.clip(np.ceil((b - lo) / sp).astype(int), 0, size - 1)
    cut = sitk.RegionOfInterest(case.us3d, [int(v) for v in i1 - i0 + 1], [int(v) for v in i0])
    a, b = lo + i0 * sp, lo + i1 * sp  # the voxels kept
    seen = _inside(case.landmarks_us3d, a, b)
    return VesselField(us3d=cut, overlap=float(np.mean(_inside(tree, a, b))),
                       box_mm=np.array([a, b]), landmarks_ct=case.landmarks_ct[seen],
                       landmarks_us3d=case.landmarks_us3d[seen],
                       us3d_from_ct=np.array(case.us3d_from_ct, float))


def field_start(field: VesselField, rng: np.random.Generator, max_deg: float = 20.0,
                max_mm: float = 20.0) -> tuple[np.ndarray, float, float]:
    """A start ``us3d_from_ct``: the truth moved about the field's centre; with its size.

    Returns the start, its rotation (degrees) and its shift (mm), drawn as
    :func:`fusion.phantoms.vessel_pairs.draw_start` draws them.
    """
    angle, shift, rot = draw_start(rng, max_deg, max_mm)
    c = field.centre_mm
    move = tf.make_transform(rot, c + shift - rot @ c)
    return move @ field.us3d_from_ct, float(np.degrees(angle)), float(np.linalg.norm(shift))
