"""Local (patch) NCC, a structure-based similarity for the 2D US – 3D US search (issue 21).

Global NCC and SSD compare intensities over the whole fan, so a gain that
changes with depth, or a volume compounded from frames of another gain,
biases them. Local NCC (e.g. Cachier & Pennec 2000; used for US–US by
Wachinger & Navab, MedIA 2012) standardises each small patch on its own: it
scores how well the structure inside every patch matches, whatever its
brightness and contrast. Here a patch is 3 × 3 samples, two pixels of the
level apart (a 5-pixel footprint), around each chosen fan pixel; the cost is
``1 − mean(NCC_patch)`` over the patches wholly inside the volume whose
image patch is not flat. ``slicing.slice_costs`` has SSD and global NCC;
this module adds the patch form on the same batched trilinear samples, and
the residual the Levenberg–Marquardt steps use (each patch standardised, so
the sum of squares is ``2·9·n(1 − mean NCC)``). No library samples patches
of many oblique slices in one batch, hence written here.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from fusion import slicing

__all__ = ["PATCH", "STEP_PIXELS", "patch_indices", "lncc_costs", "standardise_patches"]

PATCH = 9  # samples per patch (3 × 3)
STEP_PIXELS = 2  # between a patch's samples, in pixels of its level
_FLAT = 1e-6  # a patch of smaller variance is flat: it says nothing about structure


def patch_indices(mask: np.ndarray, n_patches: int | None, rng: np.random.Generator
                  ) -> np.ndarray:
    """(n, 9) flat indices of 3 × 3 patches (step 2 pixels) whose samples all lie in ``mask``."""
    from scipy import ndimage  # here: only lncc needs it, and SciPy is slow to import

    rows, cols = mask.shape
    s = STEP_PIXELS
    inner = ndimage.binary_erosion(mask, np.ones((2 * s + 1, 2 * s + 1), bool),
                                   border_value=0)
    centres = np.flatnonzero(inner.reshape(-1))
    if len(centres) == 0:
        raise ValueError("us2d mask: the fan is too small for local NCC patches")
    if n_patches is not None and n_patches < len(centres):
        centres = np.sort(rng.choice(centres, size=int(n_patches), replace=False))
    dv, du = np.meshgrid((-s, 0, s), (-s, 0, s), indexing="ij")
    return centres[:, None] + (dv * cols + du).reshape(-1)[None]


def standardise_patches(values: torch.Tensor | np.ndarray):
    """(…, n, 9) values with each patch at zero mean and unit norm, and each patch's variance."""
    mean = values.mean(axis=-1, keepdims=True) if isinstance(values, np.ndarray) else \
        values.mean(dim=-1, keepdim=True)
    d = values - mean
    ss = (d * d).sum(-1)
    if isinstance(values, np.ndarray):
        return d / np.sqrt(np.maximum(ss, 1e-300))[..., None], ss / PATCH
    return d / torch.sqrt(ss.clamp_min(1e-300))[..., None], ss / PATCH


def lncc_costs(level: slicing.VolumeLevel, params, points, target,
               min_overlap: float = slicing.MIN_OVERLAP) -> tuple[np.ndarray, np.ndarray]:
    """``1 − mean patch NCC`` per slice, and the fraction of patches inside the volume.

    ``points`` (9n, 2) and ``target`` (9n,) come patch by patch
    (:func:`patch_indices`); a slice with under ``min_overlap`` of its patches
    wholly inside costs ``inf``.
    """
    tgt = np.asarray(target, dtype=np.float64).reshape(-1, PATCH)
    t_std, t_var = standardise_patches(tgt)
    informative = torch.from_numpy(t_var > _FLAT).to(level.device)
    t_std = torch.from_numpy(t_std).to(level.device)
    n_patches = len(tgt)
    n_rows = len(np.atleast_2d(np.asarray(params)))
    costs = np.full(n_rows, math.inf)
    overlap = np.zeros(n_rows)
    for rows, grid, inside in slicing._grid_chunks(level, params, points):
        whole = inside.reshape(len(inside), n_patches, PATCH).all(dim=2)
        frac = whole.sum(dim=1).to(torch.float64) / n_patches
        overlap[rows] = frac.cpu().numpy()
        keep = torch.nonzero(frac >= min_overlap).reshape(-1)
        if keep.numel() == 0:
            continue
        s = slicing._trilinear(level, slicing._grid_rows(grid, keep), "zeros").to(torch.float64)
        s_std, s_var = standardise_patches(s.reshape(len(keep), n_patches, PATCH))
        use = whole[keep] & informative[None] & (s_var > _FLAT)
        ncc = (s_std * t_std[None]).sum(-1)
        n = use.sum(dim=1).clamp_min(1)
        c = 1.0 - (ncc * use).sum(dim=1) / n
        idx = np.arange(rows.start, rows.stop)[keep.cpu().numpy()]
        costs[idx] = c.cpu().numpy()
    return costs, overlap
