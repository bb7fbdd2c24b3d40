"""Wire dots in B-mode frames: detection, line labelling from the phantom, real PLUS frames."""

import numpy as np
import pytest

from calib.phantoms_builtin import fcal_1_2, seed003_multilayer, seed004_five_wire
from calib.sim.ultrasound import GEOMETRIES, Artefacts, simulate_recording
from calib.wire_detection import (
    SegmentationSettings,
    detect_dots_morphology,
    detect_dots_seed003,
)
from calib.wire_segmentation import (
    WireSegmenter,
    find_pattern_lines,
    pattern_layout,
)


@pytest.fixture(scope="module")
def fcal_frames():
    return simulate_recording(fcal_1_2(), 8, seed=21)


def _errors(points, truth):
    return np.linalg.norm(points - truth, axis=2)


@pytest.mark.parametrize("detector, tol", [("morphology", 2.5), ("seed003", 3.0)])
def test_simulated_frames_are_found_and_labelled(fcal_frames, detector, tol):
    seg = WireSegmenter(fcal_1_2(), SegmentationSettings(detector=detector))
    out = seg.segment_frames(fcal_frames.frames)
    assert out.found("as-listed").all() and len(out) == 8
    right = _errors(out.points("as-listed", "right-to-left"), fcal_frames.points_px)
    assert right.max() < tol                      # the comet tail biases the spots downwards
    wrong = _errors(out.points("as-listed", "left-to-right"), fcal_frames.points_px)
    assert np.median(wrong) > 50                  # the mirrored labelling is far off
    assert out.conventions() == [("as-listed", "left-to-right"), ("as-listed", "right-to-left"),
                                 ("reversed", "left-to-right"), ("reversed", "right-to-left")]


def test_clean_spots_give_subpixel_centroids():
    rec = simulate_recording(fcal_1_2(), 3, artefacts=Artefacts.none(), seed=22)
    for f in range(3):
        dots = detect_dots_morphology(rec.frames[f])
        assert len(dots) == 9
        d = np.linalg.norm(rec.points_px[f][:, None] - dots[None, :, :2], axis=2).min(axis=1)
        assert d.max() < 0.3


def test_seed003_layers_and_shared_wires():
    phantom = seed003_multilayer()
    layout = pattern_layout(phantom)
    assert layout.sizes == (3, 5, 5, 5) and np.allclose(layout.gaps_mm, 20.0)
    assert np.allclose(layout.widths_mm, (20, 40, 40, 40))
    rec = simulate_recording(phantom, 4, geometry=GEOMETRIES["seed003"], seed=23,
                             slide_fraction=0.5, min_separation_mm=4.0)
    seg = WireSegmenter(phantom, SegmentationSettings(spacing_mm=0.25, detector="seed003",
                                                      collinear_max_distance_mm=1.0))
    out = seg.segment_frames(rec.frames)
    assert out.found("as-listed").all()
    assert not out.found("reversed").any()        # 3-5-5-5 does not read backwards
    err = _errors(out.points("as-listed", "right-to-left"), rec.points_px)
    assert err.max() < 2.0


def test_no_phantom_in_view(rng):
    seg = WireSegmenter(fcal_1_2())
    black = np.zeros((616, 820), np.uint8)
    assert len(detect_dots_morphology(black)) == 0 and len(detect_dots_seed003(black)) == 0
    speckle = np.clip(rng.rayleigh(20, (616, 820)), 0, 255).astype(np.uint8)
    dots, matches = seg.segment(speckle)
    assert all(m is None for m in matches.values())


def test_stray_collinear_echo_is_left_out(fcal_frames):
    seg = WireSegmenter(fcal_1_2())
    dots = seg.detect(fcal_frames.frames[0])
    truth = fcal_frames.points_px[0]
    # a bright extra dot on the bottom pattern's line, between its first two wires
    stray = 0.5 * (truth[6] + truth[7])
    dots = np.vstack([dots, [stray[0], stray[1], 50.0]])
    match = find_pattern_lines(dots, seg.layout, seg.settings)
    assert match is not None
    bottom = match.lines[2][::-1]                 # right-to-left: wires 7, 8, 9
    assert np.linalg.norm(bottom - truth[6:9], axis=1).max() < 3.0


def test_settings_and_errors():
    plus = {"ApproximateSpacingMmPerPixel": 0.078, "MorphologicalOpeningBarSizeMm": 2.0,
            "ClipRectangleOrigin": (27, 27), "ClipRectangleSize": (766, 562),
            "NumberOfMaximumFiducialPointCandidates": 20, "MaxThetaDegrees": 70}
    s = SegmentationSettings.from_plus(plus, detector="seed003")
    assert s.bar_px == 26 and s.circle_px == 3 and s.clip_origin == (27, 27)
    assert s.roi(820, 616) == (27, 27, 793, 589) and s.detector == "seed003"
    with pytest.raises(ValueError, match="ThresholdImagePercent: expected a number"):
        SegmentationSettings.from_plus({"ThresholdImagePercent": "ten"})
    with pytest.raises(ValueError, match="detector"):
        SegmentationSettings(detector="magic")
    with pytest.raises(ValueError, match="spacing_mm: must be a positive number"):
        SegmentationSettings(spacing_mm=0)
    with pytest.raises(ValueError, match="has no N-wire pattern"):
        WireSegmenter(seed004_five_wire())
    with pytest.raises(ValueError, match="expected a 2D frame"):
        detect_dots_morphology(np.zeros((2, 3, 4, 5)))
    with pytest.raises(ValueError, match="leaves no search area"):
        detect_dots_morphology(np.zeros((40, 40), np.uint8))


@pytest.mark.realdata
def test_real_frames_match_plus_points(shared_data):
    from calib.io import read_plus_calibration_result, read_plus_config, read_sequence

    folder = shared_data / "plus-fcal-1.2"
    cfg = read_plus_config(folder / "PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml")
    plus = read_plus_calibration_result(folder / "FreehandCalibration3NWires.results.xml")
    seq = read_sequence(folder / "fCal_Test_Calibration_3NWires.igs.mha")
    idx = np.arange(0, 188, 9)[:20]
    seg = WireSegmenter(cfg.phantom, SegmentationSettings.from_plus(cfg.segmentation))
    out = seg.segment_frames(seq.frames[idx])
    assert out.found("as-listed").all()
    ours = out.points("as-listed", "right-to-left")
    theirs = np.array([[plus.calibration_frames[i].points[w.name][:2] for w in cfg.phantom.wires]
                       for i in idx])
    err = _errors(ours, theirs)
    assert np.median(err) < 0.15 and err.max() < 1.0
