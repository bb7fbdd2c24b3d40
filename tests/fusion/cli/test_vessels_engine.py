"""``--engine`` of ``usnav register points`` / ``register vessels``: the partial method's EM."""

import json

import numpy as np
import pytest
import SimpleITK as sitk
import torch

from calib import transforms as tf
from calib.io import read_transform
from fusion.phantoms.vessel_pairs import coral_tree, make_vessel_pair
from fusion.pointsets import write_points
from planning.cli import main


@pytest.fixture(scope="module")
def pair_files(tmp_path_factory):
    # A 30 %-overlap CT/US vessel pair with its truth, started up to 20° / 20 mm from it.
    torch.set_num_threads(1)
    pair = make_vessel_pair(overlap=0.3, missing=0.3, clutter=0.1, fixed_points=900,
                            moving_points=450, seed=0, tree=coral_tree(0))
    folder = tmp_path_factory.mktemp("pair")
    write_points(folder / "ct.xyz", pair.fixed)
    write_points(folder / "us.xyz", pair.moving)
    np.savetxt(folder / "start.txt", pair.start)
    return pair, folder


def _register(folder, out, *extra):
    return main(["register", "points", "--fixed", str(folder / "ct.xyz"), "--moving",
                 str(folder / "us.xyz"), "--init", str(folder / "start.txt"), "--checks", "1",
                 "--device", "cpu", "--out", str(out), "--quiet", *extra])


def test_sparse_and_dense_engines_agree_and_find_the_truth(pair_files, tmp_path, capsys):
    pair, folder = pair_files
    docs = {}
    for engine in ("sparse", "dense", "auto"):
        assert _register(folder, tmp_path / f"{engine}.json", "--engine", engine) == 0
        docs[engine] = json.loads((tmp_path / f"{engine}.json").read_text())
        assert f"partial CPD ({docs[engine]['engine']} engine)" in capsys.readouterr().out
    assert docs["sparse"]["engine"] == "sparse" and docs["dense"]["engine"] == "dense"
    assert docs["auto"]["engine"] == "sparse"  # auto on the CPU
    # The stages say which EM ran: the sparse engine's fine stage, the dense one on all points.
    assert docs["sparse"]["stages"][-1]["stage"] == "sparse 900x450"
    assert docs["dense"]["stages"][-1]["stage"] == "900x450"
    sparse, dense = (np.array(docs[e]["fixed_from_moving"]) for e in ("sparse", "dense"))
    assert np.allclose(np.array(docs["auto"]["fixed_from_moving"]), sparse, atol=1e-9)
    rot = np.degrees(tf.rotation_error(sparse[:3, :3], dense[:3, :3]))
    moved = np.linalg.norm(tf.apply(sparse, pair.moving) - tf.apply(dense, pair.moving), axis=1)
    assert rot < 0.05 and moved.max() < 0.05
    start_rot, _ = tf.pose_error(pair.start, pair.fixed_from_moving)
    assert np.degrees(start_rot) > 5.0  # the start is well off the truth
    for m in (sparse, dense):
        rot, _ = tf.pose_error(m, pair.fixed_from_moving)
        tre = np.linalg.norm(tf.apply(m, pair.landmarks_moving) - pair.landmarks_fixed, axis=1)
        assert np.degrees(rot) < 1.2 and tre.mean() < 1.0  # 0.88° / 0.52 mm either way


def test_register_vessels_records_the_engine(tmp_path):
    # Three tubes as the CT mask; the same voxels, turned 3° and shifted, as the US one.
    zyx = np.stack(np.meshgrid(*[np.arange(40.0)] * 3, indexing="ij"), axis=-1)
    inside = np.zeros((40, 40, 40), bool)
    for a, b, r in (((20, 20, 4), (20, 20, 36), 3.0), ((20, 20, 14), (30, 36, 26), 2.5),
                    ((20, 20, 28), (6, 8, 34), 2.0)):
        a, b = np.array(a, float), np.array(b, float)
        s = np.clip((zyx - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
        inside |= np.linalg.norm(zyx - (a + s[..., None] * (b - a)), axis=-1) <= r
    truth = tf.transform_from_euler([0.03, -0.04, 0.05, 2.0, -1.5, 1.0])  # us3d_from_ct
    ct, us = (sitk.GetImageFromArray(inside.astype(np.uint8)) for _ in range(2))
    us.SetDirection(truth[:3, :3].ravel().tolist())
    us.SetOrigin(truth[:3, 3].tolist())
    sitk.WriteImage(ct, str(tmp_path / "ct.nrrd"))
    sitk.WriteImage(us, str(tmp_path / "us.nrrd"))
    np.savetxt(tmp_path / "start.txt", np.eye(4))
    out = tmp_path / "us3d_from_ct.json"
    assert main(["register", "vessels", "--ct", str(tmp_path / "ct.nrrd"), "--us3d",
                 str(tmp_path / "us.nrrd"), "--ct-mask", str(tmp_path / "ct.nrrd"), "--us-mask",
                 str(tmp_path / "us.nrrd"), "--points", "300", "--checks", "1", "--init",
                 str(tmp_path / "start.txt"), "--engine", "dense", "--device", "cpu",
                 "--out", str(out)]) == 0
    cpd = json.loads(out.read_text())["metadata"]["cpd"]
    assert cpd["engine"] == "dense" and cpd["stages"][-1]["stage"] == "300x300"
    rot, trans = tf.pose_error(read_transform(out), truth)
    assert np.degrees(rot) < 0.5 and trans < 0.5


def test_bad_engine_is_refused_by_the_parser(tmp_path, capsys):
    for what, files in (("points", ["--fixed", "a.xyz", "--moving", "b.xyz"]),
                        ("vessels", ["--ct", "ct.nrrd", "--us3d", "us.nrrd"])):
        with pytest.raises(SystemExit) as stop:
            main(["register", what, *files, "--engine", "fast"])
        assert stop.value.code == 2
        assert "--engine: invalid choice: 'fast'" in capsys.readouterr().err


def test_engine_without_the_partial_method_is_one_line_and_exit_1(pair_files, tmp_path, capsys):
    _, folder = pair_files
    cases = [
        (["register", "points", "--fixed", str(folder / "ct.xyz"), "--moving",
          str(folder / "us.xyz"), "--method", "torch", "--engine", "dense"],
         "--engine dense: only with --method partial; --method torch has no engines"),
        # Refused before the volumes are read (these do not exist).
        (["register", "vessels", "--ct", str(tmp_path / "none.nrrd"), "--us3d",
          str(tmp_path / "none.nrrd"), "--method", "pycpd", "--engine", "sparse"],
         "--engine sparse: only with --method partial; --method pycpd has no engines"),
    ]
    for argv, message in cases:
        assert main(argv + ["--out", str(tmp_path / "out.json")]) == 1, argv
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, (argv, err)
    assert not (tmp_path / "out.json").exists()


def test_help_says_what_each_engine_is(capsys):
    with pytest.raises(SystemExit):
        main(["register", "vessels", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "auto (default): sparse on the CPU, dense on a GPU" in text
    assert "sparse: the CPU k-d tree E-step" in text and "dense: the torch engine" in text
