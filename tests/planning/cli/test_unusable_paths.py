"""Issue 19 items 4 and 9: unusable ``--out`` targets fail at once; bad inputs name flag and file.

Every command that writes checks its outputs with ``calib.io.check_output``
before any work: a FIFO, a device, a folder or an unwritable folder is one
line on stderr naming the flag and the path, exit status 1, and the target is
left as it was. Inputs that are folders say so, with the flag.
"""

import json
import os
import stat
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from calib import transforms as tf
from calib.io.transform_files import write_matrix
from calib.sim.tracking import simulate_pivot
from fusion.pointsets import write_points
from planning.cli import main

UNWRITABLE = "/proc/sys/kernel/usnav-out.json"  # os.access says no, even for root


def _fails(capsys, argv, *words):
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err.strip()
    assert code == 1, err
    lines = err.splitlines()
    assert len(lines) == 1 and "Traceback" not in err and "Errno" not in err, err
    for w in words:
        assert str(w) in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def fifo(tmp_path):
    path = tmp_path / "out" / "pipe.json"
    path.parent.mkdir()
    os.mkfifo(path)
    yield path
    assert stat.S_ISFIFO(os.stat(path).st_mode), "the FIFO was replaced"
    assert sorted(os.listdir(path.parent)) == ["pipe.json"], "something was left behind"


@pytest.fixture(scope="module")
def ct(tmp_path_factory):
    d = tmp_path_factory.mktemp("ct")
    img = sitk.GetImageFromArray(np.full((20, 30, 30), 40, np.int16))
    img.SetOrigin((-15.0, -15.0, -10.0))
    sitk.WriteImage(img, str(d / "ct.nrrd"))
    return d / "ct.nrrd"


# ---------------------------------------------------------------- item 4: outputs


def test_plan_out_fifo_is_refused_and_kept(ct, fifo, capsys):
    line = _fails(capsys, ["plan", "--ct", ct, "--entry", "0,10,0", "--target", "0,0,0",
                           "--out", fifo], "--out", fifo, "FIFO", "not a regular file")
    assert line.startswith("usnav plan: error: --out ")


@pytest.mark.parametrize("flag", ["--out", "--markups-out", "--figure"])
def test_plan_outputs_are_checked_before_the_ct_is_read(tmp_path, flag, capsys):
    # the CT does not exist: the output is refused first, not after reading and planning
    _fails(capsys, ["plan", "--ct", tmp_path / "none.nrrd", "--entry", "0,10,0", "--target",
                    "0,0,0", flag, UNWRITABLE], flag, UNWRITABLE, "not writable")


def test_plan_out_device_is_refused(ct, null_device, capsys):
    _fails(capsys, ["plan", "--ct", ct, "--entry", "0,10,0", "--target", "0,0,0",
                    "--out", null_device], f"--out {null_device}", "character device")
    assert stat.S_ISCHR(os.stat(null_device).st_mode)


def test_calibrate_pivot_out_fifo_is_refused_and_kept(tmp_path, fifo, capsys):
    src = tmp_path / "poses.json"
    src.write_text(json.dumps(simulate_pivot(10, seed=1).poses.tolist()))
    _fails(capsys, ["calibrate", "pivot", "--poses", src, "--out", fifo],
           "usnav calibrate: error: --out", fifo, "FIFO")


def test_calibrate_pivot_out_in_unwritable_folder(tmp_path, capsys):
    src = tmp_path / "poses.json"
    src.write_text(json.dumps(simulate_pivot(10, seed=1).poses.tolist()))
    _fails(capsys, ["calibrate", "pivot", "--poses", src, "--out", UNWRITABLE],
           "--out", UNWRITABLE, "not writable")


def test_register_slice_out_fifo_is_refused_before_reading(tmp_path, fifo, capsys):
    _fails(capsys, ["register", "slice", "--us3d", tmp_path / "none.nrrd", "--us2d",
                    tmp_path / "none.mha", "--out", fifo], "--out", fifo, "FIFO")


def test_register_points_out_fifo(tmp_path, fifo, capsys):
    pts = np.random.default_rng(0).normal(size=(30, 3)) * 10
    write_points(tmp_path / "a.xyz", pts)
    _fails(capsys, ["register", "points", "--fixed", tmp_path / "a.xyz", "--moving",
                    tmp_path / "a.xyz", "--out", fifo, "--quiet"], "--out", fifo, "FIFO")


def test_phantom_out_fifo_is_refused_before_simulating(fifo, capsys):
    _fails(capsys, ["phantom", "femur", "--out", fifo, "--size", "tiny", "--slices", "3"],
           "--out", fifo, "FIFO", "expected a folder")


