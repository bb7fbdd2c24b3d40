import json

import numpy as np
import SimpleITK as sitk

from calib.io.markups import read_markups
from calib.io.transform_files import read_itk_transform, read_transforms_json
from planning.cli import demo


def test_demo_runs_the_whole_chain_against_ground_truth_and_writes_its_outputs(tmp_path):
    results = demo.run_demo(seed=3, out=tmp_path, progress=False)
    failed = [r.stage for r in results if not r.ok]
    assert not failed, failed
    stages = " ".join(r.stage for r in results)
    for name in ("probe calibration", "dual-arm", "needle TCP", "3D US–CT", "2D US–3D US",
                 "plan on the CT", "robot pose", "simulated puncture"):
        assert name in stages
    table = demo.format_results(results)
    assert table.count("\n") == len(results) + 1

    # The files other tools read: volumes, transforms, the plan, markups and figures.
    for name in ("phantom/ct.nrrd", "phantom/us3d.nrrd", "us2d.mha", "chain.json",
                 "us3d_from_ct.tfm", "us2d_from_us3d.tfm", "plan.json", "plan.mrk.json",
                 "plan.png", "slice_registration.png", "puncture.png", "puncture.json"):
        assert (tmp_path / name).is_file(), name
    chain = read_transforms_json(tmp_path / "chain.json")
    assert np.allclose(read_itk_transform(tmp_path / "us3d_from_ct.tfm"), chain["us3d_from_ct"])
    plan = json.loads((tmp_path / "plan.json").read_text())
    points, labels = read_markups(tmp_path / "plan.mrk.json")
    assert labels == ["entry", "target"]
    assert np.allclose(points, [plan["entry"], plan["target"]])
    assert plan["robot"]["urscript"].startswith("movel(p[")
    image = sitk.ReadImage(str(tmp_path / "us2d.mha"))
    assert image.GetSpacing() == (0.25, 0.25)
    punctures = json.loads((tmp_path / "puncture.json").read_text())["punctures"]
    assert all(p["error_mm"] < p["error_without_2d_update_mm"] for p in punctures)


def test_paired_point_stage_would_catch_a_broken_registration(monkeypatch):
    """The stage's check is real: a registration that ignores rotation fails it."""
    from calib.registration import PointRegistration

    def translation_only(moving, fixed, **_):
        t = np.mean(fixed, axis=0) - np.mean(moving, axis=0)
        m = np.eye(4)
        m[:3, 3] = t
        res = np.linalg.norm(moving + t - fixed, axis=1)
        return PointRegistration(m, float(np.sqrt(np.mean(res**2))), res)

    # the stage imports it when it runs (usnav builds its parser without calib.registration)
    monkeypatch.setattr("calib.registration.paired_point_registration", translation_only)
    result = demo.stage_paired_points(np.random.default_rng(0))
    assert not result.ok
