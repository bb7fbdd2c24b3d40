"""2D US / 3D US pairs of the digital abdomen with a known ``us2d_from_us3d`` (seed 003 §V-B).

Seed 003 evaluates its 2D US – 3D US registration on 15 pairs of a 3D US
volume (460 × 375 × 128 voxels at 0.34 × 0.34 × 0.66 mm) and a 2D US image
(600 × 500 pixels at 0.25 mm) of an abdomen phantom scanned at different
poses, with the true transform known. This module makes such pairs from
:mod:`fusion.phantoms.abdomen`:

- the **3D US** is the phantom's volume at a reference breath-hold ``t``;
- the **2D US** is cut, at 0.25 mm, from a second acquisition of the same
  phantom one breathing period later (``t + T``): the liver is where it was
  (seed 003 eq. 7 is periodic) but every speckle is drawn anew, so the image
  shares anatomy (with the tissue's texture) and not noise with the volume. (Another breathing phase
  would move the liver while the phantom's body wall stays put, and no single
  rigid transform would be the truth.) The plane is a different probe pose
  each time: tilted by up to ``max_tilt`` about each axis and shifted within
  the volume;
- the 2D image keeps only a curvilinear **fan** (what a convex probe shows),
  cut to the part of the plane the second acquisition covers; pixels outside
  it are black and marked so in ``fan``.

Written here because the phantom makes volumes only; the slicing itself is
:func:`fusion.slicing.cut_slice`. :func:`make_synthetic_pair` is a much
smaller stand-in (smooth random tissue, no anatomy) for unit tests that
need a pair in well under a second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import SimpleITK as sitk

from calib import transforms as tf
from fusion import slicing
from fusion.phantoms import abdomen

__all__ = ["SlicePair", "probe_pose_params", "image_fan", "make_slice_pairs",
           "make_synthetic_pair"]

PAPER_IMAGE = {"shape": (500, 600), "spacing": 0.25}  # rows, cols; seed 003 §V-B
FAN_APEX_MM = 40.0  # apex of the convex fan above the image top (probe radius)
FAN_HALF_ANGLE = math.radians(35.0)


@dataclass
class SlicePair:
    """One 2D US image with the 3D US volume it is registered to, and the truth."""

    us3d: sitk.Image
    us2d: np.ndarray  # (rows, cols) uint8
    spacing: tuple[float, float]
    fan: np.ndarray  # (rows, cols) bool
    us2d_from_us3d: np.ndarray
    params: np.ndarray
    seed: int
    pose: int
    breath_holds_s: tuple[float, float]


def probe_pose_params(rng: np.random.Generator, volume: sitk.Image, image_width_mm: float,
                      max_tilt: float = 0.1, max_lateral_mm: float = 3.0,
                      max_elevation_mm: float = 15.0) -> np.ndarray:
    """``us2d_from_us3d`` parameters of a 2D probe on the 3D probe's face, tilted and shifted.

    The us3d frame of the phantom has its origin at the centre of the probe
    face (x lateral, y depth, z elevation); the 2D image's top centre is
    placed at ``(dx, 0, dz)`` there and the plane tilted by up to ``max_tilt``
    radians about each axis.
    """
    angles = rng.uniform(-max_tilt, max_tilt, 3)
    face = np.array([rng.uniform(-max_lateral_mm, max_lateral_mm), 0.0,
                     rng.uniform(-max_elevation_mm, max_elevation_mm)])
    r = tf.euler_to_rotation(*angles)
    top_centre = np.array([image_width_mm / 2.0, 0.0, 0.0])
    return np.concatenate([angles, top_centre - r @ face])


def image_fan(shape, spacing: float) -> np.ndarray:
    """The convex probe's fan on a (rows, cols) image of square pixels ``spacing`` mm."""
    rows, cols = shape
    apex_px = FAN_APEX_MM / spacing
    return slicing.fan_mask(shape, ((cols - 1) / 2.0, -apex_px),
                            (apex_px, apex_px + rows), FAN_HALF_ANGLE)


