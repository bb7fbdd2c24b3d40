"""``usnav calibrate probe`` end to end (simulated and PLUS's recordings), its errors, the bench."""

import json

import cv2
import numpy as np
import pytest

from calib.io import read_itk_transform, write_sequence
from calib.io.phantom_files import save_phantom_json
from calib.io.sequence import TrackedSequence
from calib.io.transform_files import write_matrix
from calib.phantom import phantom_to_dict
from calib.phantoms_builtin import fcal_1_2
from calib.probe_errors import compare_probe_calibrations
from calib.sim.ultrasound import TrackingNoise, simulate_recording
from planning.cli import main


@pytest.fixture(scope="module")
def sim_files(tmp_path_factory):
    """A simulated calibration + validation pair with a JSON phantom and its registration."""
    d = tmp_path_factory.mktemp("probe")
    rec = simulate_recording(fcal_1_2(), 30, seed=41, tracking=TrackingNoise(0.05, 0.1))
    cal = rec.to_sequence()
    n = 20
    for name, sl in (("cal.igs.mha", slice(0, n)), ("val.igs.mha", slice(n, None))):
        seq = TrackedSequence(frames=cal.frames[sl], timestamps=cal.timestamps[sl],
                              transforms={k: v[sl] for k, v in cal.transforms.items()},
                              statuses={k: v[sl] for k, v in cal.statuses.items()})
        write_sequence(d / name, seq)
    save_phantom_json(d / "phantom.json", rec.phantom)
    write_matrix(d / "phantom_to_reference.txt", rec.reference_from_phantom)
    return d, rec


def _args(d, *extra):
    return ["calibrate", "probe", "--phantom", str(d / "phantom.json"),
            "--phantom-to-reference", str(d / "phantom_to_reference.txt"),
            "--calibration", str(d / "cal.igs.mha"), "--no-progress", *extra]


@pytest.mark.parametrize("method", ["linear", "lm", "five-wire", "svd"])
def test_simulated_recording_end_to_end(sim_files, tmp_path, capsys, method):
    d, rec = sim_files
    out, tfm = tmp_path / "r.json", tmp_path / "ImageToProbe.tfm"
    rc = main(_args(d, "--validation", str(d / "val.igs.mha"), "--method", method,
                    "--out", str(out), "--transform-out", str(tfm)))
    assert rc == 0, capsys.readouterr().err
    doc = json.loads(out.read_text())
    m = np.array(doc["image_to_probe"])
    err = compare_probe_calibrations(m, rec.probe_from_image, (820, 616))
    assert err["max_point_mm"] < 0.6, err
    assert doc["method"] == method and doc["frames_total"] == 20
    assert doc["frames_used"] == 20 and doc["validation_frames_used"] == 10
    assert doc["labelling"]["lateral"] == "right-to-left"
    assert doc["pre3d_mm"]["validation"]["mean"] < 0.6
    assert set(doc["pre3d_mm"]["calibration"]) == {"mean", "std", "points"}
    assert np.allclose(read_itk_transform(tfm), m, atol=1e-9)
    text = capsys.readouterr().out
    assert "PRE3D validation" in text and "wrote" in text


def test_builtin_phantom_name_and_report(sim_files, tmp_path, capsys):
    d, _ = sim_files
    png = tmp_path / "report.png"
    args = _args(d, "--report", str(png))
    args[args.index("--phantom") + 1] = "fcal-1.2"
    assert main(args) == 0, capsys.readouterr().err
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] == 616 and img.shape[1] > 820
    assert "[[" in capsys.readouterr().out          # without --out the matrix goes to stdout


def test_phantom_registered_from_divots(sim_files, tmp_path, capsys, rng):
    from calib.io import write_markups

    d, rec = sim_files
    ref = rec.reference_from_phantom
    lm = rec.phantom.landmark_positions()
    touched = lm @ ref[:3, :3].T + ref[:3, 3] + rng.normal(0, 0.05, lm.shape)
    write_markups(tmp_path / "divots.mrk.json", touched,
                  [x.name for x in rec.phantom.landmarks])
    out = tmp_path / "r.json"
    args = _args(d, "--divots", str(tmp_path / "divots.mrk.json"), "--out", str(out))
    i = args.index("--phantom-to-reference")
    del args[i:i + 2]
    assert main(args) == 0, capsys.readouterr().err
    doc = json.loads(out.read_text())
    reg = doc["inputs"]["phantom_registration"]
    assert reg["fre_mm"] < 0.1 and len(reg["divots"]) == 8
    err = compare_probe_calibrations(np.array(doc["image_to_probe"]), rec.probe_from_image,
                                     (820, 616))
    assert err["max_point_mm"] < 0.8


def _fails(capsys, args, *needles, outputs=()):
    rc = main(args)
    err = capsys.readouterr().err
    assert rc == 1
    assert err.count("\n") == 1 and err.startswith("usnav calibrate: error: ")
    for needle in needles:
        assert needle in err, err
    for p in outputs:
        assert not p.exists()
    return err


