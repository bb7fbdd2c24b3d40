"""The SciPy-free filters of the slice registration path give SciPy's numbers (issue 21).

fusion.image_filters replaces scipy.ndimage in fusion.slicing.image_pyramid and
fusion.mrf.pyramid.scaled_bessel_i replaces scipy.special.ive in the 3D US
pyramid's kernel; SciPy is imported here, in the test only, as the reference.
"""

import numpy as np
import pytest
from scipy import ndimage, special

from fusion import image_filters, slicing
from fusion.mrf import pyramid


def _scipy_kernel(variance, max_error, max_width):
    """fusion.mrf.pyramid.gaussian_kernel as it was, on scipy.special.ive."""
    t = float(variance)
    coeff = [special.ive(0, t), special.ive(1, t)]
    total = coeff[0] + 2 * coeff[1]
    i = 2
    while total < 1.0 - max_error:
        coeff.append(special.ive(i, t))
        total += 2 * coeff[i]
        if coeff[i] < total * np.finfo(float).eps or len(coeff) > max_width:
            break
        i += 1
    half = np.asarray(coeff) / total
    return np.concatenate([half[:0:-1], half])


# the pyramid's variances (σ = f/3 voxels, or a smoothing in mm over a spacing) and more
_VARIANCES = sorted({(f / 3) ** 2 for f in (2, 3, 4, 8, 16)}
                    | {(s / sp) ** 2 for s in (0.5, 1.0, 2.0) for sp in (0.3, 0.4, 0.66)}
                    | set(np.logspace(-4, 3, 15).tolist()))


@pytest.mark.parametrize("max_error, max_width", [(0.01, 64), (1e-3, 64), (1e-8, 200),
                                                  (0.01, 8), (1e-6, 3)])
def test_gaussian_kernel_equals_the_scipy_special_kernel(max_error, max_width):
    for t in _VARIANCES:
        ours = pyramid.gaussian_kernel(t, max_error, max_width)
        ref = _scipy_kernel(t, max_error, max_width)
        assert ours.shape == ref.shape, t
        assert np.max(np.abs(ours - ref) / ref) <= 1e-12, t


def test_scaled_bessel_i_equals_scipy_ive():
    n = np.arange(101)
    for t in np.concatenate([np.logspace(-12, 3.5, 60), [0.5, 1.0, 7.0, 64 / 9]]):
        ours, ref = pyramid.scaled_bessel_i(100, t), special.ive(n, t)
        big = ref > 1e-17 * ref.max()  # what can reach a kernel cut at total·eps
        assert np.max(np.abs(ours[big] - ref[big]) / ref[big]) <= 1e-12, t
        if t < 40:  # I_0 + 2 Σ I_n = e^t, the terms past n = 100 negligible
            assert np.isclose(ours[0] + 2 * ours[1:].sum(), 1.0, rtol=1e-14, atol=0), t


def _scipy_image_pyramid(pixels, spacing, mask, factors, smoothing_mm):
    """fusion.slicing.image_pyramid's coarse levels as they were, on scipy.ndimage."""
    out = []
    for f, sm in zip(factors, smoothing_mm, strict=True):
        sig = slicing._sigmas(spacing, f, sm)
        sigma = (sig[1] / spacing[1], sig[0] / spacing[0])
        w = ndimage.gaussian_filter(mask.astype(np.float32), sigma, mode="constant")
        num = ndimage.gaussian_filter(np.where(mask, pixels, 0.0).astype(np.float32), sigma,
                                      mode="constant")
        rows, cols = max(pixels.shape[0] // f, 2), max(pixels.shape[1] // f, 2)
        grid = np.meshgrid(f * np.arange(rows) + (f - 1) / 2.0,
                           f * np.arange(cols) + (f - 1) / 2.0, indexing="ij")
        w_c = ndimage.map_coordinates(w, grid, order=1, mode="nearest")
        n_c = ndimage.map_coordinates(num, grid, order=1, mode="nearest")
        inside = w_c >= 0.5
        out.append((np.where(inside, n_c / np.maximum(w_c, 1e-6), 0.0).astype(np.float32),
                    inside))
    return out


@pytest.mark.parametrize("shape, spacing, factors, smoothing", [
    ((97, 123), (0.25, 0.25), (8, 4, 2), (0.0, 0.0, 0.0)),
    ((60, 80), (0.3, 0.2), (3, 5, 2, 1), (0.0, 0.5, 0.0, 0.4)),
    ((9, 31), (0.5, 0.5), (8, 6), (0.0, 1.5)),  # fewer rows than 2·f: edge positions clamp
])
def test_image_pyramid_equals_the_scipy_ndimage_version(shape, spacing, factors, smoothing):
    rng = np.random.default_rng(sum(shape))
    pixels = (100 + 40 * rng.normal(size=shape)).astype(np.float32)
    rows, cols = np.indices(shape)
    mask = (rows - shape[0] * 0.1) ** 2 + (cols - shape[1] / 2) ** 2 < (0.8 * shape[1]) ** 2
    mask &= rng.random(shape) > 0.05  # a fan with holes
    levels = slicing.image_pyramid(pixels, spacing, mask, factors, smoothing)
    span = float(np.ptp(pixels[mask]))
    for level, (ref, inside), f in zip(levels, _scipy_image_pyramid(
            pixels, spacing, mask, factors, smoothing), factors, strict=True):
        if f == 1 and level.pixels is pixels:
            continue
        assert level.pixels.dtype == np.float32 and level.pixels.shape == ref.shape
        assert np.array_equal(level.mask, inside)
        assert float(np.abs(level.pixels - ref).max()) <= 1e-4 * span


def test_smooth_and_sample_equals_gaussian_filter_and_map_coordinates():
    rng = np.random.default_rng(5)
    images = rng.normal(size=(2, 41, 57)).astype(np.float32)
    rows = np.array([-0.7, 0.0, 3.25, 17.5, 40.0, 44.0])  # outside the image: clamped
    cols = np.array([0.5, 2.0, 13.9, 56.0, 60.2])
    for sigma in [(1.3, 2.1), (0.0, 2.0), (3.0, 0.0), (0.0, 0.0)]:
        got = image_filters.smooth_and_sample(images, sigma, rows, cols)
        grid = np.meshgrid(rows, cols, indexing="ij")
        for k in range(2):
            ref = ndimage.map_coordinates(
                ndimage.gaussian_filter(images[k], sigma, mode="constant"), grid, order=1,
                mode="nearest")
            assert got[k].dtype == np.float32
            assert np.allclose(got[k], ref, rtol=0, atol=1e-6), sigma
