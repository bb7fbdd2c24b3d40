"""Probe-calibration solvers and error measures against simulated truth and PLUS's own result."""

import numpy as np
import pytest

from calib.phantoms_builtin import fcal_1_2, seed003_multilayer, seed004_five_wire
from calib.probe_calibration import (
    METHODS,
    calibrate_probe,
    pixel_spacing_from_phantom,
    probe_from_image_lm,
    probe_from_image_svd,
    register_phantom,
)
from calib.probe_errors import (
    best_fraction_stats,
    calibration_reproducibility,
    compare_probe_calibrations,
    ipe_per_wire,
    point_reconstruction_accuracy,
    pre3d,
    reprojection_errors_2d,
    seed004_wire_errors,
    wire_angle_errors,
    wire_distance_errors,
)
from calib.probe_observations import WireObservations
from calib.sim.ultrasound import (
    GEOMETRIES,
    ImageGeometry,
    TrackingNoise,
    default_probe_from_image,
    simulate_recording,
)
from calib.transforms import make_transform, rotation_z, transform_from_euler

FCAL = GEOMETRIES["fcal"]


def _obs(rec, points=None):
    return WireObservations(rec.phantom, rec.points_px if points is None else points,
                            rec.probe_from_phantom())


def _error(m, rec):
    g = rec.geometry
    return compare_probe_calibrations(m, rec.probe_from_image, (g.cols, g.rows))


@pytest.fixture(scope="module")
def fcal_rec():
    # anisotropic pixels, as PLUS finds on the real fCal recordings
    geo = ImageGeometry(820, 616, (0.0782, 0.0736))
    return simulate_recording(fcal_1_2(), 40, geometry=geo, render=False, seed=11)


@pytest.fixture(scope="module")
def seed003_rec():
    return simulate_recording(seed003_multilayer(), 12, geometry=GEOMETRIES["seed003"],
                              render=False, seed=12)


@pytest.fixture(scope="module")
def five_rec():
    return simulate_recording(seed004_five_wire(), 30, geometry=GEOMETRIES["seed004"],
                              render=False, seed=13)


@pytest.mark.parametrize("method", METHODS)
def test_each_solver_recovers_the_truth_noise_free(method, fcal_rec, seed003_rec):
    for rec in (fcal_rec, seed003_rec):
        res = calibrate_probe(_obs(rec), method, pixel_spacing=rec.geometry.spacing)
        err = _error(res.probe_from_image, rec)
        assert err["max_point_mm"] < 0.01, (method, rec.phantom.name, err)
        assert err["rotation_deg"] < 1e-3
        assert np.allclose(res.pixel_spacing, rec.geometry.spacing, rtol=1e-6)
        assert res.pre3d_mm["mean"] < 1e-6
        assert res.frames_used == len(rec.points_px) and res.method == method


@pytest.mark.parametrize("method", ["five-wire", "lm"])
def test_five_wire_phantom_noise_free(method, five_rec):
    res = calibrate_probe(_obs(five_rec), method)
    assert _error(res.probe_from_image, five_rec)["max_point_mm"] < 0.01
    assert np.isnan(res.pre3d_mm["mean"])                   # no N-wire: no PRE3D
    for m in ("svd", "linear"):
        with pytest.raises(ValueError, match="has no N-wire pattern"):
            calibrate_probe(_obs(five_rec), m)


@pytest.mark.parametrize("residual", ["wires", "middle"])
def test_lm_converges_from_a_rough_start(residual, fcal_rec):
    obs = _obs(fcal_rec)
    start = fcal_rec.probe_from_image @ np.diag([1.03, 0.97, 1.0, 1.0])
    start = transform_from_euler([0.03, -0.02, 0.04, 2.0, -1.5, 1.0]) @ start
    uv, probe, _, _ = obs.middle_points()
    if residual == "middle":
        m, info = probe_from_image_lm(start, uv, probe_points=probe)
    else:
        uv_w, wire, frame = obs.wire_points()
        a = np.array([w.front for w in obs.phantom.wires])
        d = np.array([w.back for w in obs.phantom.wires]) - a
        m, info = probe_from_image_lm(start, uv_w, phantom_from_probe=obs.phantom_from_probe[frame],
                                      wire_points=a[wire], wire_directions=d[wire])
    assert _error(start, fcal_rec)["max_point_mm"] > 3
    assert _error(m, fcal_rec)["max_point_mm"] < 0.01
    assert info["cost"] < 1e-12


