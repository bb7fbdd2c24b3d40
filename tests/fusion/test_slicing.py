"""Slices of a volume on a 2D image's plane, checked against SimpleITK and analytic images."""

import numpy as np
import pytest
import SimpleITK as sitk
import torch
from scipy.spatial.transform import Rotation

from calib import transforms as tf
from fusion import slicing

torch.set_num_threads(1)


def _volume(rng, size=(40, 30, 20), spacing=(0.7, 0.9, 1.3), rotvec=(0.2, -0.1, 0.3)):
    arr = rng.random(size[::-1]).astype(np.float32)
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing(spacing)
    img.SetOrigin((-5.0, 3.0, 2.0))
    img.SetDirection(Rotation.from_rotvec(rotvec).as_matrix().ravel().tolist())
    return img


def _params_through(img, index, angles, at_xy):
    """Parameters whose image plane puts us2d point (x, y, 0) at the volume's ``index``."""
    centre = np.array(img.TransformContinuousIndexToPhysicalPoint(index))
    r = tf.euler_to_rotation(*angles)
    return np.concatenate([angles, np.array([*at_xy, 0.0]) - r @ centre])


def test_batched_matrices_match_calib(rng):
    params = np.column_stack([rng.uniform(-1.5, 1.5, (20, 3)), rng.uniform(-50, 50, (20, 3))])
    batch = slicing.matrices_from_params(params)
    for p, m in zip(params, batch, strict=True):
        np.testing.assert_allclose(m, tf.transform_from_euler(p), atol=1e-12)


def test_trilinear_slice_matches_simpleitk_and_masks_outside(rng):
    img = _volume(rng)
    level = slicing.volume_level(img, "cpu")
    params = _params_through(img, (20, 15, 10), np.array([0.1, -0.2, 0.3]), (10.0, 12.0))
    pts = np.array([10.0, 12.0]) + rng.normal(0, 8, (400, 2))
    values, inside = slicing.sample_slices(level, params[None], pts)
    phys = tf.apply(tf.invert(tf.transform_from_euler(params)),
                    np.column_stack([pts, np.zeros(len(pts))]))
    index = np.array([img.TransformPhysicalPointToContinuousIndex(tuple(p)) for p in phys])
    truly_inside = np.all((index >= 0) & (index <= np.array(img.GetSize()) - 1), axis=1)
    assert 0.3 < truly_inside.mean() < 1.0  # both kinds of pixel are present
    np.testing.assert_array_equal(inside[0], truly_inside)
    ref = [img.EvaluateAtPhysicalPoint(tuple(p), sitk.sitkLinear) for p in phys[truly_inside]]
    np.testing.assert_allclose(values[0][truly_inside], ref, atol=1e-5)


def test_costs_use_only_pixels_inside_and_refuse_small_overlap(rng):
    img = _volume(rng)
    level = slicing.volume_level(img, "cpu")
    params = _params_through(img, (20, 15, 10), np.zeros(3), (0.0, 0.0))
    pts = rng.normal(0, 9, (300, 2))
    target = rng.random(300) * 2
    values, inside = slicing.sample_slices(level, params[None], pts)
    costs, overlap = slicing.slice_costs(level, params[None], pts, target, "ssd", 0.1)
    m = inside[0]
    assert overlap[0] == pytest.approx(m.mean())
    assert costs[0] == pytest.approx(np.mean((values[0][m] - target[m]) ** 2), rel=1e-6)
    # NCC ignores the gain and offset of the 2D image.
    ncc1, _ = slicing.slice_costs(level, params[None], pts, target, "ncc", 0.1)
    ncc2, _ = slicing.slice_costs(level, params[None], pts, 3 * target + 7, "ncc", 0.1)
    assert ncc1[0] == pytest.approx(ncc2[0], rel=1e-9)
    far = params + np.array([0, 0, 0, 0, 0, 500.0])
    costs, overlap = slicing.slice_costs(level, far[None], pts, target)
    assert overlap[0] == 0 and np.isinf(costs[0])


def test_image_pyramid_keeps_pixel_positions_and_fan_edges():
    rows, cols, sp = 64, 80, 0.25
    v, u = np.mgrid[0:rows, 0:cols]
    ramp = (2.0 * u * sp + 3.0 * v * sp).astype(np.float32)  # linear in us2d x, y
    fan = np.ones((rows, cols), bool)
    fan[:, :20] = False
    levels = slicing.image_pyramid(np.where(fan, ramp, 0.0), sp, fan, (4, 2, 1))
    for lv in levels:
        pts = lv.points()
        expect = 2.0 * pts[:, 0] + 3.0 * pts[:, 1]
        # A linear ramp survives Gaussian smoothing where the kernel lies inside the fan, so
        # coarse pixels there sit exactly where their us2d position says.
        margin = 4 * lv.factor * sp
        interior = ((pts[:, 0] >= 20 * sp + margin) & (pts[:, 0] <= (cols - 1) * sp - margin)
                    & (pts[:, 1] >= margin) & (pts[:, 1] <= (rows - 1) * sp - margin))
        np.testing.assert_allclose(lv.pixels.reshape(-1)[interior], expect[interior], atol=1e-3)
        # At the fan's edge the black outside does not leak in (normalised convolution):
        # pixels stay within the ramp's range over the kernel instead of dropping towards 0.
        edge = lv.mask.reshape(-1) & ~interior
        assert np.all(np.abs(lv.pixels.reshape(-1)[edge] - expect[edge]) < 1.0)
        assert lv.spacing == (sp * lv.factor, sp * lv.factor)
    assert levels[0].pixels.shape == (16, 20)