def test_no_phantom_in_view(sim_files, tmp_path, capsys, rng):
    d, rec = sim_files
    frames = np.clip(rng.rayleigh(15, (12, 616, 820)), 0, 255).astype(np.uint8)
    seq = TrackedSequence(frames=frames,
                          transforms={"ProbeToTrackerTransform": rec.tracker_from_probe[:12],
                                      "ReferenceToTrackerTransform":
                                          rec.tracker_from_reference[:12]})
    write_sequence(tmp_path / "empty.igs.mha", seq)
    outs = [tmp_path / "r.json", tmp_path / "t.tfm", tmp_path / "r.png"]
    args = _args(d, "--out", str(outs[0]), "--transform-out", str(outs[1]),
                 "--report", str(outs[2]))
    args[args.index("--calibration") + 1] = str(tmp_path / "empty.igs.mha")
    _fails(capsys, args, "empty.igs.mha", "found in 0 of 12 frames", "in view", outputs=outs)


def test_malformed_wire_in_phantom_file(sim_files, tmp_path, capsys):
    d, _ = sim_files
    doc = phantom_to_dict(fcal_1_2())
    doc["patterns"][1]["wires"][1]["back"] = [45.0, 40.0]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    out = tmp_path / "r.json"
    args = _args(d, "--out", str(out))
    args[args.index("--phantom") + 1] = str(bad)
    _fails(capsys, args, "bad.json", "wire '5:F3_j3'", "expected 3 numbers, got 2",
           outputs=[out])


def test_sequence_without_probe_transform(sim_files, tmp_path, capsys):
    d, rec = sim_files
    seq = TrackedSequence(frames=rec.frames[:12], transforms={
        "ReferenceToTrackerTransform": rec.tracker_from_reference[:12]})
    write_sequence(tmp_path / "noprobe.igs.mha", seq)
    out = tmp_path / "r.json"
    args = _args(d, "--out", str(out))
    args[args.index("--calibration") + 1] = str(tmp_path / "noprobe.igs.mha")
    _fails(capsys, args, "noprobe.igs.mha", "no ProbeToTracker or ProbeToReference transform",
           "ReferenceToTracker", outputs=[out])


def test_other_bad_input(sim_files, tmp_path, capsys):
    d, _ = sim_files
    args = _args(d, "--transform-out", str(tmp_path / "x.json"))
    _fails(capsys, args, "not an ITK transform file name")
    args = _args(d)
    i = args.index("--phantom-to-reference")
    del args[i:i + 2]
    _fails(capsys, args, "no Phantom→Reference transform", "--phantom-to-reference")
    args = _args(d)
    args[args.index("--phantom") + 1] = "no-such-phantom"
    _fails(capsys, args, "not a built-in phantom")


def test_bench_is_registered_and_simulated_rows(capsys):
    from calib.bench.probe import _simulated_rows

    with pytest.raises(SystemExit):
        main(["bench", "probe-calibration", "--help"])
    assert "--quick" in capsys.readouterr().out
    rows = _simulated_rows(quick=True, seed=0)
    free = [r for r in rows if "noise-free" in r["section"]]
    assert len(free) == 6 and all(r["max_point_error_mm"] < 0.01 for r in free)


@pytest.mark.realdata
def test_plus_fcal_recordings(shared_data, tmp_path, capsys):
    """The acceptance check of issue 3 on PLUS's data, with the default method."""
    from calib.io import read_plus_calibration_result

    folder = shared_data / "plus-fcal-1.2"
    out = tmp_path / "r.json"
    rc = main(["calibrate", "probe", "--no-progress",
               "--phantom", str(folder / "PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml"),
               "--calibration", str(folder / "fCal_Test_Calibration_3NWires.igs.mha"),
               "--validation", str(folder / "fCal_Test_Validation_3NWires.igs.mha"),
               "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    doc = json.loads(out.read_text())
    plus = read_plus_calibration_result(folder / "FreehandCalibration3NWires.results.xml")
    assert doc["method"] == "linear"
    assert doc["pre3d_mm"]["validation"]["mean"] <= 1.25
    assert doc["pre3d_mm"]["calibration"]["mean"] == pytest.approx(1.155, abs=0.01)
    cmp = compare_probe_calibrations(np.array(doc["image_to_probe"]), plus.probe_from_image,
                                     (820, 616))
    assert cmp["rotation_deg"] < 0.5 and cmp["max_point_mm"] < 1.0
    assert doc["frames_segmented"] / doc["frames_total"] >= 0.95
    assert doc["validation_frames_used"] / doc["validation_frames_total"] >= 0.95
    assert (doc["labelling"]["depth"], doc["labelling"]["lateral"]) == ("as-listed",
                                                                        "right-to-left")
