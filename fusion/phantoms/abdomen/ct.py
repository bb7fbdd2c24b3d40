"""CT of the digital abdomen: Hounsfield units per tissue (portal venous phase), PSF and noise."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from fusion.phantoms.abdomen.anatomy import _table

# Portal venous phase CT (HU).
CT_HU = {"air": -1000.0, "fat": -100.0, "muscle": 55.0, "soft_tissue": 40.0, "liver": 105.0,
         "portal_vein": 190.0, "hepatic_vein": 170.0, "tumour": 55.0, "bone": 700.0}
CT_NOISE_HU = 12.0
CT_PSF_MM = (0.5, 0.5, 0.7)


def _simulate_ct(labels: np.ndarray, spacing, rng: np.random.Generator) -> np.ndarray:
    hu = _table(CT_HU)[labels]
    sigma = [p / s for p, s in zip(CT_PSF_MM[::-1], spacing[::-1], strict=True)]
    ndimage.gaussian_filter(hu, sigma, output=hu, mode="nearest")
    hu += rng.standard_normal(hu.shape, dtype=np.float32) * CT_NOISE_HU
    return np.clip(np.rint(hu), -1024, 3071).astype(np.int16)
