"""Seed 003's 3D US - CT registration through the vessels, end to end on the phantom."""

import numpy as np
import pytest
import SimpleITK as sitk

from calib import transforms as tf
from fusion.phantoms.abdomen import make_abdomen_case
from fusion.vessel_registration import landmark_tre, register_vessels


def test_segmented_vessels_recover_us3d_from_ct_within_seed003s_error():
    # No start given: the robust multi-start; masks segmented from the images.
    case = make_abdomen_case(seed=3, breath_hold_s=1.0, size="small")
    reg = register_vessels(case.ct, case.us3d, points=1000, seed=0)
    tre = landmark_tre(reg.us3d_from_ct, case.landmarks_ct, case.landmarks_us3d)
    assert tre.mean() <= 1.32  # seed 003: 1.32 mm mean tumour-centroid error
    assert tre.max() < 2.5
    rot, _ = tf.pose_error(reg.us3d_from_ct, case.us3d_from_ct)
    assert np.degrees(rot) < 1.0
    assert tf.is_rigid(reg.us3d_from_ct)
    assert reg.cpd.start and len(reg.ct_points) == 1000 and len(reg.us_points) == 1000
    s = reg.summary()
    assert s["ct_mask"].startswith("segmented") and s["cpd"]["iterations"] == reg.cpd.iterations


def test_landmark_tre_checks_its_input():
    m = tf.transform_from_euler([0, 0, 0, 1.0, 0, 0])
    assert np.allclose(landmark_tre(m, [[0, 0, 0], [1, 1, 1]], [[1, 0, 0], [2, 1, 3]]), [0, 2])
    with pytest.raises(ValueError, match="pair up"):
        landmark_tre(m, [[0, 0, 0]], [[0, 0, 0], [1, 1, 1]])


def _tree_masks():
    """A CT vessel-tree mask and the same voxels as a US mask turned 5° and shifted: the truth."""
    grid = np.stack(np.meshgrid(*[np.arange(48.0)] * 3, indexing="ij"), axis=-1)[..., ::-1]
    inside = np.zeros((48, 48, 48), bool)  # z, y, x
    for a, b, r in (((6, 24, 24), (42, 24, 24), 3.0), ((18, 24, 24), (30, 42, 34), 2.5),
                    ((32, 24, 24), (40, 8, 10), 2.0), ((10, 24, 24), (8, 36, 12), 2.0)):
        a, b = np.array(a, float), np.array(b, float)
        s = np.clip((grid - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
        inside |= np.linalg.norm(grid - (a + s[..., None] * (b - a)), axis=-1) <= r
    ct = sitk.GetImageFromArray(inside.astype(np.uint8))
    ct.SetOrigin((-20.0, -25.0, 10.0))
    truth = tf.transform_from_euler([0.05, -0.04, 0.06, 2.0, -3.0, 1.5])  # us3d_from_ct
    us = sitk.GetImageFromArray(inside.astype(np.uint8))
    us.SetDirection(truth[:3, :3].ravel().tolist())
    us.SetOrigin(tf.apply(truth, np.array([ct.GetOrigin()]))[0].tolist())
    return ct, us, truth


def test_the_partial_engines_are_passed_through_and_agree():
    ct, us, truth = _tree_masks()
    found = {}
    for engine in ("sparse", "dense"):
        reg = register_vessels(ct, us, ct, us, points=400, method="partial", init=np.eye(4),
                               engine=engine, device="cpu", checks=1, threads=1)
        last = reg.cpd.stages[-1]["stage"]
        assert last.startswith("sparse") if engine == "sparse" else last == "400x400"
        rot, trans = tf.pose_error(reg.us3d_from_ct, truth)
        assert np.degrees(rot) < 0.5 and trans < 0.5, (engine, np.degrees(rot), trans)
        found[engine] = reg.us3d_from_ct
    assert np.degrees(tf.rotation_error(found["sparse"][:3, :3], found["dense"][:3, :3])) < 0.05
    assert np.allclose(found["sparse"][:3, 3], found["dense"][:3, 3], atol=0.05)


def test_the_engine_is_checked_before_any_work():
    blank = sitk.Image(8, 8, 8, sitk.sitkUInt8)  # no vessels: segmenting would fail
    with pytest.raises(ValueError, match="engine: expected one of auto, sparse, dense"):
        register_vessels(blank, blank, method="partial", engine="fast")
    with pytest.raises(ValueError, match="method 'torch' has none"):
        register_vessels(blank, blank, method="torch", engine="dense")
