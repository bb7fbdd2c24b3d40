"""``usnav phantom abdomen``, ``usnav register vessels``, ``usnav register points``."""

import json

import numpy as np
import pytest

from calib import transforms as tf
from calib.io import read_transform
from fusion.pointsets import read_points, write_points
from planning.cli import main


@pytest.fixture(scope="module")
def case_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("abdomen") / "case"
    assert main(["phantom", "abdomen", "--out", str(out), "--size", "small", "--seed", "7",
                 "--breath-hold", "2"]) == 0
    return out


def test_phantom_command_writes_the_case(case_dir):
    doc = json.loads((case_dir / "case.json").read_text())
    assert doc["seed"] == 7 and doc["breath_hold_s"] == 2.0
    assert np.linalg.norm(doc["breathing"]["displacement_mm"]) == pytest.approx(
        np.linalg.norm([15.0, 7.5, 10.0]))  # eq. 7 at t = T/2: the full amplitude
    for name in doc["files"].values():
        assert (case_dir / name).is_file()


def test_register_vessels_with_given_masks(case_dir, tmp_path, capsys):
    out = tmp_path / "us3d_from_ct.json"
    tfm = tmp_path / "us3d_from_ct.tfm"
    rc = main(["register", "vessels", "--ct", str(case_dir / "ct.nrrd"),
               "--us3d", str(case_dir / "us3d.nrrd"),
               "--ct-mask", str(case_dir / "ct_vessels.nrrd"),
               "--us-mask", str(case_dir / "us3d_vessels.nrrd"), "--points", "1000",
               "--checks", "1",
               "--us-reference-mask", str(case_dir / "us3d_vessels.nrrd"),
               "--ct-landmarks", str(case_dir / "landmarks_ct.mrk.json"),
               "--us-landmarks", str(case_dir / "landmarks_us3d.mrk.json"),
               "--out", str(out), "--transform-out", str(tfm)])
    assert rc == 0
    printed = capsys.readouterr()
    assert "landmark TRE" in printed.out and "confidence: " in printed.out
    assert "aligned the centroids" in printed.err
    doc = json.loads(out.read_text())
    truth = read_transform(case_dir / "us3d_from_ct.tfm")
    found = read_transform(out)
    assert np.allclose(read_transform(tfm), found, atol=1e-9)
    assert doc["metadata"]["landmark_tre_mm"]["mean"] <= 1.32
    assert doc["metadata"]["ct_mask"] == "given"
    cpd = doc["metadata"]["cpd"]
    assert cpd["method"] == "partial" and cpd["start"].startswith("multi-start:")
    assert "centroids" in cpd["confidence"]["note"]  # no --init: the starts aligned them
    assert doc["metadata"]["us_dice"] == 1.0
    lm_ct = read_points(case_dir / "landmarks_ct.mrk.json")
    assert np.mean(np.linalg.norm(tf.apply(found, lm_ct) - tf.apply(truth, lm_ct), axis=1)) \
        == pytest.approx(doc["metadata"]["landmark_tre_mm"]["mean"])


def test_register_points_writes_the_named_fields(tmp_path, rng):
    t = rng.uniform(0, 6 * np.pi, 400)
    fixed = np.column_stack([25 * np.cos(t), 15 * np.sin(t), 4 * t]) + rng.normal(0, 1, (400, 3))
    truth = tf.transform_from_euler([0.1, 0.05, -0.08, 3, 2, -1])
    moving = tf.apply(tf.invert(truth), fixed) + rng.normal(0, 0.2, fixed.shape)
    write_points(tmp_path / "fixed.xyz", fixed)
    write_points(tmp_path / "moving.csv", moving)
    out = tmp_path / "result.json"
    rc = main(["register", "points", "--fixed", str(tmp_path / "fixed.xyz"), "--moving",
               str(tmp_path / "moving.csv"), "--starts", "centroid", "--w", "0.1", "--out",
               str(out), "--moved-out", str(tmp_path / "moved.ply"), "--quiet"])
    assert rc == 0
    doc = json.loads(out.read_text())
    for key in ("fixed_from_moving", "scale", "sigma2", "iterations", "seconds", "method"):
        assert key in doc
    assert doc["method"] == "partial" and doc["scale"] == 1.0
    assert doc["start"] == "multi-start:centroid" and doc["confidence"]["trustworthy"]
    rot, trans = tf.pose_error(np.array(doc["fixed_from_moving"]), truth)
    assert np.degrees(rot) < 0.2 and trans < 0.2
    assert np.allclose(read_transform(out), doc["fixed_from_moving"])
    assert np.allclose(read_points(tmp_path / "moved.ply"), tf.apply(truth, moving), atol=0.3)


