"""Analytic leg and femur of the digital femur, in the leg frame (LPS, mm).

Every quantity is a function of the height z: the shaft's elliptic section
(centre line inclined and bowed, radius narrowing to mid-shaft and widening
towards the condyles), the cortex, the skin line, fat and intermuscular
septa; and the closed triangle mesh of the bone (or canal) surface.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _fourier(rng: np.random.Generator, amplitude: float, length: float, terms: int = 3):
    """Random smooth 1D function on z: a few cosines with falling amplitude."""
    ks = np.arange(1, terms + 1)
    amps = amplitude * rng.normal(size=terms) / ks
    phases = rng.uniform(0, 2 * np.pi, size=terms)
    w = 2 * np.pi * ks / length

    def f(z, amps=amps, phases=phases, w=w):
        z = np.asarray(z, dtype=np.float64)
        return np.sum(amps * np.cos(np.multiply.outer(z, w) + phases), axis=-1)

    def df(z, amps=amps, phases=phases, w=w):
        z = np.asarray(z, dtype=np.float64)
        return np.sum(-amps * w * np.sin(np.multiply.outer(z, w) + phases), axis=-1)

    return f, df


@dataclass
class FemurAnatomy:
    """Analytic leg and femur: every quantity is a function of z (mm, leg frame)."""

    z_range: tuple[float, float]          # bone modelled between these heights
    x0: float
    tilt: float                           # dx/dz of the shaft (obliquity)
    bow_radius: float                     # anterior bow, mm
    z_mid: float
    skin_y0: float
    skin_slope: float
    depth_top: tuple[float, float]        # skin → bone top at proximal, distal end
    radius: tuple[float, float, float]    # proximal, mid-shaft, distal lateral semi-axis
    aspect: float                         # b / a
    cortex_mm: float
    fat_mm: float
    septa: list[dict] = field(default_factory=list)
    _wobble: dict = field(default_factory=dict, repr=False)

    # centre line and section --------------------------------------------------------------
    def _t(self, z):
        lo, hi = self.z_range
        return (np.asarray(z, dtype=np.float64) - lo) / (hi - lo)  # 0 distal … 1 proximal

    def skin_y(self, z):
        return self.skin_y0 + self.skin_slope * (np.asarray(z) - self.z_mid) \
            + self._wobble["skin"][0](z)

    def skin_dy(self, z):
        return self.skin_slope + self._wobble["skin"][1](z)

    def semi_axes(self, z):
        t = self._t(z)
        p, m, d = self.radius
        # narrowest near mid-shaft, widening fast towards the condyles (distal, t → 0)
        a = m + (p - m) * t ** 2 + (d - m) * np.exp(-t / 0.18) + self._wobble["radius"][0](z)
        return a, a * self.aspect

    def semi_axes_dz(self, z, h: float = 0.05):
        a1, b1 = self.semi_axes(np.asarray(z) + h)
        a0, b0 = self.semi_axes(np.asarray(z) - h)
        return (a1 - a0) / (2 * h), (b1 - b0) / (2 * h)

    def centre(self, z):
        z = np.asarray(z, dtype=np.float64)
        t = self._t(z)
        cx = self.x0 + self.tilt * (z - self.z_mid) + self._wobble["cx"][0](z)
        _, b = self.semi_axes(z)
        top = self.depth_top[1] + (self.depth_top[0] - self.depth_top[1]) * t
        bow = -((z - self.z_mid) ** 2) / (2 * self.bow_radius)  # vertex nearest the skin
        cy = self.skin_y(z) + top + b - bow + self._wobble["cy"][0](z)
        return cx, cy

    def centre_dz(self, z, h: float = 0.05):
        x1, y1 = self.centre(np.asarray(z) + h)
        x0, y0 = self.centre(np.asarray(z) - h)
        return (x1 - x0) / (2 * h), (y1 - y0) / (2 * h)


def _make_anatomy(rng: np.random.Generator, sweep_mm: float) -> FemurAnatomy:
    half = sweep_mm / 2 + 8.0
    anat = FemurAnatomy(
        z_range=(-half, half),
        x0=float(rng.uniform(-2.0, 2.0)),
        tilt=float(np.tan(np.radians(rng.uniform(1.5, 3.0))) * rng.choice([-1, 1])),
        bow_radius=float(rng.uniform(900.0, 1300.0)),
        z_mid=0.0,
        skin_y0=float(rng.uniform(-50.0, -45.0)),
        skin_slope=float(rng.uniform(0.02, 0.05)),
        depth_top=(float(rng.uniform(25.0, 29.0)), float(rng.uniform(18.0, 21.0))),
        radius=(float(rng.uniform(13.0, 14.5)), float(rng.uniform(11.0, 12.0)),
                float(rng.uniform(15.0, 17.0))),
        aspect=float(rng.uniform(0.9, 0.97)),
        cortex_mm=float(rng.uniform(4.0, 6.0)),
        fat_mm=float(rng.uniform(5.0, 8.0)),
    )
    length = 2 * half
    anat._wobble = {
        "skin": _fourier(rng, 0.8, length * 1.5),
        "radius": _fourier(rng, 0.3, length),
        "cx": _fourier(rng, 0.6, length * 1.2),
        "cy": _fourier(rng, 0.5, length * 1.2),
    }
    # intermuscular septa and fat septa: depth below skin d + A sin(kx·x + p) + B sin(kz·z + q)
    for kind, lo, hi, n in (("fat", 1.5, anat.fat_mm - 0.8, 2), ("muscle", anat.fat_mm + 3, 17, 3)):
        for _ in range(n):
            anat.septa.append({
                "kind": kind, "depth": float(rng.uniform(lo, hi)),
                "ax": float(rng.uniform(0.3, 1.5)), "kx": float(2 * np.pi / rng.uniform(25, 60)),
                "px": float(rng.uniform(0, 2 * np.pi)),
                "az": float(rng.uniform(0.5, 2.0)), "kz": float(2 * np.pi / rng.uniform(40, 120)),
                "pz": float(rng.uniform(0, 2 * np.pi)),
            })
    return anat


def femur_surface_mesh(anatomy: FemurAnatomy, z_lo: float, z_hi: float, dz: float = 0.5,
                       n_theta: int = 180, canal: bool = False):
    """Closed triangle mesh (pyvista PolyData) of the bone (or canal) surface between z_lo, z_hi."""
    import pyvista as pv

    zs = np.arange(z_lo, z_hi + 0.5 * dz, dz)
    theta = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)
    cx, cy = anatomy.centre(zs)
    a, b = anatomy.semi_axes(zs)
    if canal:
        a, b = a - anatomy.cortex_mm, b - anatomy.cortex_mm
    x = cx[:, None] + a[:, None] * np.cos(theta)[None]
    y = cy[:, None] + b[:, None] * np.sin(theta)[None]
    z = np.broadcast_to(zs[:, None], x.shape)
    pts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    nz, nt = x.shape
    faces = []
    idx = np.arange(nz * nt).reshape(nz, nt)
    i0 = idx[:-1, :]
    i1 = idx[1:, :]
    j0 = np.roll(i0, -1, axis=1)
    j1 = np.roll(i1, -1, axis=1)
    # outward normals: counter-clockwise in (x, y) seen from +z, z increasing
    tri1 = np.stack([i0, j0, j1], axis=-1).reshape(-1, 3)
    tri2 = np.stack([i0, j1, i1], axis=-1).reshape(-1, 3)
    faces = [tri1, tri2]
    # caps (fans around the centre points)
    centres = np.array([[cx[0], cy[0], zs[0]], [cx[-1], cy[-1], zs[-1]]])
    c0, c1 = nz * nt, nz * nt + 1
    ring0 = idx[0]
    ring1 = idx[-1]
    faces.append(np.stack([np.full(nt, c0), np.roll(ring0, -1), ring0], axis=-1))
    faces.append(np.stack([np.full(nt, c1), ring1, np.roll(ring1, -1)], axis=-1))
    tris = np.concatenate(faces)
    cells = np.hstack([np.full((len(tris), 1), 3), tris]).ravel()
    return pv.PolyData(np.vstack([pts, centres]), cells)
