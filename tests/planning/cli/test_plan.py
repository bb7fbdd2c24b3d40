import json
import re

import numpy as np
import pytest
import SimpleITK as sitk

from calib import transforms as tf
from calib.io.markups import read_markups, write_markups
from calib.io.transform_files import write_transforms_json
from planning.cli import main


def _image(array, path):
    img = sitk.GetImageFromArray(array)
    img.SetSpacing((1.0, 1.0, 1.5))
    img.SetOrigin((-30.0, -30.0, -30.0))
    sitk.WriteImage(img, str(path))
    return path


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    d = tmp_path_factory.mktemp("plan")
    z, y, x = np.mgrid[0:40, 0:60, 0:60]
    px, py = x - 30.0, y - 30.0
    vessel = (px**2 + py**2 <= 9.0).astype(np.uint8)
    body = (np.abs(py) <= 25).astype(np.uint8)
    ct = np.where(body > 0, 40, -1000).astype(np.int16) + 160 * vessel.astype(np.int16)
    chain = {"pb_from_ct": tf.transform_from_euler([0.1, 0.2, -0.3, 400, -50, 100]),
             "pf_from_nt": tf.make_transform(None, [0, 0, 150.0])}
    write_transforms_json(d / "chain.json", chain)
    return {"dir": d, "ct": _image(ct, d / "ct.nii.gz"),
            "vessel": _image(vessel, d / "vessel.nrrd"), "body": _image(body, d / "body.nrrd"),
            "chain": d / "chain.json", "pb_from_ct": chain["pb_from_ct"]}


def test_plan_writes_json_markups_and_figure(case, capsys):
    d = case["dir"]
    rc = main(["plan", "--ct", str(case["ct"]), "--entry", "10,24,0", "--target", "10,0,0",
               "--structures", f"portal vein={case['vessel']}", "--body", str(case["body"]),
               "--margin", "5", "--chain", str(case["chain"]), "--out", str(d / "plan.json"),
               "--markups-out", str(d / "plan.mrk.json"), "--figure", str(d / "plan.png")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "depth 24.0 mm" in out and "movel(p[" in out
    doc = json.loads((d / "plan.json").read_text())
    assert doc["depth_mm"] == pytest.approx(24.0)
    assert doc["clearance_mm"]["portal vein"] == pytest.approx(7.0, abs=0.6)
    entry_pb = tf.apply(case["pb_from_ct"], [10, 24, 0])[0]
    np.testing.assert_allclose(doc["robot"]["entry_pb"], entry_pb, atol=1e-9)
    pb_from_pf = np.array(doc["robot"]["pb_from_pf"])
    np.testing.assert_allclose(pb_from_pf[:3, 3] + 150 * pb_from_pf[:3, 2], entry_pb, atol=1e-9)
    points, labels = read_markups(d / "plan.mrk.json")
    assert labels == ["entry", "target"]
    np.testing.assert_allclose(points, [[10, 24, 0], [10, 0, 0]])
    assert (d / "plan.png").stat().st_size > 10_000


def test_plan_from_markups_in_ras(case, tmp_path, capsys):
    ras = tmp_path / "ras.mrk.json"
    write_markups(ras, np.array([[10.0, 24, 0], [10, 0, 0]]), labels=["target", "entry"][::-1],
                  coordinate_system="RAS")
    assert main(["plan", "--ct", str(case["ct"]), "--markups", str(ras)]) == 0
    assert "depth 24.0 mm" in capsys.readouterr().out
    # the same points typed as RAS on the command line are flipped to LPS
    assert main(["plan", "--ct", str(case["ct"]), "--entry", "-10,-24,0", "--target", "-10,0,0",
                 "--ras", "--out", str(tmp_path / "p.json")]) == 0
    doc = json.loads((tmp_path / "p.json").read_text())
    np.testing.assert_allclose(doc["entry"], [10, 24, 0])


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--entry", "0,24,5", "--target", "0,-20,5"], "path passes 0.0 mm from vessel"),
        (["--entry", "1,2,3", "--target", "1,2,3"], "same point"),
        (["--entry", "500,0,0", "--target", "0,0,0"], "entry: point .* outside the CT"),
        (["--entry", "1,2", "--target", "0,0,0"], "--entry: expected three numbers"),
    ],
)
def test_plan_refusals_are_one_line_and_write_nothing(case, tmp_path, capsys, extra, needle):
    out = tmp_path / "plan.json"
    rc = main(["plan", "--ct", str(case["ct"]), "--structures", str(case["vessel"]),
               "--out", str(out), *extra])
    assert rc == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert re.search(needle, err), err
    assert not out.exists()


def test_plan_bad_files(case, tmp_path, capsys):
    bad = tmp_path / "bad.mrk.json"
    bad.write_text("{not json")
    assert main(["plan", "--ct", str(case["ct"]), "--markups", str(bad)]) == 1
    assert "bad.mrk.json" in capsys.readouterr().err
    broken = tmp_path / "chain.json"
    write_transforms_json(broken, {"us3d_from_ct": np.eye(4)})
    assert main(["plan", "--ct", str(case["ct"]), "--entry", "10,24,0", "--target", "10,0,0",
                 "--chain", str(broken)]) == 1
    assert "unknown frame 'pb'" in capsys.readouterr().err