def test_pixel_spacing_from_the_phantom(fcal_rec, seed003_rec):
    assert np.allclose(pixel_spacing_from_phantom(_obs(fcal_rec)), (0.0782, 0.0736), rtol=1e-9)
    assert np.allclose(pixel_spacing_from_phantom(_obs(seed003_rec)), (0.25, 0.25), rtol=1e-9)
    # the SVD solver depends on it: a 6 % wrong spacing costs millimetres
    uv, probe, _, _ = _obs(fcal_rec).middle_points()
    wrong = probe_from_image_svd(uv, probe, (0.078, 0.078))
    assert _error(wrong, fcal_rec)["max_point_mm"] > 1.0


def test_noise_and_outliers(rng):
    rec = simulate_recording(fcal_1_2(), 60, render=False, tracking=TrackingNoise(0.05, 0.1),
                             seed=rng)
    pts = rec.points_px + rng.normal(0, 0.5, rec.points_px.shape)
    for method in METHODS:
        res = calibrate_probe(_obs(rec, pts), method)
        assert _error(res.probe_from_image, rec)["max_point_mm"] < 0.6, method
    bad = rng.choice(len(pts), 4, replace=False)
    pts[bad, 1] += 60.0                                   # a mislabelled middle wire
    obs = _obs(rec, pts)
    kept = calibrate_probe(obs, "linear")
    everything = calibrate_probe(obs, "linear", reject_sigma=None)
    assert kept.points_rejected >= 4 and everything.points_rejected == 0
    assert _error(kept.probe_from_image, rec)["max_point_mm"] < \
        0.5 * _error(everything.probe_from_image, rec)["max_point_mm"]
    # lm drops the frames the linear fit rejected; seed 003's plain SVD has no rejection
    lm = calibrate_probe(obs, "lm")
    assert _error(lm.probe_from_image, rec)["max_point_mm"] < 0.6
    svd = calibrate_probe(obs, "svd", pixel_spacing=rec.geometry.spacing)
    assert _error(svd.probe_from_image, rec)["max_point_mm"] > 1.0


def test_pre3d_statistic():
    e = np.arange(1, 21, dtype=float)                     # best 95 % of 20: the smallest 19
    s = best_fraction_stats(e)
    assert s["n"] == 19 and s["mean"] == pytest.approx(10.0)
    assert s["std"] == pytest.approx(np.arange(1, 20).std())
    assert np.isnan(best_fraction_stats([])["mean"])


def test_reprojection_and_wire_errors(fcal_rec):
    obs = _obs(fcal_rec)
    m = fcal_rec.probe_from_image
    assert np.nanmax(np.abs(reprojection_errors_2d(m, obs))) < 1e-6
    shifted = WireObservations(obs.phantom, obs.points_px + [2.0, -1.0], obs.probe_from_phantom)
    ipe = ipe_per_wire(m, shifted)
    assert len(ipe) == 9
    assert np.allclose(ipe["5:F3_j3"]["mean_px"], [2.0, -1.0], atol=1e-6)
    assert np.nanmax(wire_distance_errors(m, obs)) < 1e-9
    assert np.nanmax(wire_angle_errors(m, obs)) < 1e-5
    # a calibration 0.5 mm off along the image's lateral axis puts every point about
    # 0.5 mm beside its wire (the wires cross the image roughly at right angles)
    off = make_transform(translation=0.5 * m[:3, 0] / np.linalg.norm(m[:3, 0])) @ m
    rows = seed004_wire_errors(off, obs)
    assert len(rows) == 9 and all(0.4 < r["e_d_mean"] < 0.51 for r in rows)
    assert point_reconstruction_accuracy(m, obs) < 1e-9
    assert point_reconstruction_accuracy(off, obs) == pytest.approx(pre3d(off, obs)["mean"],
                                                                    rel=0.2)


def test_calibration_reproducibility():
    m = default_probe_from_image()
    corners = np.array([[0, 0], [819, 0], [0, 615], [819, 615], [409.5, 307.5]])
    assert np.allclose(calibration_reproducibility([m, m, m], corners), 0)
    moved = make_transform(translation=[0.0, 0.0, 2.0]) @ m
    assert np.allclose(calibration_reproducibility([m, moved], corners), 1.0)
    turned = m.copy()
    turned[:3] = rotation_z(0.01) @ m[:3]                  # rotation about the probe origin
    cr = calibration_reproducibility([m, turned], corners)
    assert cr.max() > cr.min() > 0
    with pytest.raises(ValueError, match="expected"):
        calibration_reproducibility([m], corners)


