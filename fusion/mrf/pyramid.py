"""The 3D US pyramid in one strided pass per axis and level (issue 21: frame-rate cost).

:func:`fusion.slicing.downsample_volume` smooths the whole volume with
SimpleITK's ``DiscreteGaussian`` and then resamples it, which costs seconds
on a 460 × 375 × 128 volume. :func:`build_pyramid` computes the same levels
directly: ITK's discrete Gaussian kernel (``e^{-t} I_n(t)`` for variance
``t`` voxels², cut where its sum reaches ``1 − 0.01`` and renormalised; ITK's
``GaussianOperator``), folded with the linear interpolation at the coarse
voxel centres (``(f − 1)/2 + f·k``, the mean of two fine voxels for an even
``f``), gathered at the coarse positions only along each reduced axis, edges
replicated as ITK's zero-flux Neumann boundary. Only the coarse voxels
are computed, so the cost is a fraction of one pass over the volume. The
levels agree with :func:`fusion.slicing.volume_pyramid` to float32 rounding
(a test compares them).

The scaled Bessel functions ``e^{-t} I_n(t)`` come from Miller's downward
recurrence of the ratios ``I_n / I_{n-1}``, normalised by ``I_0 + 2 Σ I_n =
e^t`` (:func:`scaled_bessel_i`; ITK's ``ModifiedBesselI`` recurs downward too
but normalises by a polynomial fit of ``I_0``, good to about 1e-7).
``scipy.special.ive`` gives the same to 1e-13, but importing SciPy costs a
command's start about 0.2 s (issue 21), so the few lines are written here.
"""

from __future__ import annotations

import math

import numpy as np
import SimpleITK as sitk
import torch

from fusion import slicing

__all__ = ["scaled_bessel_i", "gaussian_kernel", "build_pyramid"]

_MAX_ERROR = 0.01  # DiscreteGaussian's maximumError in fusion.slicing.downsample_volume
_MAX_WIDTH = 64  # and its maximumKernelWidth


def scaled_bessel_i(n_max: int, t: float) -> np.ndarray:
    """``e^{-t} I_n(t)`` for ``n = 0 … n_max`` and ``t > 0`` (``scipy.special.ive``).

    The ratios ``r_n = I_n / I_{n-1} = t / (2n + t r_{n+1})`` are recurred
    down from an index far enough above ``n_max`` and the bulk of the
    sequence (about ``t ± 12√t``) that the start ``r = 0`` no longer matters;
    the terms are all positive, so nothing cancels and nothing overflows.
    """
    start = n_max + int(2 * t + 12 * math.sqrt(t)) + 30
    ratios = np.empty(start)  # ratios[n - 1] = I_n(t) / I_{n-1}(t)
    r = 0.0
    for n in range(start, 0, -1):
        r = t / (2.0 * n + t * r)
        ratios[n - 1] = r
    scaled = np.concatenate([[1.0], np.cumprod(ratios)])  # I_n / I_0
    return scaled[:n_max + 1] / (1.0 + 2.0 * scaled[1:].sum())


def gaussian_kernel(variance: float, max_error: float = _MAX_ERROR,
                    max_width: int = _MAX_WIDTH) -> np.ndarray:
    """ITK's ``GaussianOperator`` coefficients (odd length, sum 1) for ``variance`` in voxels²."""
    t = float(variance)
    if t <= 0:
        return np.ones(1)
    ive = scaled_bessel_i(max(int(max_width), 2), t)  # the loop reads at most index max_width
    coeff = [ive[0], ive[1]]
    total = coeff[0] + 2 * coeff[1]
    i = 2
    while total < 1.0 - max_error:
        coeff.append(ive[i])
        total += 2 * coeff[i]
        if coeff[i] < total * np.finfo(float).eps or len(coeff) > max_width:
            break
        i += 1
    half = np.asarray(coeff) / total
    return np.concatenate([half[:0:-1], half])


def _taps(data: torch.Tensor, dim: int, kernel: np.ndarray, positions) -> torch.Tensor:
    """``Σ_j kernel[j] · data[positions + j]`` along ``dim``; ``positions`` a range or indices.

    A range of equally spaced positions that stays inside ``data`` is read as
    strided views (no copies); edge positions are gathered with clamped
    indices (zero-flux Neumann edges, as ITK's boundary condition).
    """
    n = data.shape[dim]
    out = None
    for j, w in enumerate(kernel.astype(np.float32)):
        if w == 0:
            continue
        if isinstance(positions, range):
            view = data.narrow(dim, positions.start + j, positions.stop - positions.start)
            term = view[(slice(None),) * dim + (slice(None, None, positions.step),)]
        else:
            term = torch.index_select(data, dim, (positions + j).clamp_(0, n - 1))
        if out is None:
            out = term * float(w)
        else:
            out.add_(term, alpha=float(w))
    return out


