"""The 3D US cut to a field holding part of the CT vessels, and the partial pipeline through it."""

import numpy as np
import pytest
import SimpleITK as sitk

from calib import transforms as tf
from fusion.phantoms.abdomen import make_abdomen_case
from fusion.phantoms.vessel_fields import cut_field, field_start
from fusion.pointsets import surface_points
from fusion.vessel_registration import landmark_tre, register_vessels


@pytest.fixture(scope="module")
def case():
    return make_abdomen_case(seed=3, breath_hold_s=1.0, size="small")


def test_the_field_holds_the_share_asked_and_keeps_the_voxels(case):
    field = cut_field(case, 0.3)
    # Counted independently: CT vessel surface points mapped by the truth into the cut grid.
    tree = tf.apply(case.us3d_from_ct, surface_points(case.ct_vessel_mask()))
    lo = np.array(field.us3d.GetOrigin())
    hi = lo + np.array(field.us3d.GetSpacing()) * (np.array(field.us3d.GetSize()) - 1)
    share = np.mean(np.all((tree >= lo) & (tree <= hi), axis=1))
    assert share == pytest.approx(0.3, abs=0.03) and field.overlap == pytest.approx(share)
    assert np.prod(field.us3d.GetSize()) < 0.5 * np.prod(case.us3d.GetSize())
    # Same frame and intensities: the cut voxel at a point is the case's voxel there.
    p = 0.5 * (lo + hi)
    a = field.us3d[field.us3d.TransformPhysicalPointToIndex(p.tolist())]
    assert a == case.us3d[case.us3d.TransformPhysicalPointToIndex(p.tolist())]
    inside = np.all((field.landmarks_us3d >= lo) & (field.landmarks_us3d <= hi), axis=1)
    assert len(field.landmarks_ct) >= 1 and inside.all()
    assert np.allclose(tf.apply(case.us3d_from_ct, field.landmarks_ct), field.landmarks_us3d)


def test_the_start_is_as_far_as_it_says(case):
    field = cut_field(case, 0.5)
    start, deg, mm = field_start(field, np.random.default_rng(4), 20.0, 20.0)
    rot, _ = tf.pose_error(start, field.us3d_from_ct)
    assert np.degrees(rot) == pytest.approx(deg, abs=1e-6) and 0 < deg <= 20
    c = field.centre_mm  # the field's centre moves by the shift alone
    assert np.linalg.norm(tf.apply(start @ tf.invert(field.us3d_from_ct), c[None])[0] - c) \
        == pytest.approx(mm, abs=1e-6)


def test_asking_for_more_than_the_field_holds_is_refused(case):
    with pytest.raises(ValueError, match="overlap: the whole US field holds"):
        cut_field(case, 0.95)


def test_partial_registration_of_a_part_field_is_right_and_trusted(case):
    # The US holds 30 % of the CT tree. Registered US-onto-CT, the confidence judges the
    # US points (all on the CT surface); CT-onto-US it found most CT points off the US
    # surface and called every such result doubtful.
    field = cut_field(case, 0.3)
    us_mask = sitk.Resample(case.us3d_vessel_mask(), field.us3d, sitk.Transform(),
                            sitk.sitkNearestNeighbor)
    init, _, _ = field_start(field, np.random.default_rng(1), 15.0, 15.0)
    reg = register_vessels(case.ct, field.us3d, case.ct_vessel_mask(), us_mask, points=800,
                           method="partial", init=init, seed=0, checks=1, threads=1)
    tre = landmark_tre(reg.us3d_from_ct, field.landmarks_ct, field.landmarks_us3d)
    assert tre.mean() < 1.0
    assert np.allclose(reg.us3d_from_ct, tf.invert(reg.cpd.fixed_from_moving))
    conf = reg.cpd.confidence
    assert conf["trustworthy"], conf["reasons"]
    assert conf["inlier_fraction"] > 0.8