def test_compare_probe_calibrations():
    m = default_probe_from_image()
    turned = m.copy()
    turned[:3, :3] = rotation_z(np.radians(0.3)) @ m[:3, :3]
    c = compare_probe_calibrations(turned, m, (820, 616))
    assert c["rotation_deg"] == pytest.approx(0.3, abs=1e-9)
    assert c["translation_mm"] == pytest.approx(0.0, abs=1e-12)


def test_register_phantom_from_divots(rng):
    phantom = seed003_multilayer()
    truth = transform_from_euler([0.3, -0.5, 1.2, 100.0, -20.0, 35.0])
    divots = phantom.landmark_positions()
    measured = divots @ truth[:3, :3].T + truth[:3, 3] + rng.normal(0, 0.05, divots.shape)
    reg = register_phantom(phantom, measured)
    assert compare_probe_calibrations(reg.transform, truth)["translation_mm"] < 0.2
    assert reg.fre < 0.15
    with pytest.raises(ValueError, match="no landmark named 'X'"):
        register_phantom(phantom, measured[:3], ["D1", "D2", "X"])
    with pytest.raises(ValueError, match="expected shape"):
        register_phantom(phantom, measured[:3])


def test_bad_input(fcal_rec):
    obs = _obs(fcal_rec)
    with pytest.raises(ValueError, match="method: expected one of"):
        calibrate_probe(obs, "magic")
    with pytest.raises(ValueError, match="only 5 frame"):
        calibrate_probe(obs.subset(slice(0, 5)), "linear")
    with pytest.raises(ValueError, match=r"points_px: expected shape \(frames, 9, 2\)"):
        WireObservations(obs.phantom, np.zeros((3, 4, 2)), obs.probe_from_phantom[:3])
    with pytest.raises(ValueError, match="probe_from_phantom: expected shape"):
        WireObservations(obs.phantom, obs.points_px, obs.probe_from_phantom[:3])
    with pytest.raises(ValueError, match="pixel_spacing: must be positive"):
        probe_from_image_svd(np.ones((4, 2)), np.ones((4, 3)), (0.0, 0.1))


# ---- PLUS's own segmented points: our PRE3D and our linear solver reproduce PLUS ------------


def _plus_observations(folder, result_frames, seq_name):
    from calib.io import read_plus_config, read_sequence
    from calib.transforms import invert

    cfg = read_plus_config(folder / "PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml")
    seq = read_sequence(folder / seq_name)
    tp, tr = seq.transform(("Probe", "Tracker")), seq.transform(("Reference", "Tracker"))
    ref = cfg.get("Reference", "Phantom")
    poses = np.array([invert(tp[i]) @ tr[i] @ ref for i in range(len(seq))])
    pts = np.array([[f.points[w.name][:2] for w in cfg.phantom.wires] for f in result_frames])
    return WireObservations(cfg.phantom, pts, poses)


@pytest.mark.realdata
def test_plus_points_reproduce_plus(shared_data):
    from calib.io import read_plus_calibration_result

    folder = shared_data / "plus-fcal-1.2"
    plus = read_plus_calibration_result(folder / "FreehandCalibration3NWires.results.xml")
    cal = _plus_observations(folder, plus.calibration_frames,
                             "fCal_Test_Calibration_3NWires.igs.mha")
    val = _plus_observations(folder, plus.validation_frames,
                             "fCal_Test_Validation_3NWires.igs.mha")
    # PLUS's matrix (printed to 6 digits) on PLUS's points gives PLUS's statistic
    for obs, key in ((val, "validation"), (cal, "calibration")):
        stats = pre3d(plus.probe_from_image, obs)
        assert stats["mean"] == pytest.approx(plus.pre3d[f"{key}_mean_mm"], abs=2e-3)
        assert stats["std"] == pytest.approx(plus.pre3d[f"{key}_std_mm"], abs=2e-3)
    # PLUS's linear least squares with 3σ rejection gives PLUS's matrix
    res = calibrate_probe(cal, "linear")
    c = compare_probe_calibrations(res.probe_from_image, plus.probe_from_image, (820, 616))
    assert c["rotation_deg"] < 0.1 and c["max_point_mm"] < 0.1
    assert pre3d(res.probe_from_image, val)["mean"] == pytest.approx(1.247, abs=0.005)
