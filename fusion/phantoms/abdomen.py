"""Digital abdomen phantom: a CT and a 3D ultrasound of one liver, with ``us3d_from_ct`` known.

Seed 003 (Lei et al., "Robotic needle insertion with 2D ultrasound – 3D CT
fusion guidance", §IV-B and §V) registers a 3D US volume of the liver to the
preoperative CT through the intrahepatic vessels and scores it by the
distance between tumour centroids (1.32 mm). No public data set has such a
pair with its true transform, so this module makes one from a seed:

- **Anatomy** as analytic shapes in the patient frame (LPS, mm): an elliptic
  body with skin/fat and muscle layers, a spine, optional ribs, a smooth liver
  (an ellipsoid tapered towards the left lobe with low-frequency bumps),
  portal and hepatic vessel trees grown inside it (tapered segments, radii
  1–8 mm, children by Murray's law ``r³ = r₁³ + r₂³``, C. D. Murray, PNAS 12,
  1926), and tumours (ellipsoids of 5–20 mm).
- **CT** at a clinical voxel size in Hounsfield units (portal venous phase:
  contrast-enhanced vessels, hypodense tumours), blurred by a small PSF and
  with Gaussian noise.
- **3D US** of a region of the liver as a volume probe on the right anterior
  wall sees it (seed 003 §V-B: 460 × 375 × 128 voxels of 0.34 × 0.34 × 0.66
  mm): circular complex Gaussian scatterers scaled by tissue echogenicity and
  convolved with an anisotropic Gaussian PSF, so the envelope is Rayleigh
  distributed (J. W. Goodman, *Speckle Phenomena in Optics*, 2007; R. F.
  Wagner et al., IEEE Trans. Sonics Ultrason. 30(3), 1983); specular echoes
  from the axial impedance gradient (bright boundaries); anechoic vessel
  lumens; a smooth echogenicity texture (a few %) fixed to the tissue (shared
  by every acquisition of the anatomy, while the speckle is drawn anew);
  frequency-dependent attenuation accumulated along each beam with a
  time-gain compensation that under-compensates (depth fall-off) and makes
  bone cast an acoustic shadow; log compression to 8 bits.
- **Breathing**: the liver and everything in it translates by seed 003 eq. 7,
  ``P(t) = a cos²(π t / T − π/2)`` with ``a = [15, 7.5, 10]`` mm and ``T = 4``
  s; the body wall, ribs and probe stay put. The CT is the reference breath
  hold ``t = 0``; the US is taken at ``breath_hold_s``, so ``us3d_from_ct =
  us3d_from_patient · Translation(P(t))``. The paper gives the amplitudes on
  its motion platform's axes; here the 15 mm is craniocaudal (inferior), the
  7.5 mm anteroposterior (anterior) and the 10 mm left–right (medial).

Everything is hand-written with numpy/scipy because no library simulates a
paired CT/US of the same anatomy with a known transform; the geometry is
rasterised per primitive inside its bounding box (tapered segments by
point-to-segment distance), so a paper-size case takes seconds.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from calib import transforms as tf
from calib.io import (
    atomic_path,
    atomic_write,
    write_itk_transform,
    write_markups,
    write_transforms_json,
)

__all__ = [
    "LABELS",
    "CT_HU",
    "BREATHING_AMPLITUDE_MM",
    "BREATHING_PERIOD_S",
    "SIZES",
    "AbdomenCase",
    "breathing_displacement",
    "make_abdomen_case",
    "write_abdomen_case",
]

LABELS: dict[str, int] = {
    "air": 0, "fat": 1, "muscle": 2, "soft_tissue": 3, "liver": 4,
    "portal_vein": 5, "hepatic_vein": 6, "tumour": 7, "bone": 8,
}
VESSEL_LABELS = (LABELS["portal_vein"], LABELS["hepatic_vein"])

# Portal venous phase CT (HU).
CT_HU = {"air": -1000.0, "fat": -100.0, "muscle": 55.0, "soft_tissue": 40.0, "liver": 105.0,
         "portal_vein": 190.0, "hepatic_vein": 170.0, "tumour": 55.0, "bone": 700.0}
CT_NOISE_HU = 12.0
CT_PSF_MM = (0.5, 0.5, 0.7)

# Ultrasound tissue properties: mean scatter amplitude (liver = 1), acoustic
# impedance (MRayl) and attenuation (dB / cm / MHz). Air under the flat probe
# face is taken as coupling gel: anechoic and lossless.
US_ECHO = {"air": 0.0, "fat": 0.4, "muscle": 0.6, "soft_tissue": 0.8, "liver": 1.0,
           "portal_vein": 0.0, "hepatic_vein": 0.0, "tumour": 1.0, "bone": 0.3}
US_IMPEDANCE = {"air": 1.50, "fat": 1.38, "muscle": 1.70, "soft_tissue": 1.62, "liver": 1.66,
                "portal_vein": 1.58, "hepatic_vein": 1.58, "tumour": 1.62, "bone": 7.80}
US_ATTENUATION = {"air": 0.0, "fat": 0.6, "muscle": 1.0, "soft_tissue": 0.6, "liver": 0.5,
                  "portal_vein": 0.18, "hepatic_vein": 0.18, "tumour": 0.7, "bone": 20.0}
US_FREQUENCY_MHZ = 3.5
US_TGC_DB_CM_MHZ = 0.4          # compensates less than the liver's 0.5: depth fall-off
US_PSF_MM = (0.7, 0.4, 1.2)     # Gaussian sigma: lateral, axial, elevation
US_SPECULAR_MM = 12.0           # specular amplitude per MRayl/mm of axial impedance gradient
US_NOISE = 0.02                 # electronic noise, relative to the liver's scatter amplitude
US_DYNAMIC_RANGE_DB = 55.0
US_REFERENCE = 12.0             # envelope that maps to 255

BREATHING_AMPLITUDE_MM = (15.0, 7.5, 10.0)  # seed 003 eq. 7
BREATHING_PERIOD_S = 4.0
# Unit directions (LPS) the three amplitudes act along: inferior, anterior, medial (left).
BREATHING_AXES_LPS = np.array([[0.0, 0.0, -1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])

# Body: skin ellipse semi-axes (x: left-right, y: anterior-posterior) and layer thicknesses.
BODY_SEMI_AXES = (165.0, 120.0)
FAT_MM = 14.0
MUSCLE_MM = 10.0
SPINE = ((0.0, 75.0), 18.0)
RIB_RADIUS_MM = 5.5

SIZES = {
    # CT voxel size (mm) and US grid (x lateral, y depth, z elevation) with its spacing.
    "paper": {"ct_spacing": (0.78, 0.78, 1.25), "us_shape": (460, 375, 128),
              "us_spacing": (0.34, 0.34, 0.66)},
    "small": {"ct_spacing": (1.5, 1.5, 2.0), "us_shape": (230, 188, 64),
              "us_spacing": (0.68, 0.68, 1.32)},
}
CT_EXTENT = ((-175.0, 175.0), (-130.0, 130.0), (-100.0, 100.0))


def breathing_displacement(t, amplitude=BREATHING_AMPLITUDE_MM,
                           period: float = BREATHING_PERIOD_S) -> np.ndarray:
    """Liver displacement (LPS, mm) at breath hold ``t`` seconds, seed 003 eq. 7.

    ``P(t) = a cos²(π t / T − π/2)`` = ``a sin²(π t / T)``: zero at ``t = 0``
    (the CT's breath hold), ``a`` at ``t = T/2``. The amplitudes act along
    :data:`BREATHING_AXES_LPS` (inferior, anterior, medial).
    """
    t = float(t)
    if not math.isfinite(t):
        raise ValueError(f"breath_hold_s: must be a finite number of seconds, got {t}")
    a = np.asarray(amplitude, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"amplitude: expected 3 finite values (mm), got {a.tolist()}")
    if not (period > 0 and math.isfinite(period)):
        raise ValueError(f"period: must be a positive number of seconds, got {period}")
    s = math.cos(math.pi * t / period - math.pi / 2.0) ** 2
    return s * (a @ BREATHING_AXES_LPS)


# --------------------------------------------------------------------------- grids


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


# --------------------------------------------------------------------------- anatomy


@dataclass
class _Liver:
    centre: np.ndarray
    semi_axes: np.ndarray
    rotation: np.ndarray  # patient_from_liver (3x3)
    bump_freq: np.ndarray  # (K, 3)
    bump_amp: np.ndarray
    bump_phase: np.ndarray
    mm_per_unit: float = 65.0  # converts the implicit value to an approximate distance

    def value(self, x, y, z):
        """Implicit function (< 0 inside) at broadcastable coordinate arrays (CT frame, mm)."""
        r = self.rotation
        dx, dy, dz = x - self.centre[0], y - self.centre[1], z - self.centre[2]
        u = (r[0, 0] * dx + r[1, 0] * dy + r[2, 0] * dz) / self.semi_axes[0]
        v = (r[0, 1] * dx + r[1, 1] * dy + r[2, 1] * dz) / self.semi_axes[1]
        w = (r[0, 2] * dx + r[1, 2] * dy + r[2, 2] * dz) / self.semi_axes[2]
        t = np.clip((u + 1.0) * 0.5, 0.0, 1.0)
        rho = np.sqrt(u * u + (v / (1.0 - 0.5 * t * t)) ** 2 + (w / (1.0 - 0.35 * t * t)) ** 2)
        bumps = 0.0
        for f, a, p in zip(self.bump_freq, self.bump_amp, self.bump_phase, strict=True):
            bumps = bumps + a * np.sin(f[0] * u + f[1] * v + f[2] * w + p)
        return rho - 1.0 - bumps

    def at(self, p) -> float:
        return float(self.value(p[0], p[1], p[2]))

    def normal(self, p, h: float = 0.5) -> np.ndarray:
        g = np.array([self.at(p + e) - self.at(p - e) for e in np.eye(3) * h])
        n = np.linalg.norm(g)
        return g / n if n > 0 else np.zeros(3)

    def bounding_box(self, margin: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
        ext = np.abs(self.rotation) @ (self.semi_axes * 1.15) + margin
        return self.centre - ext, self.centre + ext


@dataclass
class _Anatomy:
    liver: _Liver
    segments: np.ndarray      # (K, 8): a(3), b(3), ra, rb — CT frame, t = 0
    segment_label: np.ndarray  # (K,) LABELS value
    tumour_centres: np.ndarray  # (T, 3) CT frame
    tumour_axes: np.ndarray     # (T, 3, 3): columns are semi-axis vectors (mm)
    tumour_echo: np.ndarray     # (T,) US scatter amplitude
    ribs: np.ndarray            # (R, 8) static segments, patient frame
    us3d_from_patient: np.ndarray


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _perpendicular(d: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    v -= (v @ d) * d
    return _unit(v)


def _make_liver(rng: np.random.Generator) -> _Liver:
    centre = np.array([-55.0, -5.0, 10.0]) + rng.uniform(-4, 4, 3)
    semi = np.array([80.0, 62.0, 68.0]) * rng.uniform(0.95, 1.05, 3)
    angles = rng.uniform(-0.12, 0.12, 3)
    rot = tf.euler_to_rotation(*angles)
    k = 6
    freq = rng.normal(size=(k, 3))
    freq = freq / np.linalg.norm(freq, axis=1, keepdims=True) * rng.uniform(1.5, 3.0, (k, 1))
    return _Liver(centre, semi, rot, freq, rng.uniform(0.015, 0.04, k),
                  rng.uniform(0, 2 * np.pi, k))


def _point_segment_distance(p: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """Distances from points (P, 3) to segments (K, 8) minus the local radius: (P, K)."""
    a, b = segs[:, 0:3], segs[:, 3:6]
    ab = b - a
    l2 = np.maximum(np.sum(ab * ab, axis=1), 1e-12)
    ap = p[:, None, :] - a[None, :, :]
    u = np.clip(np.sum(ap * ab[None], axis=2) / l2, 0.0, 1.0)
    d = np.linalg.norm(ap - u[..., None] * ab[None], axis=2)
    return d - (segs[:, 6] + u * (segs[:, 7] - segs[:, 6]))


def _grow_tree(rng: np.random.Generator, liver: _Liver, root: np.ndarray, direction,
               radius: float, r_min: float = 1.0, max_segments: int = 4000) -> list[np.ndarray]:
    """Grow one vessel tree inside the liver; returns segment rows (a, b, ra, rb)."""
    segments: list[np.ndarray] = []
    stack = [(np.asarray(root, float), _unit(direction), float(radius), 0)]
    while stack and len(segments) < max_segments:
        p, d, r, depth = stack.pop()
        length = float(np.clip(r * rng.uniform(3.0, 6.0), 5.0, 30.0))
        n_steps = max(int(math.ceil(length / 4.0)), 1)
        step = length / n_steps
        r_end = 0.93 * r
        r_prev = r
        alive = True
        for k in range(n_steps):
            d = _unit(d + 0.12 * _perpendicular(d, rng))
            q = p + step * d
            margin = -(r_prev + 2.0) / liver.mm_per_unit
            tries = 0
            while liver.at(q) > margin and tries < 4:  # steer away from the liver surface
                d = _unit(d - 0.6 * liver.normal(q))
                q = p + step * d
                tries += 1
            if liver.at(q) > margin:
                alive = False
                break
            r_next = r + (r_end - r) * (k + 1) / n_steps
            segments.append(np.array([*p, *q, r_prev, r_next]))
            p, r_prev = q, r_next
        if not alive or depth >= 12:
            continue
        asym = rng.uniform(0.45, 1.0)
        r1 = r_end / (1.0 + asym**3) ** (1.0 / 3.0)  # Murray's law
        r2 = asym * r1
        n = _perpendicular(d, rng)
        th1 = np.radians(rng.uniform(15, 35))
        th2 = np.radians(rng.uniform(35, 65))
        for rc, dc in ((r1, math.cos(th1) * d + math.sin(th1) * n),
                       (r2, math.cos(th2) * d - math.sin(th2) * n)):
            if rc >= r_min:
                stack.append((p.copy(), _unit(dc), rc, depth + 1))
    return segments


def _liver_point(liver: _Liver, u) -> np.ndarray:
    return liver.centre + liver.rotation @ (liver.semi_axes * np.asarray(u, float))


def _make_vessels(rng: np.random.Generator, liver: _Liver) -> tuple[np.ndarray, np.ndarray]:
    rows, labels = [], []
    hilum = _liver_point(liver, (0.35, 0.25, -0.35))
    portal = _grow_tree(rng, liver, hilum, liver.centre - hilum + rng.normal(0, 5, 3),
                        rng.uniform(7.0, 8.0))
    rows += portal
    labels += [LABELS["portal_vein"]] * len(portal)
    ivc = _liver_point(liver, (0.3, 0.3, 0.55))
    for direction, radius in (((-1.0, -0.3, -0.5), 6.0), ((-0.3, -0.6, -0.7), 5.5),
                              ((0.6, -0.4, -0.5), 4.5)):
        d = liver.rotation @ _unit(direction) + rng.normal(0, 0.1, 3)
        tree = _grow_tree(rng, liver, ivc + rng.normal(0, 1.5, 3), d,
                          radius * rng.uniform(0.9, 1.1))
        rows += tree
        labels += [LABELS["hepatic_vein"]] * len(tree)
    return np.array(rows), np.array(labels, dtype=np.uint8)


def _probe_pose(rng: np.random.Generator, liver: _Liver) -> np.ndarray:
    """``us3d_from_patient`` of a probe on the right anterior skin, aimed into the liver."""
    ax, ay = BODY_SEMI_AXES
    phi = np.radians(rng.uniform(240.0, 252.0))
    skin = np.array([ax * math.cos(phi), ay * math.sin(phi), rng.uniform(5.0, 15.0)])
    # Press the probe a few mm into the skin, as a sonographer does.
    inward = _unit([-skin[0] / ax**2, -skin[1] / ay**2, 0.0])
    face = skin + 3.0 * inward
    beam = _unit(liver.centre + rng.uniform(-10, 10, 3) - face)
    lateral = _unit(np.cross(beam, [0.0, 0.0, 1.0]))
    roll = np.radians(rng.uniform(-15.0, 15.0))
    lateral = _unit(math.cos(roll) * lateral + math.sin(roll) * np.cross(beam, lateral))
    patient_from_us3d = tf.make_transform(np.column_stack([lateral, beam,
                                                           np.cross(lateral, beam)]), face)
    return tf.invert(patient_from_us3d)


def _make_ribs(rng: np.random.Generator, us3d_from_patient: np.ndarray,
               elevation_half: float) -> np.ndarray:
    """Two right ribs in the muscle layer; the lower one crosses the top of the US field."""
    ax, ay = BODY_SEMI_AXES
    rx, ry = ax - FAT_MM - MUSCLE_MM / 2, ay - FAT_MM - MUSCLE_MM / 2
    face = tf.invert(us3d_from_patient)[:3, 3]
    elev = tf.invert(us3d_from_patient)[:3, 2]
    phi0, phi1 = np.radians(110.0), np.radians(262.0)
    phi_probe = math.atan2(face[1] / ay, face[0] / ax) % (2 * np.pi)
    drop = 30.0  # ribs descend anteriorly
    z_cross = face[2] + np.sign(elev[2] or 1.0) * rng.uniform(0.35, 0.6) * elevation_half
    z_low = z_cross + drop * (phi_probe - phi0) / (phi1 - phi0)
    rows = []
    for z_k in (z_low, z_low + 35.0):
        phis = np.linspace(phi0, phi1, 25)
        pts = np.column_stack([rx * np.cos(phis), ry * np.sin(phis),
                               z_k - drop * (phis - phi0) / (phi1 - phi0)])
        for a, b in zip(pts[:-1], pts[1:], strict=True):
            rows.append([*a, *b, RIB_RADIUS_MM, RIB_RADIUS_MM])
    return np.array(rows)


def _ray_clear_of(p_us: np.ndarray, radius: float, ribs_us: np.ndarray) -> bool:
    """True if the beam line from the probe face down to ``p_us`` misses every rib."""
    if len(ribs_us) == 0:
        return True
    depths = np.linspace(0.0, p_us[1], max(int(p_us[1]), 2))
    ray = np.column_stack([np.full_like(depths, p_us[0]), depths, np.full_like(depths, p_us[2])])
    return bool(np.all(_point_segment_distance(ray, ribs_us) > radius + 1.0))


def _make_tumours(rng: np.random.Generator, liver: _Liver, segments: np.ndarray,
                  us3d_from_patient: np.ndarray, ribs: np.ndarray, us_extent: np.ndarray,
                  count: int = 6):
    """Tumours in the liver, inside the US field at every breath hold and off the rib shadows."""
    max_motion = float(np.linalg.norm(breathing_displacement(BREATHING_PERIOD_S / 2)))
    patient_from_us3d = tf.invert(us3d_from_patient)
    ribs_us = np.hstack([tf.apply(us3d_from_patient, ribs[:, :3]),
                         tf.apply(us3d_from_patient, ribs[:, 3:6]), ribs[:, 6:]]) \
        if len(ribs) else ribs
    centres, axes, echo = [], [], []
    for _ in range(5000):
        if len(centres) == count:
            break
        r = rng.uniform(2.5, 10.0)
        m = r + max_motion + 2.0
        lo = np.array([us_extent[0, 0] + m, 35.0, us_extent[2, 0] + m])
        hi = np.array([us_extent[0, 1] - m, us_extent[1, 1] - 15.0, us_extent[2, 1] - m])
        if np.any(hi <= lo):
            continue
        p_us = rng.uniform(lo, hi)
        p = tf.apply(patient_from_us3d, p_us)[0]
        if liver.at(p) > -(r + 4.0) / liver.mm_per_unit:
            continue
        if np.min(_point_segment_distance(p[None], segments)) < r + 1.5:
            continue
        if any(np.linalg.norm(p - c) < r + rc + 5.0 for c, rc in
               zip(centres, (np.linalg.norm(a, axis=0).max() for a in axes), strict=False)):
            continue
        visible = True
        for t in (0.0, 0.5, 1.0, 1.5, 2.0):
            q = tf.apply(us3d_from_patient, p + breathing_displacement(t))[0]
            visible &= _ray_clear_of(q, r * 1.15, ribs_us)
        if not visible:
            continue
        rot = tf.transform_from_rotvec([0, 0, 0, *rng.normal(0, 1, 3)])[:3, :3]
        centres.append(p)
        axes.append(rot * (r * rng.uniform(0.88, 1.12, 3)))
        echo.append(rng.choice([1.8, 0.5]))  # hyper- or hypoechoic lesion
    if len(centres) < count:
        raise ValueError(f"seed: could only place {len(centres)} of {count} tumours in the "
                         "liver inside the ultrasound field; try another seed")
    return np.array(centres), np.array(axes), np.array(echo)


def _make_anatomy(seed: int, ribs: bool, us_extent: np.ndarray, elevation_half: float,
                  n_tumours: int) -> _Anatomy:
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1]))
    liver = _make_liver(rng)
    segments, seg_labels = _make_vessels(rng, liver)
    us3d_from_patient = _probe_pose(rng, liver)
    rib_rows = _make_ribs(rng, us3d_from_patient, elevation_half) if ribs else np.zeros((0, 8))
    centres, axes, echo = _make_tumours(rng, liver, segments, us3d_from_patient, rib_rows,
                                        us_extent, n_tumours)
    return _Anatomy(liver, segments, seg_labels, centres, axes, echo, rib_rows,
                    us3d_from_patient)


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


# --------------------------------------------------------------------------- imaging


def _table(props: dict[str, float], dtype=np.float32) -> np.ndarray:
    out = np.zeros(max(LABELS.values()) + 1, dtype=dtype)
    for name, value in props.items():
        out[LABELS[name]] = value
    return out


def _simulate_ct(labels: np.ndarray, spacing, rng: np.random.Generator) -> np.ndarray:
    hu = _table(CT_HU)[labels]
    sigma = [p / s for p, s in zip(CT_PSF_MM[::-1], spacing[::-1], strict=True)]
    ndimage.gaussian_filter(hu, sigma, output=hu, mode="nearest")
    hu += rng.standard_normal(hu.shape, dtype=np.float32) * CT_NOISE_HU
    return np.clip(np.rint(hu), -1024, 3071).astype(np.int16)


def _gaussian_gain(sigma_vox: float) -> float:
    """RMS gain of a unit-sum Gaussian kernel on white noise, ``sqrt(Σ kᵢ²)``."""
    radius = int(4.0 * sigma_vox + 0.5)
    x = np.arange(-radius, radius + 1)
    k = np.exp(-0.5 * (x / sigma_vox) ** 2) if sigma_vox > 0 else np.ones(1)
    k /= k.sum()
    return float(np.sqrt(np.sum(k * k)))


TEXTURE_MODES = 96  # plane waves of the tissue echogenicity texture
TEXTURE_WAVELENGTH_MM = (6.0, 24.0)
TEXTURE_STD = 0.1  # std of the texture field: ±10 % of the echogenicity


def _texture_waves(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Wave vectors (M, 3) rad/mm and phases (M,) of one anatomy's tissue texture."""
    rng = np.random.default_rng([int(seed), 7])
    d = rng.standard_normal((TEXTURE_MODES, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    k = 2.0 * math.pi / rng.uniform(*TEXTURE_WAVELENGTH_MM, TEXTURE_MODES)
    return d * k[:, None], rng.uniform(0.0, 2.0 * math.pi, TEXTURE_MODES)


def _tissue_texture(seed: int, grid: _Grid, labels: np.ndarray, patient_from_grid: np.ndarray,
                    ct_from_grid: np.ndarray) -> np.ndarray:
    """Relative echogenicity texture (z, y, x) fixed to the tissue, not to the acquisition.

    A sum of :data:`TEXTURE_MODES` random plane waves (std
    :data:`TEXTURE_STD`, wavelengths :data:`TEXTURE_WAVELENGTH_MM`) in the
    patient frame, read where each voxel's tissue is: the liver and its
    contents through ``ct_from_grid`` (they move with breathing), everything
    else through ``patient_from_grid``. Two acquisitions of one anatomy share
    it wherever they image the same tissue, as real tissue heterogeneity is
    shared, while their speckle is drawn anew. Read on the 8× coarser grid and
    interpolated, the field's shortest waves are smoothed: across the liver
    the voxels' texture varies by about 6 %. (Drawn per acquisition, this
    smooth texture would be noise that survives every pyramid level and gives
    the 2D US – 3D US similarity optima away from the truth.)
    """
    waves, phases = _texture_waves(seed)
    coarse_shape = tuple(max(n // 8, 2) for n in labels.shape)  # (z, y, x)
    idx = [np.linspace(0.0, grid.shape[2 - a] - 1.0, coarse_shape[a]) for a in range(3)]
    zz, yy, xx = np.meshgrid(*idx, indexing="ij")
    ijk = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1)
    pts = np.asarray(grid.origin) + ijk * np.asarray(grid.spacing)  # grid mm (x, y, z)
    amplitude = TEXTURE_STD * math.sqrt(2.0 / TEXTURE_MODES)
    fields = []
    for m in (patient_from_grid, ct_from_grid):
        field = np.cos(tf.apply(m, pts) @ waves.T + phases[None]).sum(axis=1) * amplitude
        out = field.reshape(coarse_shape).astype(np.float32)
        for axis, (n, c) in enumerate(zip(labels.shape, coarse_shape, strict=True)):
            # Linear interpolation from c to n samples spanning the same extent.
            w = np.clip(1.0 - np.abs(np.linspace(0.0, c - 1.0, n)[:, None] - np.arange(c)[None]),
                        0.0, None).astype(np.float32)
            out = np.moveaxis(np.tensordot(w, out, axes=([1], [axis])), 0, axis)
        fields.append(out)
    liver = np.isin(labels, (LABELS["liver"], LABELS["tumour"], *VESSEL_LABELS))
    return np.where(liver, fields[1], fields[0])


def _simulate_us(labels: np.ndarray, grid: _Grid, tumour_echo_map: np.ndarray | None,
                 rng: np.random.Generator, texture: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """B-mode (uint8) and envelope (float32) of a label volume (z, y, x); beam along +y.

    ``texture``: relative echogenicity variation (z, y, x) fixed to the tissue
    (:func:`_tissue_texture`).
    """
    sx, sy, sz = grid.spacing
    echo = _table(US_ECHO)[labels]
    if tumour_echo_map is not None:
        echo = np.where(labels == LABELS["tumour"], tumour_echo_map, echo)
    echo *= 1.0 + texture

    sig = [US_PSF_MM[2] / sz, US_PSF_MM[1] / sy, US_PSF_MM[0] / sx]  # (z, y, x) voxels
    gain = np.prod([_gaussian_gain(s) for s in sig])
    re = rng.standard_normal(labels.shape, dtype=np.float32)
    re *= echo
    re *= np.float32(1.0 / (math.sqrt(2.0) * gain))
    im = rng.standard_normal(labels.shape, dtype=np.float32)
    im *= echo
    im *= np.float32(1.0 / (math.sqrt(2.0) * gain))
    del echo
    # Specular echoes where the impedance changes along the beam.
    z = _table(US_IMPEDANCE)[labels]
    ndimage.gaussian_filter(z, [0.0, 0.4 / sy, 0.4 / sx], output=z, mode="nearest")
    spec = np.abs(np.gradient(z, sy, axis=1)) * np.float32(US_SPECULAR_MM)
    del z
    re += spec
    del spec
    for axis, s in enumerate(sig):
        ndimage.gaussian_filter1d(re, s, axis=axis, output=re, mode="nearest")
        ndimage.gaussian_filter1d(im, s, axis=axis, output=im, mode="nearest")
    re += rng.standard_normal(labels.shape, dtype=np.float32) * np.float32(US_NOISE / 1.4142)
    im += rng.standard_normal(labels.shape, dtype=np.float32) * np.float32(US_NOISE / 1.4142)
    env = np.hypot(re, im)
    del re, im
    # Round-trip attenuation accumulated along each beam, then time-gain compensation.
    loss_db = _table(US_ATTENUATION)[labels] * np.float32(2.0 * US_FREQUENCY_MHZ * sy / 10.0)
    loss_db = np.cumsum(loss_db, axis=1, dtype=np.float32)
    depth_cm = (np.arange(labels.shape[1], dtype=np.float32) * sy / 10.0)[None, :, None]
    loss_db -= np.float32(2.0 * US_TGC_DB_CM_MHZ * US_FREQUENCY_MHZ) * depth_cm
    env *= np.power(np.float32(10.0), -loss_db / np.float32(20.0))
    del loss_db
    db = 20.0 * np.log10(np.maximum(env, 1e-12) / US_REFERENCE)
    bmode = np.clip((db + US_DYNAMIC_RANGE_DB) / US_DYNAMIC_RANGE_DB, 0.0, 1.0) * 255.0
    return np.rint(bmode).astype(np.uint8), env


# --------------------------------------------------------------------------- the case


@dataclass
class AbdomenCase:
    """One digital abdomen case: CT and 3D US images with their ground truth.

    ``ct`` (HU, int16) and ``us3d`` (8-bit B-mode) are SimpleITK images, each
    in its own physical frame (``ct``: patient LPS at breath hold 0;
    ``us3d``: x lateral, y depth, z elevation from the probe face centre).
    ``us3d_from_ct`` maps CT points of the liver and its contents to where
    they are in the US volume at ``breath_hold_s``. Landmarks are the tumour
    centroids in both frames (``landmarks_us3d = us3d_from_ct · landmarks_ct``).
    """

    seed: int
    breath_hold_s: float
    size: str
    ct: sitk.Image
    ct_labels: sitk.Image
    us3d: sitk.Image
    us3d_labels: sitk.Image
    us3d_from_ct: np.ndarray
    us3d_from_patient: np.ndarray
    displacement_mm: np.ndarray
    landmarks_ct: np.ndarray
    landmarks_us3d: np.ndarray
    landmark_names: list[str]
    tumour_radii_mm: np.ndarray
    vessel_segments_ct: np.ndarray
    us_envelope: np.ndarray | None = None
    seconds: float = 0.0

    def _mask(self, labels: sitk.Image, values) -> sitk.Image:
        arr = np.isin(sitk.GetArrayViewFromImage(labels), values).astype(np.uint8)
        img = sitk.GetImageFromArray(arr)
        img.CopyInformation(labels)
        return img

    def ct_vessel_mask(self) -> sitk.Image:
        return self._mask(self.ct_labels, VESSEL_LABELS)

    def us3d_vessel_mask(self) -> sitk.Image:
        return self._mask(self.us3d_labels, VESSEL_LABELS)

    def ct_liver_mask(self) -> sitk.Image:
        """Liver with everything inside it (vessels, tumours)."""
        return self._mask(self.ct_labels, (LABELS["liver"], LABELS["tumour"], *VESSEL_LABELS))

    def us3d_liver_mask(self) -> sitk.Image:
        return self._mask(self.us3d_labels, (LABELS["liver"], LABELS["tumour"], *VESSEL_LABELS))

    def truth_dict(self) -> dict:
        return {
            "seed": self.seed,
            "breath_hold_s": self.breath_hold_s,
            "size": self.size,
            "us3d_from_ct": self.us3d_from_ct.tolist(),
            "ct_from_us3d": tf.invert(self.us3d_from_ct).tolist(),
            "us3d_from_patient": self.us3d_from_patient.tolist(),
            "breathing": {"equation": "seed 003 eq. 7: P(t) = a cos^2(pi t / T - pi / 2)",
                          "amplitude_mm": list(BREATHING_AMPLITUDE_MM),
                          "period_s": BREATHING_PERIOD_S,
                          "axes_lps": BREATHING_AXES_LPS.tolist(),
                          "displacement_mm": self.displacement_mm.tolist()},
            "landmarks": [{"name": n, "ct": c.tolist(), "us3d": u.tolist(), "radius_mm": float(r)}
                          for n, c, u, r in zip(self.landmark_names, self.landmarks_ct,
                                                self.landmarks_us3d, self.tumour_radii_mm,
                                                strict=True)],
            "labels": LABELS,
            "ct_hu": CT_HU,
            "vessel_segments": int(len(self.vessel_segments_ct)),
        }


def _check_size(size: str) -> dict:
    if size not in SIZES:
        raise ValueError(f"size: expected one of {sorted(SIZES)}, got {size!r}")
    return SIZES[size]


def make_abdomen_case(seed: int = 3, breath_hold_s: float = 0.0, size: str = "small",
                      ribs: bool = True, n_tumours: int = 6,
                      keep_envelope: bool = False) -> AbdomenCase:
    """Simulate one case; the same ``seed`` gives the same anatomy at every size and breath hold.

    ``size="paper"`` uses a clinical CT voxel (0.78 × 0.78 × 1.25 mm) and
    seed 003's US volume (460 × 375 × 128 at 0.34 × 0.34 × 0.66 mm);
    ``"small"`` keeps the same fields of view at coarser voxels for tests.
    ``keep_envelope`` keeps the US envelope before log compression (float32).
    """
    start = time.perf_counter()
    if not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    params = _check_size(size)
    if not (isinstance(n_tumours, int | np.integer) and 1 <= n_tumours <= 12):
        raise ValueError(f"n_tumours: expected 1 to 12, got {n_tumours!r}")
    d = breathing_displacement(breath_hold_s)
    us_grid = _us_grid(params["us_shape"], params["us_spacing"])
    ext = np.array([[us_grid.origin[k], us_grid.origin[k] + us_grid.spacing[k] *
                     (us_grid.shape[k] - 1)] for k in range(3)])
    anatomy = _make_anatomy(int(seed), ribs, ext, ext[2, 1], int(n_tumours))
    us3d_from_ct = anatomy.us3d_from_patient @ tf.make_transform(translation=d)

    noise = np.random.SeedSequence([int(seed), 2, int(round(float(breath_hold_s) * 1000))])
    ct_rng, us_rng = (np.random.default_rng(s) for s in noise.spawn(2))
    ct_grid = _ct_grid(params["ct_spacing"])
    ct_labels = _label_volume(ct_grid, anatomy, np.eye(4), np.eye(4))
    ct = _simulate_ct(ct_labels, ct_grid.spacing, ct_rng)

    patient_from_us = tf.invert(anatomy.us3d_from_patient)
    us_labels = _label_volume(us_grid, anatomy, patient_from_us, tf.invert(us3d_from_ct))
    tumour_map = _tumour_echo_map(us_labels, us_grid, anatomy, us3d_from_ct)
    texture = _tissue_texture(int(seed), us_grid, us_labels, patient_from_us,
                              tf.invert(us3d_from_ct))
    bmode, env = _simulate_us(us_labels, us_grid, tumour_map, us_rng, texture)

    landmarks_ct = anatomy.tumour_centres.copy()
    return AbdomenCase(
        seed=int(seed), breath_hold_s=float(breath_hold_s), size=size,
        ct=ct_grid.image(ct), ct_labels=ct_grid.image(ct_labels),
        us3d=us_grid.image(bmode), us3d_labels=us_grid.image(us_labels),
        us3d_from_ct=us3d_from_ct, us3d_from_patient=anatomy.us3d_from_patient,
        displacement_mm=d, landmarks_ct=landmarks_ct,
        landmarks_us3d=tf.apply(us3d_from_ct, landmarks_ct),
        landmark_names=[f"tumour_{i + 1}" for i in range(len(landmarks_ct))],
        tumour_radii_mm=np.linalg.norm(anatomy.tumour_axes, axis=1).mean(axis=1),
        vessel_segments_ct=anatomy.segments,
        us_envelope=env if keep_envelope else None,
        seconds=time.perf_counter() - start,
    )


def _tumour_echo_map(labels, grid: _Grid, anatomy: _Anatomy, us3d_from_ct) -> np.ndarray | None:
    """Per-voxel echogenicity of each tumour (tumours differ: hyper- or hypoechoic)."""
    mask = labels == LABELS["tumour"]
    if not mask.any():
        return None
    kk, jj, ii = np.nonzero(mask)
    pts = np.column_stack([grid.origin[0] + grid.spacing[0] * ii,
                           grid.origin[1] + grid.spacing[1] * jj,
                           grid.origin[2] + grid.spacing[2] * kk])
    centres = tf.apply(us3d_from_ct, anatomy.tumour_centres)
    nearest = np.argmin(((pts[:, None, :] - centres[None]) ** 2).sum(axis=2), axis=1)
    out = np.zeros(labels.shape, dtype=np.float32)
    out[kk, jj, ii] = anatomy.tumour_echo[nearest]
    return out


def _write_image(path: Path, image: sitk.Image) -> None:
    with atomic_path(path) as tmp:
        sitk.WriteImage(image, str(tmp), True)


def write_abdomen_case(case: AbdomenCase, out_dir) -> dict[str, Path]:
    """Write a case's volumes (NRRD, LPS), masks, truth transform and landmarks into ``out_dir``.

    Files: ``ct.nrrd`` (HU), ``ct_labels.nrrd``, ``ct_vessels.nrrd``,
    ``ct_liver.nrrd``, ``us3d.nrrd`` (B-mode), ``us3d_labels.nrrd``,
    ``us3d_vessels.nrrd``, ``us3d_from_ct.json`` and ``.tfm`` (the truth, as
    :mod:`calib.io.transform_files` writes it), ``landmarks_ct.mrk.json`` and
    ``landmarks_us3d.mrk.json`` (tumour centroids, Slicer point lists), and
    ``case.json`` with everything else. Each file is written atomically.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "ct": out / "ct.nrrd", "ct_labels": out / "ct_labels.nrrd",
        "ct_vessels": out / "ct_vessels.nrrd", "ct_liver": out / "ct_liver.nrrd",
        "us3d": out / "us3d.nrrd", "us3d_labels": out / "us3d_labels.nrrd",
        "us3d_vessels": out / "us3d_vessels.nrrd",
        "us3d_from_ct_json": out / "us3d_from_ct.json",
        "us3d_from_ct_tfm": out / "us3d_from_ct.tfm",
        "landmarks_ct": out / "landmarks_ct.mrk.json",
        "landmarks_us3d": out / "landmarks_us3d.mrk.json", "case": out / "case.json",
    }
    for key, image in (("ct", case.ct), ("ct_labels", case.ct_labels),
                       ("ct_vessels", case.ct_vessel_mask()), ("ct_liver", case.ct_liver_mask()),
                       ("us3d", case.us3d), ("us3d_labels", case.us3d_labels),
                       ("us3d_vessels", case.us3d_vessel_mask())):
        _write_image(files[key], image)
    meta = {"seed": case.seed, "breath_hold_s": case.breath_hold_s,
            "displacement_mm": case.displacement_mm.tolist(), "source": "usnav phantom abdomen"}
    write_transforms_json(files["us3d_from_ct_json"], {"us3d_from_ct": case.us3d_from_ct}, meta)
    write_itk_transform(files["us3d_from_ct_tfm"], case.us3d_from_ct, rigid=True)
    write_markups(files["landmarks_ct"], case.landmarks_ct, case.landmark_names, name="tumours")
    write_markups(files["landmarks_us3d"], case.landmarks_us3d, case.landmark_names,
                  name="tumours")
    doc = case.truth_dict()
    doc["files"] = {k: v.name for k, v in files.items()}
    doc["seconds_to_simulate"] = case.seconds
    with atomic_write(files["case"]) as f:
        f.write(json.dumps(doc, indent=2) + "\n")
    return files
