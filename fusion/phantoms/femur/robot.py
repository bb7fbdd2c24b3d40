"""Robot chain and poses of the digital femur sweep (seed 002 eq. 1–2).

``world_from_probe = T0 · T1 · T2 · T3`` with the pixel map ``P``; the fixed
robot transforms drawn from a seed, and a smooth zero-mean sway of the leg.
"""

from __future__ import annotations

import numpy as np

from calib import transforms as tf


def calibration_chain(world_from_base, base_from_ee, ee_from_support, support_from_probe,
                      probe_from_image=None) -> np.ndarray:
    """Seed 002 eq. 2, ``T_cal = T0 · T1 · T2 · T3 · P``: pixel (or probe) → world.

    ``base_from_ee`` may be (N, 4, 4) (one robot pose per frame, eq. 1's
    forward kinematics); the fixed transforms are 4×4. Without
    ``probe_from_image`` the result is ``world_from_probe``.
    """
    t0 = tf.as_transform(world_from_base, "world_from_base")
    t2 = tf.as_transform(ee_from_support, "ee_from_support")
    t3 = tf.as_transform(support_from_probe, "support_from_probe")
    t1 = np.asarray(base_from_ee, dtype=np.float64)
    if t1.shape[-2:] != (4, 4) or t1.ndim not in (2, 3):
        raise ValueError(f"base_from_ee: expected (4, 4) or (N, 4, 4), got {t1.shape}")
    out = t0 @ t1 @ t2 @ t3
    if probe_from_image is not None:
        out = out @ tf.as_transform(probe_from_image, "probe_from_image")
    return out


def _rot(rx: float, ry: float, rz: float) -> np.ndarray:
    return tf.rotation_z(rz) @ tf.rotation_x(rx) @ tf.rotation_y(ry)


def _probe_from_image(image_size, pixel_mm: float) -> np.ndarray:
    """Pixel (u, v) → probe mm: x lateral from the array centre, y depth, z elevation."""
    cols, _ = image_size
    m = np.eye(4)
    m[0, 0] = m[1, 1] = m[2, 2] = pixel_mm
    m[0, 3] = -pixel_mm * (cols - 1) / 2.0
    return m


def _robot_fixed(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """T0 (world ← base), T2 (end effector ← support), T3 (support ← probe)."""
    t0 = tf.make_transform(_rot(0.0, 0.0, np.radians(rng.uniform(-180, 180))),
                           rng.uniform([-600, -200, -300], [-400, 200, -100]))
    t2 = tf.make_transform(_rot(*np.radians(rng.uniform(-5, 5, 3))), rng.uniform(-20, 20, 3)
                           + np.array([0.0, 0.0, 80.0]))
    t3 = tf.make_transform(_rot(*np.radians(rng.uniform(-3, 3, 3))), rng.uniform(-10, 10, 3)
                           + np.array([0.0, 0.0, 60.0]))
    return {"world_from_base": t0, "ee_from_support": t2, "support_from_probe": t3}


def _smooth_sway(rng: np.random.Generator, n: int, rms: float, periods) -> np.ndarray:
    """Zero-mean sway over n slices: a few sinusoids with periods (slices) in ``periods``."""
    k = np.arange(n)
    out = np.zeros(n)
    for _ in range(4):
        period = rng.uniform(*periods)
        out += rng.normal() * np.sin(2 * np.pi * k / period + rng.uniform(0, 2 * np.pi))
    out -= out.mean()
    s = out.std()
    return out * (rms / s) if s > 0 else out
