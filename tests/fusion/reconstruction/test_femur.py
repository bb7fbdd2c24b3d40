"""The femur job end to end (fusion.reconstruction.pipeline) and `usnav reconstruct femur`."""

import numpy as np
import pytest
import SimpleITK as sitk

from calib.io import TrackedSequence, write_matrix, write_sequence
from fusion.phantoms.femur import make_femur_case, write_femur_case
from fusion.reconstruction.pipeline import reconstruct_femur, settings_with, surface_errors
from fusion.reconstruction.surface import facing_surface, read_mesh, surface_distances
from planning.cli import main


@pytest.fixture(scope="module")
def case():
    return make_femur_case(seed=3, size="small", n_slices=30)


@pytest.fixture(scope="module")
def result(case):
    return reconstruct_femur(case.sequence, case.probe_from_image, "Tracker")


def test_upper_surface_is_within_half_a_millimetre_of_the_truth(case, result):
    err = surface_errors(result.upper, case.surface_mesh(), case.visible_surface_points())
    assert err["mean"] < 0.5 and err["p95"] < 1.0
    assert err["coverage_1mm"] > 0.6
    assert result.frames_used == 30 and result.slices_without_bone == 0
    assert set(result.timings) >= {"prepare", "denoise", "align", "segment", "compound", "mesh"}


def test_alignment_helps_against_probe_errors_and_sway(case, result):
    truth = case.surface_mesh()
    plain = reconstruct_femur(case.sequence, case.probe_from_image, "Tracker",
                              settings_with(align=False))
    with_align = surface_errors(result.upper, truth)["mean"]
    without = surface_errors(plain.upper, truth)["mean"]
    assert with_align < without
    # the removed offsets follow the phantom's true content shifts (depth, mm)
    c = np.corrcoef(result.offsets_mm[:, 1], case.shift_mm[:, 1])[0, 1]
    assert c > 0.5


def test_femur_command_writes_mesh_volume_and_report(tmp_path, capsys):
    files = write_femur_case(make_femur_case(seed=4, size="tiny", n_slices=12), tmp_path / "scan")
    out = tmp_path / "bone.ply"
    rc = main(["reconstruct", "femur", "--sequence", str(files["sequence"]), "--image-to-probe",
               str(files["image_to_probe"]), "--out", str(out), "--volume-out",
               str(tmp_path / "vol.nrrd"), "--report", str(tmp_path / "report.png")])
    assert rc == 0
    text = capsys.readouterr().out
    assert "12 of 12 slices" in text and "stages (s)" in text
    mesh = read_mesh(out)
    # LPS world frame: the mesh's upper part (facing the probe, −y) lies on the true surface
    # written beside the scan
    upper = facing_surface(mesh, [0.0, -1.0, 0.0], 0.5)
    d = surface_distances(upper, read_mesh(files["surface"]))
    assert np.median(d) < 0.3
    vol = sitk.ReadImage(str(tmp_path / "vol.nrrd"))
    assert vol.GetPixelID() == sitk.sitkUInt8 and min(vol.GetSize()) > 10
    assert (tmp_path / "report.png").stat().st_size > 10_000


def _write(tmp_path, seq):
    path = tmp_path / "s.igs.mha"
    write_sequence(path, seq)
    write_matrix(tmp_path / "p.txt", np.diag([0.3, 0.3, 0.3, 1.0]))
    return path


def test_empty_sequence_is_refused():
    seq = TrackedSequence(frames=np.zeros((0, 8, 8), np.uint8),
                          transforms={"ProbeToTrackerTransform": np.zeros((0, 4, 4))})
    with pytest.raises(ValueError, match="no frames"):
        reconstruct_femur(seq, np.eye(4))


@pytest.mark.parametrize("kind", ["no poses", "no calibration"])
def test_femur_command_errors_are_one_line_and_write_nothing(tmp_path, capsys, kind):
    if kind == "no poses":
        seq = TrackedSequence(frames=np.zeros((3, 8, 8), np.uint8),
                              transforms={"ProbeToTrackerTransform": np.full((3, 4, 4), np.nan)},
                              statuses={"ProbeToTrackerTransform": ["INVALID"] * 3})
    else:
        seq = TrackedSequence(frames=np.zeros((3, 8, 8), np.uint8),
                              transforms={"ProbeToTrackerTransform": np.repeat(
                                  np.eye(4)[None], 3, axis=0)})
    seq_path = _write(tmp_path, seq)
    args = ["reconstruct", "femur", "--sequence", str(seq_path), "--out",
            str(tmp_path / "f.stl"), "--report", str(tmp_path / "r.png")]
    if kind == "no poses":
        args += ["--image-to-probe", str(tmp_path / "p.txt")]
    rc = main(args)
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1
    assert {"no poses": "without poses", "no calibration": "image-to-probe"}[kind] in err
    assert not (tmp_path / "f.stl").exists() and not (tmp_path / "r.png").exists()
