"""An independent generator of 2D US – 3D US pairs: a linear probe, rectangular images, no fan.

Issue 21 asks for slice-registration figures on data the method was not tuned
on. This simulator shares nothing with :mod:`fusion.phantoms.abdomen` or
:mod:`fusion.phantoms.slice_pairs` (nor with :mod:`fusion.slicing`, which the
registration itself uses): its tissue is a continuous function of the us3d
position, evaluated at the voxel centres for the 3D US and at the pixel
positions for the 2D image, each image with its own speckle and depth gain.

The tissue (:class:`Tissue`, mm):

- a background echogenicity, a log-normal random field drawn on a 3 mm
  lattice and read trilinearly (``scipy.ndimage.map_coordinates``);
- layers: a few tilted planes (fascia), bright ridges 0.5 mm wide;
- inclusions: ellipsoids 2–14 mm in radius, hypo- or hyperechoic, with a
  bright rim;
- vessels: straight tubes 1.2–3.5 mm in radius, anechoic, with a faint wall.

The images: envelope = tissue × depth gain × speckle, speckle the magnitude
of a complex Gaussian field smoothed by the probe's point spread (0.35 mm
laterally, 0.25 mm axially, 0.6 mm in elevation for the 3D probe), log
compressed to 0–255. The 3D US and the 2D image attenuate with different
depth gains (0.5 and 1 % of the amplitude per mm), so intensities do not match exactly.

The 2D probe is a linear array: a rectangular image, every pixel valid (no
fan); its top edge lies on the 3D probe's face (us3d y = 0) shifted in the
lateral and elevation directions and tilted by up to ``max_tilt``. Pixels
that fall outside the 3D US at the truth still carry tissue, as a real 2D
probe sees beyond the 3D sweep. :data:`GEOMETRIES` lists the three sizes the
suite runs (``usnav bench slice-registration --suite``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

__all__ = ["GEOMETRIES", "Tissue", "LinearProbePair", "make_tissue", "make_linear_probe_pairs"]

# volume size (x, y, z voxels) and spacing (mm); image (rows, cols) and pixel (mm)
GEOMETRIES = {
    "seed003": {"volume": (460, 375, 128), "voxel": (0.34, 0.34, 0.66),
                "image": (500, 600), "pixel": 0.25},
    "fine": {"volume": (256, 200, 96), "voxel": (0.34, 0.34, 0.66),
             "image": (616, 820), "pixel": 0.085},
    "coarse": {"volume": (160, 135, 64), "voxel": (1.0, 1.0, 1.0),
               "image": (250, 300), "pixel": 0.5},
    "tiny": {"volume": (64, 56, 32), "voxel": (1.0, 1.0, 1.0),  # for tests
             "image": (60, 70), "pixel": 0.8},
}
_LATTICE_MM = 3.0
_PSF_MM = {"lateral": 0.35, "axial": 0.25, "elevation": 0.6}
_GAIN_PER_MM = {"volume": 0.005, "image": 0.01}  # echo amplitude lost per mm of depth


@dataclass
class Tissue:
    """Echogenicity as a function of us3d position (mm); see the module docstring."""

    lattice: np.ndarray  # (nz, ny, nx) log echogenicity on the 3 mm lattice
    lattice_origin: np.ndarray  # (3,) x, y, z of lattice[0, 0, 0]
    layers: list  # (normal (3,), offset mm, brightness)
    inclusions: list  # (centre (3,), rotation (3, 3), radii (3,), interior factor)
    vessels: list  # (point (3,), direction (3,), radius, half length)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        idx = ((p - self.lattice_origin) / _LATTICE_MM)[:, ::-1].T  # (z, y, x) lattice index
        value = np.exp(ndimage.map_coordinates(self.lattice, idx, order=1, mode="nearest"))
        for normal, offset, bright in self.layers:
            d = p @ normal - offset
            value += bright * np.exp(-0.5 * (d / 0.5) ** 2)
        lo_all, hi_all = p.min(axis=0), p.max(axis=0)
        for centre, rot, radii, factor in self.inclusions:
            reach = radii.max() + 1.5
            if np.any(centre + reach < lo_all) or np.any(centre - reach > hi_all):
                continue
            near = np.all(np.abs(p - centre) <= reach, axis=1)
            if not near.any():
                continue
            q = (p[near] - centre) @ rot
            r = np.sqrt(np.sum((q / radii) ** 2, axis=1))
            d = (r - 1.0) * radii.mean()  # about the distance to the surface, mm
            v = value[near]
            v = np.where(r < 1.0, v * factor, v) + 2.0 * np.exp(-0.5 * (d / 0.4) ** 2)
            value[near] = v
        for point, direction, radius, half in self.vessels:
            a = p - point
            along = a @ direction
            radial = np.linalg.norm(a - along[:, None] * direction, axis=1)
            inside = (radial < radius) & (np.abs(along) < half)
            wall = np.exp(-0.5 * ((radial - radius) / 0.3) ** 2) * (np.abs(along) < half)
            value = np.where(inside, 0.05 * value, value) + 0.6 * wall
        return value


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    return q * np.sign(np.diag(r))


def make_tissue(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray) -> Tissue:
    """A random tissue filling the box ``lo``–``hi`` (mm) with a 20 mm margin."""
    lo, hi = np.asarray(lo, float) - 20.0, np.asarray(hi, float) + 20.0
    n = np.ceil((hi - lo) / _LATTICE_MM).astype(int) + 1
    field = ndimage.gaussian_filter(rng.standard_normal(n[::-1]), 1.5, mode="wrap")
    lattice = 0.45 * field / max(float(field.std()), 1e-12)
    extent = hi - lo
    layers = []
    for _ in range(3):
        normal = np.array([rng.uniform(-0.25, 0.25), 1.0, rng.uniform(-0.25, 0.25)])
        normal /= np.linalg.norm(normal)
        depth = rng.uniform(lo[1] + 25.0, lo[1] + 25.0 + 0.6 * (extent[1] - 40.0))
        layers.append((normal, float(depth * normal[1]), float(rng.uniform(0.8, 1.6))))
    n_inc = int(np.clip(np.prod(extent - 40.0) / 15000.0, 6, 30))
    inclusions = []
    for _ in range(n_inc):
        centre = rng.uniform(lo + 15.0, hi - 15.0)
        radii = rng.uniform(2.0, 14.0, 3)
        factor = float(rng.choice([0.15, 0.35, 2.5, 4.0]))
        inclusions.append((centre, _random_rotation(rng), radii, factor))
    vessels = []
    for _ in range(3):
        d = rng.standard_normal(3)
        d[1] *= 0.3  # mostly parallel to the skin
        vessels.append((rng.uniform(lo + 20.0, hi - 20.0), d / np.linalg.norm(d),
                        float(rng.uniform(1.2, 3.5)), float(0.5 * extent.max())))
    return Tissue(lattice, lo, layers, inclusions, vessels)


def _speckle(rng: np.random.Generator, shape, sigma_px) -> np.ndarray:
    """Fully developed speckle of unit mean: |smoothed complex Gaussian|, Rayleigh distributed."""
    re = ndimage.gaussian_filter(rng.standard_normal(shape).astype(np.float32), sigma_px)
    im = ndimage.gaussian_filter(rng.standard_normal(shape).astype(np.float32), sigma_px)
    mag = np.hypot(re, im)
    return mag / max(float(mag.mean()), 1e-12)


def _log_compress(envelope: np.ndarray) -> np.ndarray:
    """0–255 B-mode grey of an envelope of about unit mean (50 dB dynamic range)."""
    db = 20.0 * np.log10(np.maximum(envelope, 1e-6))
    return np.clip((db + 25.0) / 50.0 * 255.0, 0.0, 255.0)


@dataclass
class LinearProbePair:
    """A 3D US, a 2D US image of the same tissue and the true ``us2d_from_us3d``."""

    us3d: sitk.Image
    us2d: np.ndarray  # (rows, cols) uint8
    spacing: tuple[float, float]
    mask: np.ndarray  # (rows, cols) bool, all True: a linear probe has no fan
    params: np.ndarray  # (rx, ry, rz, tx, ty, tz), R = Rz·Rx·Ry
    us2d_from_us3d: np.ndarray
    geometry: str
    seed: int


def _rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = (math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry),
                              math.cos(rz), math.sin(rz))
    r_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    r_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    r_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return r_z @ r_x @ r_y


def _volume(tissue: Tissue, g: dict, dtype: str, rng: np.random.Generator) -> sitk.Image:
    """The 3D US of ``tissue`` at geometry ``g``, its probe face centred on the us3d origin."""
    size = np.array(g["volume"])
    voxel = np.array(g["voxel"], dtype=np.float64)
    origin = _volume_origin(g)
    xs = origin[0] + voxel[0] * np.arange(size[0])
    ys = origin[1] + voxel[1] * np.arange(size[1])
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    planes = []
    for k in range(size[2]):  # z plane by z plane
        pts = np.column_stack([xx.ravel(), yy.ravel(),
                               np.full(xx.size, origin[2] + voxel[2] * k)])
        planes.append(tissue(pts).reshape(xx.shape).astype(np.float32))
    echo = np.stack(planes)  # (z, y, x)
    psf = (_PSF_MM["elevation"] / voxel[2], _PSF_MM["axial"] / voxel[1],
           _PSF_MM["lateral"] / voxel[0])
    gain = np.exp(-_GAIN_PER_MM["volume"] * ys)[None, :, None]
    grey = _log_compress(echo * gain * _speckle(rng, echo.shape, psf))
    arr = np.rint(grey).astype(np.uint8) if dtype == "uint8" else grey.astype(np.float32)
    us3d = sitk.GetImageFromArray(arr)
    us3d.SetSpacing(voxel.tolist())
    us3d.SetOrigin(origin.tolist())
    return us3d


def _volume_origin(g: dict) -> np.ndarray:
    extent = (np.array(g["volume"]) - 1) * np.array(g["voxel"], dtype=np.float64)
    return np.array([-extent[0] / 2.0, 0.0, -extent[2] / 2.0])


def _image(tissue: Tissue, g: dict, rng: np.random.Generator, max_tilt: float
           ) -> tuple[np.ndarray, np.ndarray]:
    """A 2D linear-probe image of ``tissue`` at a random pose; returns (uint8 pixels, params)."""
    extent = (np.array(g["volume"]) - 1) * np.array(g["voxel"], dtype=np.float64)
    rows, cols = g["image"]
    px = float(g["pixel"])
    # the image's top centre sits on the 3D probe's face at (dx, 0, dz), tilted
    angles = rng.uniform(-max_tilt, max_tilt, 3)
    face = np.array([rng.uniform(-3.0, 3.0), 0.0, rng.uniform(-0.2, 0.2) * extent[2]])
    r = _rotation(*angles)
    t = np.array([(cols - 1) * px / 2.0, 0.0, 0.0]) - r @ face
    v, u = np.mgrid[0:rows, 0:cols]
    q = np.column_stack([u.ravel() * px, v.ravel() * px, np.zeros(u.size)])
    echo = tissue((q - t) @ r).reshape(rows, cols)  # at R⁻¹ (q − t)
    gain = np.exp(-_GAIN_PER_MM["image"] * v * px)
    speckle = _speckle(rng, (rows, cols), (_PSF_MM["axial"] / px, _PSF_MM["lateral"] / px))
    pixels = np.rint(_log_compress(echo * gain * speckle)).astype(np.uint8)
    return pixels, np.concatenate([angles, t])


def make_linear_probe_pairs(seed: int, geometry: str = "seed003", dtype: str = "uint8",
                            poses: int = 1, max_tilt: float = 0.1) -> list[LinearProbePair]:
    """``poses`` pairs sharing one 3D US of tissue ``seed`` at ``geometry`` (:data:`GEOMETRIES`).

    The volume is ``"uint8"`` or ``"float32"`` (the same grey levels, unrounded);
    each 2D image has its own pose and speckle.
    """
    if geometry not in GEOMETRIES:
        raise ValueError(f"geometry: expected one of {sorted(GEOMETRIES)}, got {geometry!r}")
    if dtype not in ("uint8", "float32"):
        raise ValueError(f"dtype: expected 'uint8' or 'float32', got {dtype!r}")
    if not isinstance(poses, int | np.integer) or poses < 1:
        raise ValueError(f"poses: expected a positive integer, got {poses!r}")
    g = GEOMETRIES[geometry]
    origin = _volume_origin(g)
    extent = (np.array(g["volume"]) - 1) * np.array(g["voxel"], dtype=np.float64)
    tissue = make_tissue(np.random.default_rng([int(seed), 77]), origin, origin + extent)
    rng = np.random.default_rng([int(seed), 78])
    us3d = _volume(tissue, g, dtype, rng)
    pairs = []
    for _ in range(int(poses)):
        pixels, params = _image(tissue, g, rng, max_tilt)
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = _rotation(*params[:3]), params[3:]
        pairs.append(LinearProbePair(us3d=us3d, us2d=pixels, spacing=(g["pixel"], g["pixel"]),
                                     mask=np.ones(pixels.shape, bool), params=params,
                                     us2d_from_us3d=m, geometry=geometry, seed=int(seed)))
    return pairs
