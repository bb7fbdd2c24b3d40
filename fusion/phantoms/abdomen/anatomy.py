"""Anatomy of the digital abdomen, as analytic shapes in the patient frame (LPS, mm).

Tissue labels; an elliptic body with fat and muscle layers and a spine; a
smooth liver (implicit function); portal and hepatic vessel trees grown
inside it (tapered segments, Murray's law at the branchings); two right ribs;
tumours placed inside the US field off the rib shadows; and the pose of the
volume probe on the right anterior wall. One seed gives one anatomy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from calib import transforms as tf
from fusion.breathing import BREATHING_PERIOD_S, breathing_displacement

LABELS: dict[str, int] = {
    "air": 0, "fat": 1, "muscle": 2, "soft_tissue": 3, "liver": 4,
    "portal_vein": 5, "hepatic_vein": 6, "tumour": 7, "bone": 8,
}
VESSEL_LABELS = (LABELS["portal_vein"], LABELS["hepatic_vein"])

# Body: skin ellipse semi-axes (x: left-right, y: anterior-posterior) and layer thicknesses.
BODY_SEMI_AXES = (165.0, 120.0)
FAT_MM = 14.0
MUSCLE_MM = 10.0
SPINE = ((0.0, 75.0), 18.0)
RIB_RADIUS_MM = 5.5


def _table(props: dict[str, float], dtype=np.float32) -> np.ndarray:
    """Per-label lookup table (indexed by :data:`LABELS` value) of a tissue property."""
    out = np.zeros(max(LABELS.values()) + 1, dtype=dtype)
    for name, value in props.items():
        out[LABELS[name]] = value
    return out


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