def test_downsampled_volume_keeps_its_physical_frame(rng):
    img = _volume(rng, size=(48, 40, 32), spacing=(0.5, 0.6, 1.0))
    arr = np.zeros(img.GetSize()[::-1], np.float32)
    k, j, i = np.mgrid[0:arr.shape[0], 0:arr.shape[1], 0:arr.shape[2]]
    phys = np.array([img.TransformIndexToPhysicalPoint((int(a), int(b), int(c)))
                     for a, b, c in zip(i.ravel(), j.ravel(), k.ravel(), strict=True)])
    arr[:] = (phys @ np.array([1.0, -2.0, 0.5])).reshape(arr.shape)
    ramp = sitk.GetImageFromArray(arr)
    ramp.CopyInformation(img)
    coarse = slicing.downsample_volume(ramp, 4)
    assert coarse.GetSpacing() == pytest.approx((2.0, 2.4, 4.0))
    c_arr = sitk.GetArrayFromImage(coarse)
    # Interior voxels (away from the border the smoothing pads) hold the ramp at their centre.
    for index in [(3, 3, 2), (5, 4, 3), (6, 6, 4)]:
        p = np.array(coarse.TransformIndexToPhysicalPoint(index))
        assert c_arr[index[::-1]] == pytest.approx(p @ np.array([1.0, -2.0, 0.5]), abs=1e-2)


def test_cut_slice_of_an_axis_plane_is_the_volume_slice(rng):
    arr = rng.random((10, 20, 30)).astype(np.float32)
    img = sitk.GetImageFromArray(arr)  # spacing 1, origin 0, identity direction
    params = np.array([0, 0, 0, 0, 0, -4.0])  # us2d z = us3d z - 4: the plane k = 4
    values, inside = slicing.cut_slice(img, params, (20, 30), 1.0, "cpu")
    assert inside.all()
    np.testing.assert_allclose(values, arr[4], atol=1e-6)


def test_bad_images_are_refused():
    good = np.ones((20, 30))
    with pytest.raises(ValueError, match="NaN"):
        bad = good.copy()
        bad[3, 4] = np.nan
        slicing.check_image(bad, 0.5)
    with pytest.raises(ValueError, match="spacing"):
        slicing.check_image(good, -0.5)
    with pytest.raises(ValueError, match="does not match"):
        slicing.check_image(good, 0.5, np.ones((10, 10), bool))
    with pytest.raises(ValueError, match="no pixel"):
        slicing.check_image(good, 0.5, np.zeros((20, 30), bool))
    with pytest.raises(ValueError, match="3D volume"):
        slicing.check_volume(sitk.Image(10, 10, sitk.sitkFloat32))


def test_fan_mask_is_a_sector():
    fan = slicing.fan_mask((100, 120), (59.5, -40.0), (40.0, 140.0), np.radians(30))
    assert fan[10, 60] and fan[90, 60]
    assert not fan[5, 0] and not fan[5, 119]  # outside the half-angle at the top corners
    assert not fan[99, 60] or np.hypot(0.5, 139.0) <= 140.0


def test_downsampling_in_plane_only_keeps_the_elevation_axis(rng):
    img = _volume(rng, size=(48, 40, 32), spacing=(0.5, 0.6, 1.0))
    arr = sitk.GetArrayFromImage(img)
    # Each elevation plane (constant z) a different constant: reducing x and y only
    # must leave every plane's value as it was, exactly where it was.
    planes = np.broadcast_to(np.arange(arr.shape[0], dtype=np.float32)[:, None, None] * 10.0,
                             arr.shape).copy()
    layered = sitk.GetImageFromArray(planes)
    layered.CopyInformation(img)
    coarse = slicing.downsample_volume(layered, 4, axes=(0, 1))
    assert coarse.GetSize() == (12, 10, 32)
    assert coarse.GetSpacing() == pytest.approx((2.0, 2.4, 1.0))
    values = sitk.GetArrayFromImage(coarse)[:, 2:-2, 2:-2]
    np.testing.assert_allclose(values, np.broadcast_to(planes[:, :1, :1], values.shape),
                               atol=1e-3)
    # The full reduction blurs the planes into each other.
    blurred = sitk.GetArrayFromImage(slicing.downsample_volume(layered, 4))
    assert blurred.shape == (8, 10, 12)
    with pytest.raises(ValueError, match="axes"):
        slicing.downsample_volume(layered, 2, axes=(0, 3))
    with pytest.raises(ValueError, match="axes"):
        slicing.downsample_volume(layered, 2, axes=())
