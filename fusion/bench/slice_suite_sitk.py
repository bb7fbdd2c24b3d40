"""The suite's reference: SimpleITK's own registration framework on a 2D US – 3D US pair.

What a user would reach for instead of :mod:`fusion.mrf` (issue 21): the 2D
frame as a 3D image (fixed, with its fan or image mask; four copies 0.01 mm
apart rather than one slice, because ITK's pyramid smoothing refuses an
axis under four pixels), the 3D US
as the moving image, an ``Euler3DTransform`` about the fan's centroid
started at the same start as ours, the correlation metric on a random 10 %
of the masked pixels, a 3-level pyramid (shrink 4, 2, 1; smoothing 2, 1, 0
pixels), regular-step gradient descent with scales from the physical
shift, linear interpolation. Set up once (:data:`SETTINGS`) and left alone for
every case of the suite; one thread.
"""

from __future__ import annotations

import time

import numpy as np
import SimpleITK as sitk

from calib import transforms as tf

__all__ = ["SETTINGS", "sitk_register"]

SETTINGS = {"metric": "correlation", "sampling": "random 10 % of the masked pixels",
            "shrink": [4, 2, 1], "smoothing_px": [2, 1, 0],
            "optimizer": "regular-step gradient descent, learning rate 2, min step 1e-3, "
                         "200 iterations a level, relaxation 0.5, scales from physical shift",
            "transform": "Euler3DTransform about the fan centroid", "threads": 1}


_SLAB = 4  # ITK's recursive Gaussian needs 4 pixels along every axis
_SLAB_MM = 0.01  # their spacing: the 4 copies lie within 0.03 mm of the plane


def _fixed(image: np.ndarray, spacing, mask: np.ndarray) -> tuple[sitk.Image, sitk.Image]:
    """The frame as a 3D fixed image: 4 copies 0.01 mm apart, centred on the image plane."""
    fixed = sitk.GetImageFromArray(np.repeat(np.asarray(image, dtype=np.float32)[None],
                                             _SLAB, axis=0))
    fixed.SetSpacing((float(spacing[0]), float(spacing[1]), _SLAB_MM))
    fixed.SetOrigin((0.0, 0.0, -(_SLAB - 1) / 2.0 * _SLAB_MM))
    fixed_mask = sitk.GetImageFromArray(np.repeat(np.asarray(mask, dtype=np.uint8)[None],
                                                  _SLAB, axis=0))
    fixed_mask.CopyInformation(fixed)
    return fixed, fixed_mask


def sitk_register(volume: sitk.Image, image: np.ndarray, spacing, mask: np.ndarray, init,
                  seed: int = 0) -> tuple[np.ndarray, float]:
    """``(params of us2d_from_us3d, seconds)`` found by SimpleITK's framework from ``init``."""
    sitk.ProcessObject_SetGlobalDefaultNumberOfThreads(1)
    start = time.perf_counter()
    fixed, fixed_mask = _fixed(image, spacing, mask)
    moving = sitk.Cast(volume, sitk.sitkFloat32)
    rows, cols = np.nonzero(np.asarray(mask))
    centre = np.array([cols.mean() * spacing[0], rows.mean() * spacing[1], 0.0])
    us3d_from_us2d = tf.invert(tf.transform_from_euler(np.asarray(init, dtype=np.float64)))
    r, t = us3d_from_us2d[:3, :3], us3d_from_us2d[:3, 3]
    euler = sitk.Euler3DTransform()
    euler.SetCenter(centre.tolist())
    euler.SetMatrix(r.ravel().tolist())
    euler.SetTranslation((t + r @ centre - centre).tolist())  # R (x − c) + c + t'
    reg = sitk.ImageRegistrationMethod()
    reg.SetMetricAsCorrelation()
    reg.SetMetricSamplingStrategy(reg.RANDOM)
    reg.SetMetricSamplingPercentage(0.1, int(seed) + 1)
    reg.SetMetricFixedMask(fixed_mask)
    reg.SetInterpolator(sitk.sitkLinear)
    reg.SetOptimizerAsRegularStepGradientDescent(
        learningRate=2.0, minStep=1e-3, numberOfIterations=200, relaxationFactor=0.5,
        gradientMagnitudeTolerance=1e-8)
    reg.SetOptimizerScalesFromPhysicalShift()
    reg.SetShrinkFactorsPerLevel([4, 2, 1])
    reg.SetSmoothingSigmasPerLevel([2, 1, 0])
    reg.SmoothingSigmasAreSpecifiedInPhysicalUnitsOff()
    reg.SetInitialTransform(euler, inPlace=True)
    try:
        reg.Execute(fixed, moving)
    except RuntimeError:  # e.g. all samples left the volume: the start stands
        pass
    m = np.eye(4)
    m[:3, :3] = np.asarray(euler.GetMatrix()).reshape(3, 3)
    c = np.asarray(euler.GetCenter())
    m[:3, 3] = np.asarray(euler.GetTranslation()) + c - m[:3, :3] @ c
    params = tf.euler_from_transform(tf.invert(m))
    return params, time.perf_counter() - start
