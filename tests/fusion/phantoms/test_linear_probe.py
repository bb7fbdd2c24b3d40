"""The independent linear-probe generator: geometry, dtypes, and a truth the data agrees with."""

import numpy as np
import pytest
import SimpleITK as sitk

from fusion import slicing
from fusion.phantoms.linear_probe import GEOMETRIES, make_linear_probe_pairs


@pytest.fixture(scope="module")
def pairs():
    return make_linear_probe_pairs(3, "tiny", "float32", poses=2)


def _ncc(a, b):
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def test_geometry_and_types(pairs):
    g = GEOMETRIES["tiny"]
    p = pairs[0]
    assert p.us3d.GetSize() == g["volume"] and p.us3d.GetSpacing() == g["voxel"]
    assert p.us3d.GetPixelID() == sitk.sitkFloat32
    assert p.us2d.shape == g["image"] and p.us2d.dtype == np.uint8 and p.mask.all()
    assert p.spacing == (g["pixel"], g["pixel"])
    assert pairs[1].us3d is p.us3d and not np.allclose(pairs[1].params, p.params)
    np.testing.assert_allclose(p.us2d_from_us3d[:3, 3], p.params[3:])
    u8 = make_linear_probe_pairs(3, "tiny", "uint8")[0]
    assert u8.us3d.GetPixelID() == sitk.sitkUInt8
    diff = sitk.GetArrayFromImage(u8.us3d).astype(float) - sitk.GetArrayFromImage(p.us3d)
    assert np.abs(diff).max() <= 0.5 + 1e-4  # the same grey levels, rounded
    np.testing.assert_array_equal(u8.us2d, p.us2d)


def test_the_image_matches_the_volume_at_the_truth_and_not_beside_it(pairs):
    level = slicing.volume_level(pairs[0].us3d, "cpu")
    for p in pairs:
        scores = []
        for dev in (np.zeros(6), np.array([0, 0, 0, 0, 0, 3.0]), np.array([0, 0, 0, 3.0, 0, 0]),
                    np.array([0.1, 0, 0, 0, 0, 0])):
            values, inside = slicing.cut_slice(level, p.params + dev, p.us2d.shape, p.spacing)
            scores.append(_ncc(values[inside], p.us2d[inside].astype(float)))
        # 3 mm off in elevation or laterally, or 0.1 rad tilted, fits worse than the truth
        assert scores[0] > 0.4 and scores[0] > max(scores[1:]) + 0.03


def test_bad_arguments():
    with pytest.raises(ValueError, match="geometry"):
        make_linear_probe_pairs(0, "huge")
    with pytest.raises(ValueError, match="dtype"):
        make_linear_probe_pairs(0, "tiny", "int16")
    with pytest.raises(ValueError, match="poses"):
        make_linear_probe_pairs(0, "tiny", poses=0)