def test_session_create_out_unwritable(tmp_path, capsys):
    _fails(capsys, ["session", "create", "--out", "/proc/sys/kernel/usnav-session", "--us3d",
                    tmp_path / "none.nrrd", "--us3d-from-ct", "t", "--if-from-us2d", "t",
                    "--pb-from-ib", "t", "--image-size", "10x10", "--spacing", "0.3"],
           "--out /proc/sys/kernel/usnav-session", "not writable")


def test_demo_out_device(null_device, capsys):
    _fails(capsys, ["demo", "--out", null_device, "--size", "small"],
           f"--out {null_device}", "character device", "expected a folder")


def test_bench_out_fifo_is_refused_before_the_benchmark(fifo, capsys):
    _fails(capsys, ["bench", "cpd", "--quick", "--out", fifo], "--out", fifo, "FIFO")


# ---------------------------------------------------------------- item 9: inputs


def test_register_slice_non_rigid_init_transform_names_flag_and_file(tmp_path, capsys):
    vol = sitk.GetImageFromArray(np.random.default_rng(0).random((12, 16, 16)).astype(np.float32))
    sitk.WriteImage(vol, str(tmp_path / "us3d.nrrd"))
    img = sitk.GetImageFromArray(np.random.default_rng(1).random((16, 16)).astype(np.float32))
    img.SetSpacing((0.5, 0.5))
    sitk.WriteImage(img, str(tmp_path / "us2d.mha"))
    scaled = tf.make_transform(np.diag([2.0, 1.0, 1.0]), [0, 0, 0])
    write_matrix(tmp_path / "init.txt", scaled)
    out = tmp_path / "result.json"
    line = _fails(capsys, ["register", "slice", "--us3d", tmp_path / "us3d.nrrd", "--us2d",
                           tmp_path / "us2d.mha", "--init-transform", tmp_path / "init.txt",
                           "--out", out, "--device", "cpu"],
                  f"--init-transform {tmp_path / 'init.txt'}", "not a rigid transform")
    assert "error: transform:" not in line
    assert not out.exists()


def test_register_fuse_non_rigid_names_flag_and_file(tmp_path, capsys):
    write_matrix(tmp_path / "a.txt", tf.make_transform(np.diag([1.0, 3.0, 1.0]), [0, 0, 0]))
    write_matrix(tmp_path / "b.txt", np.eye(4))
    _fails(capsys, ["register", "fuse", "--us2d-from-us3d", tmp_path / "a.txt",
                    "--us3d-from-ct", tmp_path / "b.txt"],
           f"--us2d-from-us3d {tmp_path / 'a.txt'}", "not a rigid transform")


@pytest.mark.parametrize("which", ["--fixed", "--moving"])
def test_register_points_folder_input_says_folder(tmp_path, which, capsys):
    write_points(tmp_path / "a.xyz", np.random.default_rng(0).normal(size=(30, 3)))
    folder = tmp_path / "points.xyz"
    folder.mkdir()
    files = {"--fixed": tmp_path / "a.xyz", "--moving": tmp_path / "a.xyz", which: folder}
    out = tmp_path / "result.json"
    line = _fails(capsys, ["register", "points", "--fixed", files["--fixed"], "--moving",
                           files["--moving"], "--out", out, "--quiet"],
                  f"{which} {folder}", "is a folder, not a file")
    assert "no such file" not in line
    assert not out.exists()


@pytest.mark.parametrize("command", ["volume", "femur"])
def test_reconstruct_sequence_folder_says_folder(tmp_path, command, capsys):
    folder = tmp_path / "scan.igs.mha"
    folder.mkdir()
    write_matrix(tmp_path / "p.txt", np.diag([0.2, 0.2, 0.2, 1.0]))
    out = tmp_path / ("v.mha" if command == "volume" else "f.stl")
    line = _fails(capsys, ["reconstruct", command, "--sequence", folder, "--image-to-probe",
                           tmp_path / "p.txt", "--out", out],
                  f"--sequence {folder}", "is a folder, not a file")
    assert "no such file" not in line
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == [
        "p.txt", "scan.igs.mha"]


def test_reconstruct_volume_out_fifo(tmp_path, capsys):
    path = Path(tmp_path) / "v.mha"
    os.mkfifo(path)
    _fails(capsys, ["reconstruct", "volume", "--sequence", tmp_path / "none.igs.mha",
                    "--image-to-probe", tmp_path / "p.txt", "--out", path],
           "--out", path, "FIFO")
    assert stat.S_ISFIFO(os.stat(path).st_mode)