def make_slice_pairs(seed: int, poses: int = 3, size: str = "paper",
                     breath_hold_s: float = 0.0, image_shape=None, image_spacing=None,
                     max_tilt: float = 0.1, device="auto") -> list[SlicePair]:
    """``poses`` pairs sharing one reference volume of phantom ``seed`` at ``breath_hold_s``.

    ``size`` is the phantom's (``"paper"``: seed 003's 3D US grid; ``"small"``:
    half the voxels per axis, for tests); the image defaults to seed 003's
    600 × 500 pixels at 0.25 mm (at ``"small"``, 300 × 250 at 0.5 mm).
    """
    if not isinstance(poses, int | np.integer) or poses < 1:
        raise ValueError(f"poses: expected a positive integer, got {poses!r}")
    if size == "small":
        shape = (250, 300) if image_shape is None else tuple(image_shape)
        spacing = 0.5 if image_spacing is None else float(image_spacing)
    else:
        shape = PAPER_IMAGE["shape"] if image_shape is None else tuple(image_shape)
        spacing = PAPER_IMAGE["spacing"] if image_spacing is None else float(image_spacing)
    t_ref = float(breath_hold_s)
    t_img = t_ref + abdomen.BREATHING_PERIOD_S
    ref = abdomen.make_abdomen_case(int(seed), t_ref, size)
    src = abdomen.make_abdomen_case(int(seed), t_img, size)
    shift = np.linalg.norm(ref.displacement_mm - src.displacement_mm)
    if shift > 1e-6:
        raise ValueError(f"breath_hold_s: the liver moved {shift:.3g} mm between the two "
                         "acquisitions; the pair would have no rigid truth")
    source = slicing.volume_level(src.us3d, device)
    rng = np.random.default_rng([int(seed), 6, int(round(t_ref * 1000))])
    width = (shape[1] - 1) * spacing
    fan = image_fan(shape, spacing)
    pairs = []
    for k in range(int(poses)):
        params = probe_pose_params(rng, ref.us3d, width, max_tilt)
        values, inside = slicing.cut_slice(source, params, shape, spacing)
        mask = fan & inside
        pixels = np.where(mask, np.clip(np.rint(values), 0, 255), 0).astype(np.uint8)
        pairs.append(SlicePair(us3d=ref.us3d, us2d=pixels, spacing=(spacing, spacing),
                               fan=mask, us2d_from_us3d=tf.transform_from_euler(params),
                               params=params, seed=int(seed), pose=k,
                               breath_holds_s=(t_ref, t_img)))
    return pairs


def make_synthetic_pair(seed: int = 0, shape=(64, 64, 64), spacing=(1.0, 1.0, 1.0),
                        image_shape=(60, 80), image_spacing: float = 0.8,
                        noise: float = 8.0, max_tilt: float = 0.1) -> SlicePair:
    """A small volume of smooth random "tissue" and a 2D image of it with independent noise.

    The tissue is Gaussian-smoothed white noise (σ = 3 voxels) scaled to
    about 100 ± 40; the volume and the image each add their own smoothed
    noise of σ ``noise``. The volume's origin is its centre; the image plane
    passes near it, tilted by up to ``max_tilt``. Fan = every pixel inside
    the volume at the truth.
    """
    from scipy import ndimage

    rng = np.random.default_rng([int(seed), 61])
    nx, ny, nz = (int(n) for n in shape)
    tissue = ndimage.gaussian_filter(rng.standard_normal((nz, ny, nx)), 3.0)
    tissue = (100.0 + 40.0 * tissue / tissue.std()).astype(np.float32)

    def image_of(arr: np.ndarray) -> sitk.Image:
        img = sitk.GetImageFromArray(arr.astype(np.float32))
        img.SetSpacing([float(v) for v in spacing])
        img.SetOrigin([-(n - 1) / 2.0 * float(v) for n, v in zip(shape, spacing, strict=True)])
        return img

    def speckle(size) -> np.ndarray:
        return ndimage.gaussian_filter(rng.standard_normal(size), 0.7) * noise / 0.4

    volume = image_of(tissue + speckle(tissue.shape))
    rows, cols = (int(v) for v in image_shape)
    width, depth = (cols - 1) * image_spacing, (rows - 1) * image_spacing
    angles = rng.uniform(-max_tilt, max_tilt, 3)
    r = tf.euler_to_rotation(*angles)
    # The image centre lands near the volume centre (the us3d origin).
    centre_us3d = rng.uniform(-2.0, 2.0, 3)
    params = np.concatenate([angles, np.array([width / 2, depth / 2, 0.0]) - r @ centre_us3d])
    clean, inside = slicing.cut_slice(image_of(tissue), params, (rows, cols), image_spacing, "cpu")
    pixels = np.where(inside, clean + speckle((rows, cols)), 0.0).astype(np.float32)
    return SlicePair(us3d=volume, us2d=pixels, spacing=(image_spacing, image_spacing),
                     fan=inside, us2d_from_us3d=tf.transform_from_euler(params), params=params,
                     seed=int(seed), pose=0, breath_holds_s=(0.0, 0.0))