def test_register_points_plain_cpd_and_its_help(tmp_path, rng, capsys):
    t = rng.uniform(0, 6 * np.pi, 300)
    fixed = np.column_stack([25 * np.cos(t), 15 * np.sin(t), 4 * t]) + rng.normal(0, 1, (300, 3))
    truth = tf.transform_from_euler([0.1, 0.05, -0.08, 3, 2, -1])
    write_points(tmp_path / "fixed.xyz", fixed)
    write_points(tmp_path / "moving.xyz", tf.apply(tf.invert(truth), fixed))
    np.savetxt(tmp_path / "init.txt", np.eye(4))
    out = tmp_path / "plain.json"
    assert main(["register", "points", "--fixed", str(tmp_path / "fixed.xyz"), "--moving",
                 str(tmp_path / "moving.xyz"), "--method", "torch", "--init",
                 str(tmp_path / "init.txt"), "--out", str(out), "--quiet"]) == 0
    doc = json.loads(out.read_text())
    assert doc["method"] == "torch" and doc["confidence"] is None and doc["start"] == "init"
    assert "centroids" not in capsys.readouterr().err  # a start was given
    with pytest.raises(SystemExit):
        main(["register", "points", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "overlap only partly" in text and "48 starts" in text and "partial (default)" in text


def test_bad_input_is_one_line_and_exit_1(case_dir, tmp_path, capsys):
    (tmp_path / "nan.xyz").write_text("1 2 3\n4 nan 6\n7 8 9\n")
    write_points(tmp_path / "ok.xyz", np.random.default_rng(0).normal(size=(20, 3)))
    cases = [
        (["register", "points", "--fixed", str(tmp_path / "nan.xyz"), "--moving",
          str(tmp_path / "ok.xyz")], "NaN"),
        (["register", "points", "--fixed", str(tmp_path / "missing.xyz"), "--moving",
          str(tmp_path / "ok.xyz")], "no such file"),
        (["register", "points", "--fixed", str(tmp_path / "ok.xyz"), "--moving",
          str(tmp_path / "ok.xyz"), "--w", "1.5"], "w: outlier weight"),
        (["register", "points", "--fixed", str(tmp_path / "ok.xyz"), "--moving",
          str(tmp_path / "ok.xyz"), "--scale"], "--scale: not with --method partial"),
        (["register", "vessels", "--ct", str(case_dir / "ct.nrrd"), "--us3d",
          str(case_dir / "us3d.nrrd"), "--us-mask", str(case_dir / "ct_vessels.nrrd")],
         "geometry does not match"),
        (["register", "vessels", "--ct", str(tmp_path / "none.nrrd"), "--us3d",
          str(case_dir / "us3d.nrrd")], "no such CT"),
        (["phantom", "abdomen", "--out", str(tmp_path / "x"), "--size", "small",
          "--tumours", "0"], "n_tumours"),
    ]
    for argv, message in cases:
        assert main(argv) == 1, argv
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, (argv, err)


def test_bench_rows_compare_pycpd_and_ours_on_the_same_points(rng):
    from fusion.bench.cpd import _pair_rows

    t = rng.uniform(0, 6 * np.pi, 300)
    fixed = np.column_stack([25 * np.cos(t), 15 * np.sin(t), 4 * t]) + rng.normal(0, 1, (300, 3))
    truth = tf.transform_from_euler([0.05, 0.02, -0.04, 2, 1, -1])
    moving = tf.apply(tf.invert(truth), fixed) + rng.normal(0, 0.2, fixed.shape)
    rows, ours = _pair_rows("synthetic", fixed, moving, np.eye(4), False, 0.1, 1,
                            lambda m: tf.pose_error(m, truth)[1])
    assert rows[1]["iterations"] == ours.iterations  # pycpd does the same work
    assert [r["method"] for r in rows] == ["torch", "pycpd"]
    assert rows[1]["max |Δ| to ours mm"] < 0.01
    assert rows[1]["ours faster ×"] > 1.0
    assert rows[0]["error mm"] < 0.1
