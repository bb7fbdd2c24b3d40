import numpy as np
import pytest
import SimpleITK as sitk

from planning.path_safety import (
    UnsafePathError,
    assess_path,
    check_path,
    index_to_physical,
    physical_to_index,
    structure_from_mask,
    suggest_entries,
)


def grid_image(array, spacing=(1.0, 1.0, 1.0), origin=(-30.0, -30.0, -20.0)):
    img = sitk.GetImageFromArray(array.astype(np.uint8))
    img.SetSpacing(spacing)
    img.SetOrigin(origin)
    return img


@pytest.fixture(scope="module")
def scene():
    z, y, x = np.mgrid[0:40, 0:60, 0:60]
    px, py = x - 30.0, y - 30.0  # physical x, y of voxel centres
    vessel = grid_image(px**2 + py**2 <= 9.0)  # radius-3 mm tube along z through (0, 0)
    body = grid_image(np.abs(py) <= 25.0)  # slab, skin at y = ±25
    return structure_from_mask(vessel, "portal vein"), body


def test_index_round_trip_with_rotated_direction():
    img = sitk.Image(10, 12, 14, sitk.sitkUInt8)
    img.SetSpacing((0.5, 0.7, 1.3))
    img.SetOrigin((3.0, -4.0, 10.0))
    img.SetDirection(sitk.VersorTransform((0.2, 0.3, 0.9), 0.7).GetMatrix())
    idx = np.array([[1.0, 2.0, 3.0], [4.5, 0.25, 7.0]])
    phys = index_to_physical(img, idx)
    for i, p in zip(idx, phys, strict=True):
        np.testing.assert_allclose(p, img.TransformContinuousIndexToPhysicalPoint(i.tolist()))
    np.testing.assert_allclose(physical_to_index(img, phys), idx, atol=1e-12)


def test_clearance_matches_the_geometry(scene):
    vessel, body = scene
    safety = assess_path([10.0, 24.0, 0.0], [10.0, 0.0, 0.0], [vessel], body=body)
    # closest approach: 10 mm from the tube axis, the tube surface at ~3 mm
    assert safety.clearance_mm["portal vein"] == pytest.approx(7.0, abs=0.6)
    np.testing.assert_allclose(safety.closest_point["portal vein"][:2], [10.0, 0.0], atol=0.3)
    assert safety.length_mm == pytest.approx(24.0)
    assert safety.tissue_length_mm == pytest.approx(24.0, abs=0.5)
    assert safety.skin_angle_deg == pytest.approx(0.0, abs=3.0)
    check_path(safety, margin_mm=5.0)  # passes


def test_oblique_path_angle(scene):
    vessel, body = scene
    entry = [10.0 + 24.0 * np.tan(np.radians(30)), 24.0, 0.0]
    safety = assess_path(entry, [10.0, 0.0, 0.0], [vessel], body=body)
    assert safety.skin_angle_deg == pytest.approx(30.0, abs=3.0)


def test_path_through_a_vessel_is_refused(scene):
    vessel, _ = scene
    safety = assess_path([0.0, 24.0, 5.0], [0.0, -20.0, 5.0], [vessel])
    assert safety.clearance_mm["portal vein"] == 0.0
    with pytest.raises(UnsafePathError, match=r"path passes 0.0 mm from portal vein"):
        check_path(safety, margin_mm=5.0)


def test_suggested_entries_are_safe_and_ranked(scene):
    vessel, body = scene
    target = [6.0, -10.0, 0.0]  # the straight path from above passes ~1.3 mm from the vessel
    suggestions = suggest_entries(target, [0.0, 24.5, 0.0], [vessel], body, radius_mm=20,
                                  margin_mm=2.0, max_candidates=150, seed=1)
    assert suggestions
    clearances = [s.min_clearance[1] for s in suggestions]
    assert clearances == sorted(clearances, reverse=True)
    assert all(c >= 2.0 for c in clearances)
    # the planned entry's path grazes the vessel; every suggestion keeps more clearance
    planned = assess_path([0.0, 24.5, 0.0], target, [vessel]).min_clearance[1]
    assert planned < 2.0 < min(clearances)
    assert all(np.linalg.norm(s.entry - [0.0, 24.5, 0.0]) <= 20.0 for s in suggestions)


def test_bad_inputs(scene):
    vessel, _ = scene
    with pytest.raises(ValueError, match="same point"):
        assess_path([1, 1, 1], [1, 1, 1], [vessel])
    with pytest.raises(ValueError, match="entry: point .* outside the CT grid"):
        assess_path([500, 0, 0], [0, 0, 0], [vessel])
    with pytest.raises(ValueError, match="mask has no voxels"):
        structure_from_mask(grid_image(np.zeros((4, 4, 4))), "aorta")


def test_make_plan_takes_prepared_distance_maps_or_masks_alike(scene):
    from planning.plan import make_plan

    vessel, body = scene
    mask = vessel.reference
    entry, target = [10.0, 24.0, 5.0], [8.0, -10.0, 5.0]
    from_mask = make_plan(body, entry, target, [("portal vein", mask)], margin_mm=5.0)
    prepared = make_plan(body, entry, target, [vessel], margin_mm=5.0)
    assert prepared.safety.clearance_mm == from_mask.safety.clearance_mm
    with pytest.raises(UnsafePathError, match="portal vein"):
        make_plan(body, [0.0, 24.0, 5.0], [0.0, -20.0, 5.0], [vessel], margin_mm=5.0)
