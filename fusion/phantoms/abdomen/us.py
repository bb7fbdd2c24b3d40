"""3D ultrasound B-mode of the digital abdomen, simulated from a label volume.

Circular complex Gaussian scatterers scaled by tissue echogenicity and by a
smooth texture fixed to the tissue, convolved with an anisotropic Gaussian
PSF (Rayleigh envelope); specular echoes from the axial impedance gradient;
electronic noise; round-trip attenuation along each beam with a time-gain
compensation that under-compensates; log compression to 8 bits.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from calib import transforms as tf
from fusion.phantoms.abdomen.anatomy import LABELS, VESSEL_LABELS, _Anatomy, _table
from fusion.phantoms.abdomen.grids import _Grid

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
