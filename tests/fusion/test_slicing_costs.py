"""The batched similarities of fusion.slicing against a direct computation, slice by slice."""

import numpy as np
import pytest
import SimpleITK as sitk
import torch

from fusion import slicing

torch.set_num_threads(1)


@pytest.fixture
def level(rng):
    arr = (100.0 + 40.0 * rng.standard_normal((20, 30, 40))).astype(np.float32)
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing((0.7, 0.9, 1.3))
    img.SetOrigin((-14.0, -13.0, -12.0))
    return slicing.volume_level(img, "cpu")


def _direct(values, inside, target, similarity, min_overlap):
    """Each slice's cost over its own pixels inside, two-pass in float64 (the definition)."""
    out = []
    for v, m in zip(values, inside, strict=True):
        if m.mean() < min_overlap:
            out.append(np.inf)
            continue
        s, t = v[m].astype(np.float64), target[m]
        if similarity == "ssd":
            out.append(np.mean((s - t) ** 2))
        else:
            ds, dt = s - s.mean(), t - t.mean()
            den = np.sqrt(np.sum(ds * ds) * np.sum(dt * dt))
            out.append(1.0 - (np.sum(ds * dt) / den if den > 0 else 0.0))
    return np.array(out)


@pytest.mark.parametrize("similarity", ["ssd", "ncc"])
def test_costs_equal_the_direct_sums_over_each_slices_pixels_inside(rng, level, similarity):
    # poses from well inside to mostly outside, so each slice keeps its own pixels
    params = np.column_stack([rng.uniform(-0.4, 0.4, (60, 3)), rng.uniform(-12, 12, (60, 3))])
    pts = rng.uniform(-12, 12, (500, 2))
    target = 50.0 + 20.0 * rng.standard_normal(500)
    values, inside = slicing.sample_slices(level, params, pts)
    assert 0.0 < inside.mean() < 1.0 and (inside.mean(axis=1) < 0.3).any()
    costs, overlap = slicing.slice_costs(level, params, pts, target, similarity, 0.3)
    want = _direct(values, inside, target, similarity, 0.3)
    np.testing.assert_array_equal(np.isinf(costs), np.isinf(want))
    np.testing.assert_allclose(costs[np.isfinite(want)], want[np.isfinite(want)],
                               rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(overlap, inside.mean(axis=1))


def test_a_flat_slice_or_image_has_no_correlation(rng):
    flat = sitk.GetImageFromArray(np.full((10, 12, 14), 77.0, np.float32))
    level = slicing.volume_level(flat, "cpu")
    pts = rng.uniform(1, 9, (200, 2))
    params = np.array([[0.1, -0.1, 0.05, 0.5, 0.2, -4.0]])
    costs, _ = slicing.slice_costs(level, params, pts, rng.random(200), "ncc")
    assert costs[0] == 1.0
    costs, _ = slicing.slice_costs(level, params, pts, np.full(200, 3.0), "ncc")
    assert costs[0] == 1.0


def test_zeros_outside_changes_no_value_inside(rng, level):
    params = np.column_stack([rng.uniform(-0.3, 0.3, (5, 3)), rng.uniform(-8, 8, (5, 3))])
    pts = rng.uniform(-15, 15, (300, 2))
    border, inside = slicing.sample_slices(level, params, pts)
    zeros, inside_z = slicing.sample_slices(level, params, pts, "zeros")
    np.testing.assert_array_equal(inside, inside_z)
    assert 0.0 < inside.mean() < 1.0
    np.testing.assert_allclose(zeros[inside], border[inside], rtol=1e-6)
    with pytest.raises(ValueError, match="outside"):
        slicing.sample_slices(level, params, pts, "nearest")
