import json

import numpy as np
import pytest

from calib.io.sequence import TrackedSequence, write_sequence
from calib.pose_table import pair_poses, parse_point, read_points, read_poses, read_table
from calib.sim.tracking import simulate_hand_eye
from calib.transforms import quaternion_from_transform, rotvec_from_transform


@pytest.fixture
def poses():
    return simulate_hand_eye(6, seed=1).base_from_flange


def test_csv_rotation_vectors_in_metres(tmp_path, poses):
    rows = [np.r_[p[:3, 3] / 1000.0, rotvec_from_transform(p)[3:]] for p in poses]
    path = tmp_path / "ur.csv"
    np.savetxt(path, rows, delimiter=";", header="x;y;z;rx;ry;rz", comments="")
    got = read_poses(path, units="m")
    assert np.allclose(got.poses, poses, atol=1e-9)
    assert got.labels[0] == "row 1"


def test_csv_quaternions_space_separated(tmp_path, poses):
    rows = [np.r_[p[:3, 3], quaternion_from_transform(p)] for p in poses]
    path = tmp_path / "q.txt"
    np.savetxt(path, rows)
    assert np.allclose(read_poses(path).poses, poses, atol=1e-9)


def test_json_transforms_mapping(tmp_path, poses):
    path = tmp_path / "t.json"
    path.write_text(json.dumps({f"flange_{i}": p.tolist() for i, p in enumerate(poses)}))
    got = read_poses(path)
    assert got.labels == [f"flange_{i}" for i in range(6)]
    assert np.allclose(got.poses, poses)


def test_table_errors_name_the_row(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text("x,y,z\n1,2,3\n4,5\n")
    with pytest.raises(ValueError, match=r"p.csv: row 3: 2 numbers, expected 3"):
        read_table(path, (3,))
    path.write_text("1,2,3\n4,nan,6\n")
    with pytest.raises(ValueError, match="data row 2 contains NaN"):
        read_table(path, (3,))
    path.write_text("1,2,3\n4,five,6\n")
    with pytest.raises(ValueError, match="row 2: not a number"):
        read_table(path, (3,))


def test_sequence_transform_computed_and_invalid_frames_skipped(tmp_path, poses):
    n = len(poses)
    ref = np.tile(np.eye(4), (n, 1, 1))
    ref[:, 0, 3] = 100.0
    status = np.array(["OK"] * n, dtype=object)
    status[2] = "INVALID"
    seq = TrackedSequence(frames=np.zeros((n, 2, 2), np.uint8),
                          transforms={"ToolToTrackerTransform": ref @ poses,
                                      "ReferenceToTrackerTransform": ref},
                          statuses={"ReferenceToTrackerTransform": status})
    path = tmp_path / "s.seq.nrrd"
    write_sequence(path, seq)
    got = read_poses(path, "ToolToReference")  # "Tool" starts with "To": split correctly
    assert got.labels == ["frame 0", "frame 1", "frame 3", "frame 4", "frame 5"]
    assert np.allclose(got.poses, poses[[0, 1, 3, 4, 5]], atol=1e-9)
    assert got.skipped[0]["pose"] == "frame 2" and "INVALID" in got.skipped[0]["reason"]
    with pytest.raises(ValueError, match="holds 2 transforms"):
        read_poses(path)
    with pytest.raises(ValueError, match="no transform NeedleToReferenceTransform"):
        read_poses(path, "NeedleToReference")

    # a robot list of the same length pairs with it, dropping the skipped frame
    robot = tmp_path / "robot.json"
    robot.write_text(json.dumps(poses.tolist()))
    a, b, labels, skipped = pair_poses(read_poses(robot), got, "robot poses", "tracker poses")
    assert len(a) == len(b) == 5 and labels[2] == "pose 3" and len(skipped) == 1
    robot.write_text(json.dumps(poses[:5].tolist()))
    with pytest.raises(ValueError, match=r"counts differ \(5 robot poses, 6 tracker poses\)"):
        pair_poses(read_poses(robot), got, "robot poses", "tracker poses")


def test_points(tmp_path):
    assert np.allclose(parse_point("-1.5, 2 ,3e1"), [-1.5, 2.0, 30.0])
    with pytest.raises(ValueError, match="P1: expected three numbers, got 2"):
        parse_point("1,2", "P1")
    path = tmp_path / "p.json"
    path.write_text(json.dumps({"points": [[0, 0, 1], [0, 0, 0], [1, 0, 0]]}))
    assert read_points(path).shape == (3, 3)
