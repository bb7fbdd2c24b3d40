"""B-mode rendering of one slice of the digital femur.

Complex Gaussian scatterers scaled by tissue echogenicity (with a smooth 3D
muscle texture) and blurred by a Gaussian PSF (Rayleigh envelope), a specular
bone echo falling with the incidence angle, the acoustic shadow below the
bone, net depth attenuation, electronic noise and a linear 8-bit display; and
the noise-free image (the Rayleigh mean) on request.

Two styles (:data:`STYLES`): ``digital``, seed 002's images; ``fascia``, made
to look like the real L14 bone recording (``plus-bone-l14``): intermuscular
fascia lines as bright as the bone echo (more of them, in pieces a few
millimetres to centimetres long), a shadow that is grey
rather than black (60 % of the amplitude through, and the bone's inside
echoing like muscle: the recording's reverberation), and the frame
wider than the linear field with black columns beside it (the field is 57 %
of the width, as 467 of 820 columns there).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy import ndimage

from fusion.phantoms.femur.anatomy import FemurAnatomy

# B-mode model (envelope units: muscle has amplitude 1)
PSF_SIGMA_MM = (0.25, 0.12)      # lateral, axial
ECHO_SIGMA_MM = 0.3              # bone echo: Gaussian pulse envelope across the interface
ECHO_AMPLITUDE = 8.0             # bone echo relative to muscle: saturates the display
ECHO_ANGLE_POWER = 3.0
SHADOW_TRANSMISSION = 0.03
ATTENUATION_PER_MM = 0.01        # net amplitude fall-off after TGC
ELECTRONIC_NOISE = 0.04
DISPLAY_GAIN = 45.0              # grey level per envelope unit (muscle mean ≈ 40)
# rendering styles: septum/fascia echo gain, shadow transmission, field share of the frame width,
# extra intermuscular fascia lines
STYLES = {
    "digital": {"septum_gain": 1.0, "fascia_gain": 1.0, "shadow_transmission": SHADOW_TRANSMISSION,
                "cortex_gain": 1.0, "field_fraction": 1.0, "extra_septa": 0,
                "fascia_segments": False},
    "fascia": {"septum_gain": 5.0, "fascia_gain": 2.0, "shadow_transmission": 0.6,
               "cortex_gain": 2.5, "field_fraction": 0.57, "extra_septa": 3,
               "fascia_segments": True},
}
ECHOGENICITY = {"skin": 2.0, "fat": 0.35, "septum": 1.8, "fascia": 3.0, "muscle": 1.0,
                "cortex": 0.4}


def _gauss_kernel_sum_sq(sigma_px: float) -> float:
    if sigma_px < 0.3:
        return 1.0
    r = int(math.ceil(4 * sigma_px))
    x = np.arange(-r, r + 1)
    k = np.exp(-0.5 * (x / sigma_px) ** 2)
    k /= k.sum()
    return float((k ** 2).sum())


def _blur(img: np.ndarray, sx: float, sy: float) -> np.ndarray:
    if sx < 0.3 and sy < 0.3:
        return img
    return cv2.GaussianBlur(img, (0, 0), sigmaX=max(sx, 1e-3), sigmaY=max(sy, 1e-3),
                            borderType=cv2.BORDER_REFLECT)


class _Texture:
    """Smooth random 3D field (muscle fibre texture), sampled along the slices."""

    def __init__(self, rng: np.random.Generator, lo, hi, step: float = 0.4, corr_mm: float = 0.6):
        self.lo = np.asarray(lo, dtype=np.float64)
        self.step = step
        shape = tuple(int(np.ceil((h - l) / step)) + 2 for l, h in zip(lo, hi, strict=True))
        field_ = rng.standard_normal(shape[::-1], dtype=np.float32)  # (z, y, x)
        sig = corr_mm / step
        field_ = ndimage.gaussian_filter(field_, (sig * 3, sig, sig), mode="wrap")
        field_ /= field_.std() + 1e-12
        self.field = field_

    def sample(self, x, y, z) -> np.ndarray:
        coords = np.stack([(z - self.lo[2]) / self.step, (y - self.lo[1]) / self.step,
                           (x - self.lo[0]) / self.step])
        return ndimage.map_coordinates(self.field, coords, order=1, mode="nearest")


def _render_slice(anat: FemurAnatomy, texture: _Texture, leg_from_image: np.ndarray,
                  image_size, pixel_mm: float, rng: np.random.Generator,
                  want_clean: bool, style: dict | None = None
                  ) -> tuple[np.ndarray, np.ndarray | None]:
    style = STYLES["digital"] if style is None else style
    cols, rows = image_size
    # Pixel grid → leg coordinates: an affine map, (x, y, z) = A (u, v) + t
    a = leg_from_image
    # float32 relative to the slice centre keeps 1e-5 mm and halves the work
    uc, vc = (cols - 1) / 2.0, (rows - 1) / 2.0
    centre = a[:3, 0] * uc + a[:3, 1] * vc + a[:3, 3]
    u = np.arange(cols, dtype=np.float32) - np.float32(uc)
    v = np.arange(rows, dtype=np.float32) - np.float32(vc)
    f32 = np.float32
    zc = float(centre[2])
    x = f32(a[0, 0]) * u[None, :] + f32(a[0, 1]) * v[:, None] + f32(centre[0])
    y = f32(a[1, 0]) * u[None, :] + f32(a[1, 1]) * v[:, None] + f32(centre[1])
    dz = f32(a[2, 0]) * u[None, :] + f32(a[2, 1]) * v[:, None]
    z = dz + f32(zc)
    # z-dependent quantities to first order around the slice centre (tilts are < 1°)
    cx0, cy0 = anat.centre(zc)
    dcx, dcy = anat.centre_dz(zc)
    a0, b0 = anat.semi_axes(zc)
    da, db = anat.semi_axes_dz(zc)
    cx = f32(cx0) + f32(dcx) * dz
    cy = f32(cy0) + f32(dcy) * dz
    sa = f32(a0) + f32(da) * dz
    sb = f32(b0) + f32(db) * dz
    skin = f32(anat.skin_y(zc)) + f32(anat.skin_dy(zc)) * dz
    depth = y - skin                                   # mm below the skin (leg frame)
    ex = (x - cx) / sa
    ey = (y - cy) / sb
    rho = np.sqrt(ex * ex + ey * ey)
    r_eff = np.sqrt(sa * sb)
    sdist = (rho - 1.0) * r_eff                        # ≈ signed distance to the bone surface

    # Echogenicity of tissue
    amp = np.full((rows, cols), ECHOGENICITY["muscle"], dtype=np.float32)
    tex = texture.sample(x[::4, ::4], y[::4, ::4], z[::4, ::4]) if pixel_mm < 0.2 else \
        texture.sample(x, y, z)
    if tex.shape != amp.shape:
        tex = cv2.resize(tex.astype(np.float32), (cols, rows), interpolation=cv2.INTER_LINEAR)
    muscle = np.clip(1.0 + 0.45 * tex, 0.25, None)
    amp[:] = muscle
    fat = depth < anat.fat_mm
    amp[fat] = ECHOGENICITY["fat"] * np.clip(1.0 + 0.3 * tex[fat], 0.3, None)
    amp[depth < 1.2] = ECHOGENICITY["skin"]
    amp[depth < 0.0] = 0.0                             # gel / air above the skin
    near = np.abs(depth - anat.fat_mm) < 0.8
    amp[near] += style["fascia_gain"] * ECHOGENICITY["fascia"] * np.exp(
        -0.5 * ((depth[near] - anat.fat_mm) / 0.18) ** 2)
    step = max(1, int(round(1.0 / pixel_mm)))   # septa depths vary over centimetres
    xs, zs = x[::step, ::step], z[::step, ::step]
    for s in anat.septa:
        d = s["depth"] + s["ax"] * np.sin(s["kx"] * xs + s["px"]) + s["az"] * np.sin(
            s["kz"] * zs + s["pz"])
        if d.shape != amp.shape:
            d = cv2.resize(d.astype(np.float32), (cols, rows), interpolation=cv2.INTER_LINEAR)
        gain = style["septum_gain"]
        if style["fascia_segments"]:
            # short bright pieces rather than a line across the field (as in the recording):
            # on where a slow sinusoid along x and z is high
            on = np.clip(3.0 * (np.sin(2.7 * s["kx"] * xs + 3.0 * s["px"])
                                + 0.5 * np.sin(0.8 * s["kz"] * zs + s["pz"])), 0.0, 1.0)
            if on.shape != amp.shape:
                on = cv2.resize(on.astype(np.float32), (cols, rows),
                                interpolation=cv2.INTER_LINEAR)
            gain = gain * on
        near = np.abs(depth - d) < 0.6
        if style["fascia_segments"]:
            gain = gain[near]
        amp[near] += gain * ECHOGENICITY["septum"] * 0.7 * np.exp(
            -0.5 * ((depth[near] - d[near]) / 0.15) ** 2)
    inside = rho < 1.0
    amp[inside] = style["cortex_gain"] * ECHOGENICITY["cortex"]

    # Acoustic shadow: everything along a beam (column) below the first bone pixel
    below = np.maximum.accumulate(inside, axis=0)
    sx_px = PSF_SIGMA_MM[0] / pixel_mm
    sy_px = PSF_SIGMA_MM[1] / pixel_mm
    trans = 1.0 - (1.0 - style["shadow_transmission"]) * _blur(below.astype(np.float32), sx_px, 0.0)
    atten = np.exp(-ATTENUATION_PER_MM * np.clip(depth, 0, None)).astype(np.float32)
    amp = amp * trans * atten

    # Bone echo: specular, centred on the interface, falling with the incidence angle
    gx = ex / sa
    gy = ey / sb
    # only surface facing the probe (outward normal against the beam) reflects back to it
    cos_t = -(gy * f32(a[1, 1]) + gx * f32(a[0, 1])) / (np.sqrt(gx * gx + gy * gy)
                                                        * f32(pixel_mm) + f32(1e-12))
    cos_t = np.clip(cos_t, 0.0, 1.0)
    echo = np.zeros((rows, cols), dtype=np.float32)
    near = np.abs(sdist) < 4 * ECHO_SIGMA_MM
    echo[near] = ECHO_AMPLITUDE * cos_t[near] ** ECHO_ANGLE_POWER * np.exp(
        -0.5 * (sdist[near] / ECHO_SIGMA_MM) ** 2) * atten[near]

    # Speckle: complex Gaussian scatterers × echogenicity, blurred by the PSF
    norm = math.sqrt(_gauss_kernel_sum_sq(sx_px) * _gauss_kernel_sum_sq(sy_px))
    re = rng.standard_normal((rows, cols), dtype=np.float32)
    im = rng.standard_normal((rows, cols), dtype=np.float32)
    scale = amp / math.sqrt(2.0)
    cre = _blur(re * scale, sx_px, sy_px) / norm
    cim = _blur(im * scale, sx_px, sy_px) / norm
    phase = rng.uniform(0, 2 * np.pi, size=(rows, cols)).astype(np.float32)
    nre = rng.standard_normal((rows, cols), dtype=np.float32) * (ELECTRONIC_NOISE / math.sqrt(2))
    nim = rng.standard_normal((rows, cols), dtype=np.float32) * (ELECTRONIC_NOISE / math.sqrt(2))
    env = np.sqrt((cre + echo * np.cos(phase) + nre) ** 2 + (cim + echo * np.sin(phase) + nim)
                  ** 2)
    img = np.clip(np.rint(DISPLAY_GAIN * env), 0, 255).astype(np.uint8)
    clean = None
    if want_clean:
        power = _blur(amp * amp, sx_px / math.sqrt(2), sy_px / math.sqrt(2)) + echo * echo \
            + ELECTRONIC_NOISE ** 2
        clean = np.clip(DISPLAY_GAIN * np.sqrt(np.pi / 4.0 * power), 0, 255).astype(np.float32)
    return img, clean
