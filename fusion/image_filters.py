"""Gaussian smoothing and linear resampling of 2D images on a regular coarse grid, without SciPy.

:func:`fusion.slicing.image_pyramid` smooths the 2D US image (and its fan
mask, for normalised convolution) with a sampled Gaussian and reads the
result by linear interpolation at the coarse pixel centres. It used
``scipy.ndimage.gaussian_filter`` (``mode="constant"``, truncated at 4 σ) and
``map_coordinates`` (``order=1``, ``mode="nearest"``), but importing SciPy
costs ``usnav register slice`` about 0.2 s of its start (issue 21) and these
are the command's only uses of it. :func:`smooth_and_sample` computes the
same numbers the same way — scipy's kernel, its symmetric accumulation in
float64 with a float32 result after each axis, its bilinear weights and
edge clamping — so the output equals scipy's to float32 rounding (bit for
bit on the images tried; a test compares them), and it filters only the rows
and columns the coarse grid reads. Kept out of :mod:`fusion.slicing`, which
is at the 500-line limit.
"""

from __future__ import annotations

import numpy as np

__all__ = ["TRUNCATE", "gaussian_weights", "smooth_and_sample"]

TRUNCATE = 4.0  # scipy.ndimage.gaussian_filter's default: the kernel stops at 4 σ


def gaussian_weights(sigma: float, truncate: float = TRUNCATE) -> np.ndarray:
    """Scipy's ``gaussian_filter1d`` kernel: ``exp(−x²/2σ²)`` for ``|x| ≤ ⌊truncate·σ + ½⌋``.

    Normalised to sum 1, as ``scipy.ndimage._filters._gaussian_kernel1d``.
    """
    radius = int(truncate * float(sigma) + 0.5)
    x = np.arange(-radius, radius + 1)
    phi = np.exp(-0.5 / (sigma * sigma) * x ** 2)
    return phi / phi.sum()


def _smooth_at(data: np.ndarray, axis: int, sigma: float, keep: np.ndarray) -> np.ndarray:
    """``data`` smoothed along ``axis`` (zeros outside), only at the indices ``keep``; float32."""
    if sigma <= 1e-15:  # as scipy, an axis of no blur is left alone
        return np.take(data, keep, axis=axis)
    w = gaussian_weights(sigma)
    r = len(w) // 2
    pad = [(0, 0)] * data.ndim
    pad[axis] = (r, r)
    padded = np.pad(data.astype(np.float64), pad)  # mode "constant", cval 0
    if len(keep) == keep[-1] - keep[0] + 1:  # a run of indices: read views, not copies
        def shifted(j):
            return padded[(slice(None),) * axis + (slice(keep[0] + r + j, keep[-1] + r + j + 1),)]
    else:
        def shifted(j):
            return np.take(padded, keep + r + j, axis=axis)
    acc = shifted(0) * w[r]
    pair = np.empty_like(acc)
    for j in range(r, 0, -1):  # scipy's order: the outermost symmetric pair first
        np.add(shifted(-j), shifted(j), out=pair)
        pair *= w[r - j]
        acc += pair
    return acc.astype(np.float32)


def _linear(positions: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lower and upper neighbours and the upper weight of ``positions``, clamped to ``[0, n−1]``."""
    p = np.clip(np.asarray(positions, dtype=np.float64), 0.0, n - 1.0)  # mode "nearest"
    lo = np.floor(p).astype(np.intp)
    return lo, np.minimum(lo + 1, n - 1), p - lo


def smooth_and_sample(images: np.ndarray, sigma, rows, cols) -> np.ndarray:
    """Gaussian-smoothed ``images`` read by linear interpolation at the grid ``rows × cols``.

    ``images``: (..., R, C) float32; ``sigma``: (rows, cols) standard
    deviations in pixels; ``rows``, ``cols``: the fractional pixel positions
    of the coarse grid. The same as, for each leading index,
    ``map_coordinates(gaussian_filter(image, sigma, mode="constant"),
    meshgrid(rows, cols, indexing="ij"), order=1, mode="nearest")``; returns
    (..., len(rows), len(cols)) float32.
    """
    data = np.asarray(images, dtype=np.float32)
    n_r, n_c = data.shape[-2:]
    r0, r1, tr = _linear(rows, n_r)
    c0, c1, tc = _linear(cols, n_c)
    keep_r, at_r = np.unique(np.concatenate([r0, r1]), return_inverse=True)
    keep_c, at_c = np.unique(np.concatenate([c0, c1]), return_inverse=True)
    smooth = _smooth_at(data, data.ndim - 2, float(sigma[0]), keep_r)
    smooth = _smooth_at(smooth, data.ndim - 1, float(sigma[1]), keep_c).astype(np.float64)
    rows_lo, rows_hi = (np.take(smooth, at_r[:len(r0)], axis=-2),
                        np.take(smooth, at_r[len(r0):], axis=-2))
    lo_c, hi_c = at_c[:len(c0)], at_c[len(c0):]
    wr0, wr1 = (1.0 - tr)[:, None], tr[:, None]
    wc0, wc1 = 1.0 - tc, tc
    # scipy's sum over the 2 × 2 neighbours, each value times its row then its column weight
    out = np.take(rows_lo, lo_c, axis=-1) * wr0 * wc0
    out += np.take(rows_lo, hi_c, axis=-1) * wr0 * wc1
    out += np.take(rows_hi, lo_c, axis=-1) * wr1 * wc0
    out += np.take(rows_hi, hi_c, axis=-1) * wr1 * wc1
    return out.astype(np.float32)
