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


# Distance maps cropped around the path: exact up to the reach, "at least" beyond it.

REACH = 6.0


@pytest.fixture(scope="module")
def blobs():
    """Random blobs on an anisotropic grid, and the same volume's whole-grid map."""
    rng = np.random.default_rng(7)
    shape = (30, 44, 50)  # z, y, x
    spacing = (0.8, 0.7, 1.3)
    zyx = np.stack(np.mgrid[0:30, 0:44, 0:50], axis=-1).astype(float)
    arr = np.zeros(shape, bool)
    for _ in range(6):
        centre = rng.uniform([0, 0, 0], shape)
        arr |= np.linalg.norm(zyx - centre, axis=-1) <= rng.uniform(1.0, 3.0)
    mask = grid_image(arr, spacing=spacing, origin=(-20.0, -15.0, -12.0))
    return mask, structure_from_mask(mask, "blobs")


def _random_path(mask, rng):
    lo = np.asarray(mask.GetOrigin())
    hi = lo + (np.asarray(mask.GetSize()) - 1) * np.asarray(mask.GetSpacing())
    return rng.uniform(lo, hi), rng.uniform(lo, hi)


def test_cropped_map_equals_the_whole_volume_map_up_to_the_reach(blobs):
    mask, full = blobs
    rng = np.random.default_rng(3)
    exact_seen = beyond_seen = 0
    for _ in range(25):
        entry, target = _random_path(mask, rng)
        crop = structure_from_mask(mask, "blobs", around=[entry, target], reach_mm=REACH)
        assert crop.distance.size < full.distance.size
        # voxel by voxel on the box the path reads: min(·, reach) identical to the bit
        (x0, y0, z0), (x1, y1, z1) = crop.exact
        ox, oy, oz = crop.offset
        on_crop = crop.distance[z0 - oz:z1 - oz + 1, y0 - oy:y1 - oy + 1, x0 - ox:x1 - ox + 1]
        on_full = full.distance[z0:z1 + 1, y0:y1 + 1, x0:x1 + 1]
        np.testing.assert_array_equal(np.minimum(on_crop, REACH), np.minimum(on_full, REACH))
        a = assess_path(entry, target, [full])
        b = assess_path(entry, target, [crop])
        if a.clearance_mm["blobs"] < REACH:
            exact_seen += 1
            assert b.clearance_mm == a.clearance_mm  # exact, not approximately
            np.testing.assert_array_equal(b.closest_point["blobs"], a.closest_point["blobs"])
            assert b.at_least == []
        else:
            beyond_seen += 1
            assert b.clearance_mm["blobs"] == REACH and b.at_least == ["blobs"]
            assert "blobs" not in b.closest_point
        assert b.clearance_limit_mm == {"blobs": REACH}
    assert exact_seen and beyond_seen  # both cases were exercised


@pytest.mark.parametrize("reach_offset", [0.3, -0.3, -5.0])
def test_a_structure_just_within_or_just_beyond_the_reach(reach_offset):
    # A ball of radius 2 mm about 6 mm beside the path x = 0, y = 0 (along z); the reach
    # just above its clearance, just below it, and so short that the crop misses it.
    spacing = (0.9, 0.9, 1.2)
    shape = (40, 50, 70)  # z, y, x
    origin = (-20.0, -22.0, -24.0)
    z, y, x = np.mgrid[0:shape[0], 0:shape[1], 0:shape[2]]
    px, py, pz = (origin[0] + spacing[0] * x, origin[1] + spacing[1] * y,
                  origin[2] + spacing[2] * z)
    ball = (px - 8.0) ** 2 + py**2 + pz**2 <= 4.0
    mask = grid_image(ball, spacing=spacing, origin=origin)
    entry, target = [0.0, 0.0, -10.0], [0.0, 0.0, 10.0]
    full = assess_path(entry, target, [structure_from_mask(mask, "ball")]).clearance_mm["ball"]
    assert full == pytest.approx(6.0, abs=0.9)
    reach = full + reach_offset
    crop_s = structure_from_mask(mask, "ball", around=[entry, target], reach_mm=reach)
    crop = assess_path(entry, target, [crop_s])
    if reach_offset > 0:
        assert crop.clearance_mm["ball"] == full and crop.at_least == []
    else:
        assert crop.clearance_mm["ball"] == reach and crop.at_least == ["ball"]
    (ox, oy, oz), (nz, ny, nx) = crop_s.offset, crop_s.distance.shape
    in_crop = sitk.GetArrayViewFromImage(mask)[oz:oz + nz, oy:oy + ny, ox:ox + nx].any()
    assert in_crop == (reach_offset > -1.0)  # the shortest reach leaves the ball out


