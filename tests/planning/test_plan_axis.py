"""The plan carries the needle axis and the eq. 9-11 frame in the CT, with or without a chain."""

import json

import numpy as np
import pytest
import SimpleITK as sitk

from calib import transforms as tf
from calib.frames import FrameGraph
from planning.cli import main
from planning.plan import NEEDLE_FRAME, make_plan, plan_to_dict, write_plan_json


def _image(array, spacing=(1.0, 1.0, 1.5), origin=(-30.0, -30.0, -30.0)):
    img = sitk.GetImageFromArray(array.astype(np.uint8))
    img.SetSpacing(spacing)
    img.SetOrigin(origin)
    return img


@pytest.fixture(scope="module")
def scene():
    z, y, x = np.mgrid[0:40, 0:60, 0:60]
    vessel = _image((x - 30.0) ** 2 + (y - 30.0) ** 2 <= 9.0)  # tube along z through (0, 0)
    body = _image(np.abs(y - 30.0) <= 25)
    return vessel, body


ENTRY = np.array([12.0, 24.0, -3.0])
TARGET = np.array([6.0, -4.0, 8.0])


def _check_needle(doc, entry=ENTRY, target=TARGET):
    depth = np.linalg.norm(target - entry)
    axis = (target - entry) / depth
    np.testing.assert_allclose(doc["needle_axis"], axis, atol=1e-12)
    assert doc["depth_mm"] == pytest.approx(depth)
    frame = np.array(doc["ct_from_needle"])
    assert frame.shape == (4, 4)
    tf.check_rigid(frame, "ct_from_needle")  # orthonormal, det +1, last row 0 0 0 1
    np.testing.assert_allclose(frame[:3, :3].T @ frame[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(frame[:3, :3]) == pytest.approx(1.0)
    # needle_pose's convention: origin at the entry, the needle advancing along -y
    np.testing.assert_allclose(-frame[:3, 1], axis, atol=1e-12)
    np.testing.assert_allclose(tf.apply(frame, [0.0, 0.0, 0.0])[0], entry, atol=1e-9)
    np.testing.assert_allclose(tf.apply(frame, [0.0, -depth, 0.0])[0], target, atol=1e-9)
    # eq. 11: x normal to the plane of the frame's origin (here the CT's), entry and target
    assert frame[:3, 0] @ entry == pytest.approx(0.0, abs=1e-9)
    assert frame[:3, 0] @ target == pytest.approx(0.0, abs=1e-9)
    assert "eq. 9-11" in doc["needle_frame"] and doc["needle_frame_collinear_fallback"] is False


def test_plan_without_a_chain_carries_axis_depth_and_frame(scene, tmp_path):
    vessel, body = scene
    plan = make_plan(body, ENTRY, TARGET, [("vessel", vessel)], margin_mm=2.0, body=body)
    assert plan.robot is None
    doc = plan_to_dict(plan)
    assert "robot" not in doc
    _check_needle(doc)
    write_plan_json(tmp_path / "plan.json", plan)
    written = json.loads((tmp_path / "plan.json").read_text())
    _check_needle(written)
    assert written["needle_frame"] == NEEDLE_FRAME


def test_with_a_chain_the_ct_frame_and_the_robot_pose_agree(scene):
    vessel, body = scene
    pb_from_ct = tf.transform_from_euler([0.1, 0.2, -0.3, 400, -50, 100])
    plan = make_plan(body, ENTRY, TARGET, [("vessel", vessel)], margin_mm=2.0,
                     chain=FrameGraph({"pb_from_ct": pb_from_ct}))
    doc = plan_to_dict(plan)
    _check_needle(doc)
    robot = np.array(doc["robot"]["pb_from_nt"])
    np.testing.assert_allclose(robot[:3, 3], tf.apply(pb_from_ct, ENTRY)[0], atol=1e-9)
    # the insertion axis is the same line whichever frame eq. 9-11 is applied in
    np.testing.assert_allclose(robot[:3, 1], pb_from_ct[:3, :3] @ np.array(doc["ct_from_needle"])
                               [:3, 1], atol=1e-12)


def test_usnav_plan_writes_the_needle_in_the_json(scene, tmp_path, capsys):
    vessel, body = scene
    for name, image in (("vessel", vessel), ("body", body)):
        sitk.WriteImage(image, str(tmp_path / f"{name}.nrrd"))
    rc = main(["plan", "--ct", str(tmp_path / "body.nrrd"), "--entry", "12,24,-3",
               "--target", "6,-4,8", "--structures", f"vessel={tmp_path / 'vessel.nrrd'}",
               "--margin", "2", "--out", str(tmp_path / "plan.json")])
    assert rc == 0
    assert "needle axis (CT, LPS)" in capsys.readouterr().out
    _check_needle(json.loads((tmp_path / "plan.json").read_text()))
