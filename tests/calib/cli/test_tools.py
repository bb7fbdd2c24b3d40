"""``usnav calibrate ...`` end to end on simulated recordings written in every input form."""

import json

import numpy as np
import pytest

from calib.io.sequence import TrackedSequence, write_sequence
from calib.io.transform_files import read_itk_transform, read_transforms_json, write_matrix
from calib.sim.tracking import (
    simulate_dual_arm,
    simulate_four_posture,
    simulate_hand_eye,
    simulate_instrument_plane,
    simulate_pivot,
    simulate_three_point_tcp,
    simulate_trajectory_hand_eye,
)
from calib.transforms import invert, rotvec_from_transform, translation_error
from planning.cli import main


def _run(capsys, *argv):
    code = main(["calibrate", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def _one_line_error(code, err, *words):
    assert code == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in lines[0], lines[0]


def _pivot_sequence(path, s, invalid=(3, 7)):
    n = len(s.poses)
    tracker_from_ref = np.tile(np.eye(4), (n, 1, 1))
    tracker_from_ref[:, :3, 3] = [10.0, -40.0, 1500.0]
    stylus = tracker_from_ref @ s.poses  # tracker_from_stylus = tracker_from_ref · ref_from_stylus
    status = np.array(["OK"] * n, dtype=object)
    status[list(invalid)] = "INVALID"
    stylus[invalid[0]] = np.nan
    seq = TrackedSequence(frames=np.zeros((n, 2, 3), np.uint8),
                          transforms={"StylusToTrackerTransform": stylus,
                                      "ReferenceToTrackerTransform": tracker_from_ref},
                          statuses={"StylusToTrackerTransform": status})
    write_sequence(path, seq)


def test_pivot_from_a_plus_sequence(tmp_path, capsys):
    s = simulate_pivot(25, seed=1)
    seq = tmp_path / "pivot.igs.mha"
    _pivot_sequence(seq, s)
    out, tfm = tmp_path / "tip.json", tmp_path / "tip.tfm"
    code, stdout, _ = _run(capsys, "pivot", "--poses", seq, "--transform", "StylusToReference",
                           "--out", out, "--transform-out", tfm)
    assert code == 0
    assert "rms" in stdout and "mean distance" in stdout and "wrote" in stdout
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert np.allclose(doc["tip_mm"], s.tip, atol=1e-6)
    assert doc["errors"]["rms_mm"] < 1e-6 and "mean_distance_mm" in doc["errors"]
    assert len(doc["poses_used"]) == 23
    assert [r["pose"] for r in doc["poses_rejected"]] == ["frame 3", "frame 7"]
    assert "INVALID" in doc["poses_rejected"][0]["reason"]
    assert doc["validation"]["validation_rms_mm"] < 1e-6
    tip = read_transforms_json(out)["marker_from_tip"]
    assert np.allclose(read_itk_transform(tfm), tip, atol=1e-9)


@pytest.mark.parametrize("form", ["folder", "csv16", "json"])
def test_pivot_other_pose_files(tmp_path, capsys, form):
    s = simulate_pivot(12, outlier_fraction=0.25, outlier_mm=10.0, seed=2)
    if form == "folder":
        src = tmp_path / "poses"
        src.mkdir()
        for i, p in enumerate(s.poses):
            write_matrix(src / f"pose{i:03d}.txt", p)
    elif form == "csv16":
        src = tmp_path / "poses.csv"
        np.savetxt(src, s.poses.reshape(len(s.poses), 16), delimiter=",",
                   header=",".join(f"m{i}{j}" for i in range(4) for j in range(4)), comments="")
    else:
        src = tmp_path / "poses.json"
        src.write_text(json.dumps({"poses": s.poses.tolist()}))
    code, stdout, _ = _run(capsys, "pivot", "--poses", src, "--method", "robust")
    assert code == 0
    doc = json.loads(stdout)
    assert np.allclose(doc["tip_mm"], s.tip, atol=1e-6)
    assert len(doc["poses_rejected"]) == 3
    assert all("outlier" in r["reason"] for r in doc["poses_rejected"])


def test_pivot_joint_method(tmp_path, capsys):
    s = simulate_pivot(20, seed=3)
    src = tmp_path / "markers.json"
    src.write_text(json.dumps({"markers": s.marker_points.tolist(),
                               "design": s.markers.tolist()}))
    code, stdout, _ = _run(capsys, "pivot", "--poses", src, "--method", "joint")
    assert code == 0
    doc = json.loads(stdout)
    assert np.allclose(doc["tip_mm"], s.tip, atol=1e-6)
    assert doc["iterations"]["template"] < 20


def _bad_pivot_inputs(tmp_path):
    s = simulate_pivot(12, seed=4)
    cases = {}
    few = tmp_path / "few.json"
    few.write_text(json.dumps(s.poses[:2].tolist()))
    cases["few"] = (few, ["few.json", "at least 3 poses for a pivot calibration, got 2"])
    nan = s.poses.copy()
    nan[5, 0, 3] = np.nan
    nanf = tmp_path / "nan.json"
    nanf.write_text(json.dumps(nan.tolist()).replace("NaN", "NaN"))
    cases["nan"] = (nanf, ["pose 5", "NaN"])
    flat = simulate_pivot(12, max_tilt_deg=1.0, seed=4)
    flatf = tmp_path / "flat.csv"
    np.savetxt(flatf, flat.poses.reshape(12, 16), delimiter=",")
    cases["flat"] = (flatf, ["spread only", "at least 5° is needed"])
    bad = tmp_path / "bad.csv"
    bad.write_text("1,2,3\n4,5,6\n")
    cases["columns"] = (bad, ["bad.csv", "expected 6 or 7 or 16"])
    cases["missing"] = (tmp_path / "nowhere.csv", ["nowhere.csv", "no such file"])
    return cases


@pytest.mark.parametrize("case", ["few", "nan", "flat", "columns", "missing"])
def test_pivot_bad_input_one_line_and_no_files(tmp_path, capsys, case):
    src, words = _bad_pivot_inputs(tmp_path)[case]
    out, tfm = tmp_path / "o.json", tmp_path / "o.tfm"
    code, _, err = _run(capsys, "pivot", "--poses", src, "--out", out, "--transform-out", tfm)
    _one_line_error(code, err, *words)
    assert not out.exists() and not tfm.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_pivot_on_the_real_recording_refuses_a_still_stylus(shared_data, capsys):
    path = shared_data / "plus-fcal-1.2" / "fCal_Test_Calibration_3NWires.igs.mha"
    code, _, err = _run(capsys, "pivot", "--poses", path, "--transform", "StylusToReference")
    _one_line_error(code, err, "spread only 0.10°", "at least 5° is needed")


def test_tcp_three_points_and_four_postures(tmp_path, capsys):
    s = simulate_three_point_tcp(seed=1)
    pose = tmp_path / "marker.txt"
    write_matrix(pose, s.tracker_from_marker)
    pts = [",".join(f"{v:.12f}" for v in p) for p in s.points]
    code, stdout, _ = _run(capsys, "tcp", "--points", *pts, "--marker-pose", pose)
    assert code == 0
    doc = json.loads(stdout)
    got = np.array(doc["transforms"]["marker_from_tcp"]["matrix"])
    assert translation_error(got, s.marker_from_tcp) < 1e-6
    assert doc["validation"].startswith("none")

    f = simulate_four_posture(6, seed=2)
    ur = tmp_path / "ur.csv"  # UR poses: metres and rotation vectors
    rows = [rotvec_from_transform(p) for p in f.base_from_flange]
    rows = [np.r_[r[:3] / 1000.0, r[3:]] for r in rows]
    np.savetxt(ur, rows, delimiter=",", header="x,y,z,rx,ry,rz", comments="")
    out = tmp_path / "tcp.json"
    code, stdout, _ = _run(capsys, "tcp", "--postures", ur, "--units", "m", "--out", out)
    assert code == 0 and "four-posture" in stdout
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert np.allclose(doc["tcp_mm"], f.tcp, atol=1e-6)
    assert len(doc["validation"]["leave_one_out_mm"]) == 6


def test_tcp_bad_points(capsys, tmp_path):
    code, _, err = _run(capsys, "tcp", "--points", "0,0,50", "0,0,0", "0.2,0,20")
    _one_line_error(code, err, "P3", "from the P1–P2 axis")
    code, _, err = _run(capsys, "tcp", "--points", "0,0,50", "0,0,x", "10,0,20")
    _one_line_error(code, err, "P2", "is not a list of numbers")
    code, _, err = _run(capsys, "tcp", "--points", "0,0,50", "0,0,0")
    _one_line_error(code, err, "expected three points")


def test_dual_arm(tmp_path, capsys):
    s = simulate_dual_arm(5, noise_mm=0.1, seed=3)
    pairs = tmp_path / "pairs.csv"
    np.savetxt(pairs, np.hstack([s.points_ib, s.points_pb]), delimiter=",",
               header="ib_x,ib_y,ib_z,pb_x,pb_y,pb_z", comments="")
    code, stdout, _ = _run(capsys, "dual-arm", "--pairs", pairs)
    assert code == 0
    doc = json.loads(stdout)
    assert translation_error(np.array(doc["transforms"]["pb_from_ib"]["matrix"]),
                             s.pb_from_ib) < 3.0
    assert len(doc["validation"]["leave_one_out_mm"]) == 5
    mismatched = tmp_path / "bad.json"
    mismatched.write_text(json.dumps({"ib": s.points_ib.tolist(),
                                      "pb": s.points_pb[:4].tolist()}))
    out = tmp_path / "o.json"
    code, _, err = _run(capsys, "dual-arm", "--pairs", mismatched, "--out", out)
    _one_line_error(code, err, "5 in the imaging-arm base but 4")
    assert not out.exists()


def test_hand_eye_methods_and_setups(tmp_path, capsys):
    for setup in ("eye-to-hand", "eye-in-hand"):
        s = simulate_hand_eye(10, setup, seed=4)
        robot, tracker = tmp_path / f"r-{setup}.json", tmp_path / f"t-{setup}.json"
        robot.write_text(json.dumps(s.base_from_flange.tolist()))
        tracker.write_text(json.dumps(s.sensor_from_target.tolist()))
        for method in ("park", "shah"):
            code, stdout, _ = _run(capsys, "hand-eye", "--robot", robot, "--tracker", tracker,
                                   "--setup", setup, "--method", method)
            assert code == 0
            doc = json.loads(stdout)
            name = "flange_from_marker" if setup == "eye-to-hand" else "flange_from_sensor"
            x = np.array(doc["transforms"][name]["matrix"])
            assert translation_error(x, s.flange_from_mounted) < 1e-6
            assert doc["plausible"] and doc["validation"]["validation_translation_rms_mm"] < 1e-6


def test_hand_eye_trajectory_from_one_recording(tmp_path, capsys):
    s = simulate_trajectory_hand_eye(seed=5)
    order = ["x", "y", "z", "rotation"]
    robot, tracker = tmp_path / "robot", tmp_path / "tracker.json"
    robot.mkdir()
    b = np.concatenate([s.segments[k][0] for k in order])
    for i, m in enumerate(b):
        write_matrix(robot / f"{i:03d}.txt", m)
    tracker.write_text(json.dumps(np.concatenate([s.segments[k][1] for k in order]).tolist()))
    tfm = tmp_path / "x.tfm"
    code, stdout, _ = _run(capsys, "hand-eye", "--robot", robot, "--tracker", tracker,
                           "--method", "trajectory", "--transform-out", tfm)
    assert code == 0
    doc = json.loads(stdout)
    assert doc["segments"]["rotation"] == 12
    assert translation_error(read_itk_transform(tfm), s.flange_from_marker) < 1e-6


def test_hand_eye_bad_input(tmp_path, capsys):
    s = simulate_hand_eye(10, seed=6)
    robot, tracker = tmp_path / "r.json", tmp_path / "t.json"
    robot.write_text(json.dumps(s.base_from_flange.tolist()))
    tracker.write_text(json.dumps(s.sensor_from_target[:9].tolist()))
    out = tmp_path / "he.json"
    code, _, err = _run(capsys, "hand-eye", "--robot", robot, "--tracker", tracker, "--out", out)
    _one_line_error(code, err, "counts differ (10 robot poses, 9 tracker poses)")
    tracker.write_text(json.dumps(s.sensor_from_target.tolist()))
    code, _, err = _run(capsys, "hand-eye", "--robot", robot, "--tracker", tracker,
                        "--method", "trajectory", "--out", out)
    _one_line_error(code, err, "no straight move along the base x axis")
    assert not out.exists()


def test_hand_eye_implausible_result_is_flagged(tmp_path, capsys):
    s = simulate_hand_eye(15, outlier_fraction=0.3, seed=2)
    robot, tracker = tmp_path / "r.json", tmp_path / "t.json"
    robot.write_text(json.dumps(s.base_from_flange.tolist()))
    tracker.write_text(json.dumps(s.sensor_from_target.tolist()))
    code, stdout, err = _run(capsys, "hand-eye", "--robot", robot, "--tracker", tracker,
                             "--max-translation-residual", "2")
    assert code == 0 and "warning: implausible result" in err
    assert json.loads(stdout)["plausible"] is False


def test_instrument_plane(tmp_path, capsys):
    s = simulate_instrument_plane(25, blob_noise_px=0.5, seed=7)
    blobs, robot = tmp_path / "blobs.csv", tmp_path / "robot.json"
    np.savetxt(blobs, s.blobs, delimiter=",", header="u,v", comments="")
    robot.write_text(json.dumps(s.base_from_flange.tolist()))
    out, tfm = tmp_path / "ip.json", tmp_path / "ip.tfm"
    code, stdout, _ = _run(capsys, "instrument-plane", "--blobs", blobs, "--robot", robot,
                           "--out", out, "--transform-out", tfm)
    assert code == 0 and "held-out (5 poses)" in stdout
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert len(doc["poses_used"]) == 20 and len(doc["poses_validation"]) == 5
    assert doc["validation"]["mean_distance_mm"] < 1.0
    assert np.allclose(doc["pixels_per_mm"], s.pixels_per_mm, rtol=0.02)
    base_from_img = read_itk_transform(tfm)
    assert translation_error(base_from_img, invert(s.us2d_from_base)) < 5.0
    np.savetxt(blobs, s.blobs[:24], delimiter=",")
    out.unlink()
    code, _, err = _run(capsys, "instrument-plane", "--blobs", blobs, "--robot", robot,
                        "--out", out)
    _one_line_error(code, err, "counts differ (24 blobs")
    assert not out.exists()


def test_unusable_output_name_is_refused_before_work(tmp_path, capsys):
    s = simulate_pivot(10, seed=1)
    src = tmp_path / "p.json"
    src.write_text(json.dumps(s.poses.tolist()))
    code, _, err = _run(capsys, "pivot", "--poses", src, "--transform-out", tmp_path / "t.xyz")
    _one_line_error(code, err, "not an ITK transform file name")
    code, _, err = _run(capsys, "pivot", "--poses", src, "--out", tmp_path / "no" / "o.json")
    _one_line_error(code, err, "does not exist")