def test_a_structure_wholly_outside_the_crop_is_at_least_the_reach(scene):
    vessel, _ = scene  # the tube along z through x = y = 0, radius 3 mm
    entry, target = [20.0, 24.0, 0.0], [20.0, 5.0, 0.0]  # 17 mm from the tube's surface
    crop_s = structure_from_mask(vessel.reference, "portal vein", around=[entry, target],
                                 reach_mm=REACH)
    (ox, oy, oz), (nz, ny, nx) = crop_s.offset, crop_s.distance.shape
    in_crop = sitk.GetArrayViewFromImage(vessel.reference)[oz:oz + nz, oy:oy + ny, ox:ox + nx]
    assert not in_crop.any()  # the crop holds no voxel of the tube
    safety = assess_path(entry, target, [crop_s])
    assert safety.clearance_mm == {"portal vein": REACH} and safety.at_least == ["portal vein"]
    assert assess_path(entry, target, [vessel]).clearance_mm["portal vein"] > REACH
    check_path(safety, margin_mm=5.0)  # at least 6 mm: clear of a 5 mm margin
    with pytest.raises(ValueError, match="distance map reaches only 6 mm.*margin 8 mm"):
        check_path(safety, margin_mm=8.0)


def test_a_cropped_map_refuses_another_path(scene):
    vessel, body = scene
    crop_s = structure_from_mask(vessel.reference, "portal vein",
                                 around=[[10.0, 24.0, 0.0], [10.0, 0.0, 0.0]], reach_mm=REACH)
    with pytest.raises(ValueError, match="'portal vein': its distance map was cropped"):
        assess_path([-10.0, 24.0, 15.0], [-10.0, 0.0, 15.0], [crop_s])
    # suggest_entries walks many paths: it needs a whole-grid map and says so
    with pytest.raises(ValueError, match="cropped"):
        suggest_entries([6.0, -10.0, 0.0], [0.0, 24.5, 0.0], [crop_s], body, radius_mm=20,
                        margin_mm=2.0, max_candidates=40)
    with pytest.raises(ValueError, match="around: point .* outside the grid"):
        structure_from_mask(vessel.reference, "v", around=[[500.0, 0, 0]], reach_mm=5.0)
    with pytest.raises(ValueError, match="reach: must be a non-negative"):
        structure_from_mask(vessel.reference, "v", around=[[0.0, 0, 0]], reach_mm=-1.0)


def test_make_plan_crops_by_default_and_matches_the_whole_volume(scene):
    from planning.plan import make_plan

    vessel, body = scene
    entry, target = [10.0, 24.0, 5.0], [8.0, -10.0, 5.0]
    cropped = make_plan(body, entry, target, [("portal vein", vessel.reference)], 5.0, body=body)
    whole = make_plan(body, entry, target, [("portal vein", vessel.reference)], 5.0, body=body,
                      reach_mm=float("inf"))
    assert cropped.safety.clearance_limit_mm == {"portal vein": 25.0}  # margin + 20 mm
    assert whole.safety.clearance_limit_mm == {}
    assert cropped.safety.clearance_mm == whole.safety.clearance_mm
    assert cropped.safety.tissue_length_mm == whole.safety.tissue_length_mm
    with pytest.raises(ValueError, match="reach: 3 mm is less than the margin 5 mm"):
        make_plan(body, entry, target, [("portal vein", vessel.reference)], 5.0, reach_mm=3.0)


def test_skin_angle_around_the_entry_equals_the_whole_body(scene):
    from planning.path_safety import skin_angle

    _, body = scene
    entry = np.array([10.0 + 24.0 * np.tan(np.radians(30)), 24.0, 0.0])
    direction = np.array([10.0, 0.0, 0.0]) - entry
    direction /= np.linalg.norm(direction)
    whole = skin_angle(body, entry, direction, crop_mm=None)
    assert skin_angle(body, entry, direction) == pytest.approx(whole, abs=1e-6)
    assert whole == pytest.approx(30.0, abs=3.0)