def _axis_pass(data: torch.Tensor, dim: int, kernel: np.ndarray, factor: int) -> torch.Tensor:
    """Smooth ``data`` (1, 1, z, y, x) along ``dim`` and keep every ``factor``-th coarse centre.

    Only the coarse centres are computed: ``len(kernel)`` reads of
    ``1/factor`` of the voxels (a strided ``conv3d`` with a 1-D kernel is many
    times slower on a CPU).
    """
    radius = len(kernel) // 2
    if factor % 2 == 0:  # linear interpolation halfway between two fine voxels
        kernel = 0.5 * (np.append(kernel, 0.0) + np.insert(kernel, 0, 0.0))
        first = factor // 2 - 1
    else:
        first = (factor - 1) // 2
    n = data.shape[dim]
    n_out = n // factor if factor > 1 else n
    # coarse voxel k reads fine voxels first + factor·k − radius + j, j < len(kernel)
    k_lo = min(max(-(-(radius - first) // factor), 0), n_out)
    k_hi = max(min((n - len(kernel) + radius - first) // factor + 1, n_out), k_lo)
    parts = []
    if k_lo > 0:
        parts.append(_taps(data, dim, kernel, first - radius
                           + factor * torch.arange(k_lo, device=data.device)))
    if k_hi > k_lo:
        start = first - radius + factor * k_lo
        parts.append(_taps(data, dim, kernel,
                           range(start, start + factor * (k_hi - k_lo - 1) + 1, factor)))
    if k_hi < n_out:
        parts.append(_taps(data, dim, kernel, first - radius
                           + factor * torch.arange(k_hi, n_out, device=data.device)))
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim)


def _level(data: torch.Tensor, volume: sitk.Image, factor: int, smoothing_mm: float,
           axes) -> tuple[torch.Tensor, sitk.Image]:
    """The coarse voxels of one level and an empty image carrying its geometry."""
    spacing = np.asarray(volume.GetSpacing())
    sigmas = slicing._sigmas(spacing, factor, smoothing_mm, axes)
    steps = np.array([factor if k in axes else 1 for k in range(3)])
    for k in (2, 1, 0):  # volume axis k (x, y, z) is tensor dimension 4 − k; z first, as
        # its gathers copy whole contiguous planes and leave less for the costlier x passes
        if sigmas[k] > 0 or steps[k] > 1:
            data = _axis_pass(data, 4 - k, gaussian_kernel((sigmas[k] / spacing[k]) ** 2),
                              int(steps[k]))
    size = np.asarray(volume.GetSize())
    new_size = np.where(steps > 1, size // steps, size)
    direction = np.asarray(volume.GetDirection()).reshape(3, 3)
    geometry = sitk.Image([int(s) for s in new_size[:3]], sitk.sitkUInt8)
    geometry.SetSpacing((steps * spacing).tolist())
    geometry.SetOrigin((np.asarray(volume.GetOrigin())
                        + direction @ ((steps - 1) / 2.0 * spacing)).tolist())
    geometry.SetDirection(volume.GetDirection())
    return data, geometry


def build_pyramid(volume: sitk.Image, factors=slicing.PYRAMID_FACTORS, device="auto",
                  smoothing_mm=None, axes=(0, 1, 2)) -> list[slicing.VolumeLevel]:
    """:func:`fusion.slicing.volume_pyramid`'s levels, each in one strided pass per axis.

    A level whose reduced size would fall under 2 voxels on an axis is left to
    :func:`fusion.slicing.downsample_volume` (its edge voxels fall outside).
    """
    dev = slicing.resolve_device(device)
    full = slicing.volume_level(volume, dev, 1, 0.0)  # checks the volume
    axes = slicing._check_axes(axes)
    sms = [0.0] * len(factors) if smoothing_mm is None else list(smoothing_mm)
    if len(sms) != len(factors):
        raise ValueError(f"smoothing_mm: expected {len(factors)} values, got {len(sms)}")
    size = np.asarray(volume.GetSize())
    levels = []
    for factor, sm in zip(factors, sms, strict=True):
        f, sm = slicing._check_level(factor, sm)
        if f == 1 and sm == 0:
            levels.append(full)
            continue
        if f > 1 and any(size[k] // f < 2 for k in axes):
            levels.append(slicing.volume_level(slicing.downsample_volume(volume, f, sm, axes),
                                               dev, f, sm))
            continue
        with torch.no_grad():
            data, geometry = _level(full.data, volume, f, sm, axes)
        levels.append(slicing.VolumeLevel(
            data=data.contiguous(), norm_from_us3d=slicing._norm_from_physical(geometry),
            size=tuple(int(s) for s in geometry.GetSize()),
            spacing=tuple(float(s) for s in geometry.GetSpacing()), factor=f,
            smoothing_mm=sm))
    return levels
