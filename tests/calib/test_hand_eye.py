import numpy as np
import pytest

from calib import hand_eye as he
from calib.sim.tracking import simulate_hand_eye, simulate_trajectory_hand_eye
from calib.transforms import invert, rotation_error, translation_error

CV_METHODS = [*he.HAND_EYE_METHODS, *he.ROBOT_WORLD_METHODS]


@pytest.fixture(scope="module")
def clean():
    return {setup: simulate_hand_eye(12, setup, seed=5) for setup in he.SETUPS}


@pytest.mark.parametrize("setup", he.SETUPS)
@pytest.mark.parametrize("method", CV_METHODS)
def test_noise_free_every_method_recovers_both_transforms(clean, setup, method):
    s = clean[setup]
    res = he.hand_eye_calibration(s.base_from_flange, s.sensor_from_target, setup, method)
    assert res.plausible, res.problems
    assert translation_error(res.flange_from_mounted, s.flange_from_mounted) < 1e-6
    assert translation_error(res.base_from_fixed, s.base_from_fixed) < 1e-6
    assert rotation_error(res.flange_from_mounted, s.flange_from_mounted) < 1e-8
    assert res.translation_rms_mm < 1e-6


def test_conventions_are_those_the_docstring_states(clean):
    # eye-to-hand: sensor_from_target = inv(base_from_fixed) · base_from_flange · X
    s = clean["eye-to-hand"]
    res = he.hand_eye_calibration(s.base_from_flange, s.sensor_from_target, "eye-to-hand")
    pred = invert(res.base_from_fixed) @ s.base_from_flange[0] @ res.flange_from_mounted
    assert np.allclose(pred, s.sensor_from_target[0], atol=1e-8)
    # eye-in-hand: sensor_from_target = inv(X) · inv(base_from_flange) · base_from_fixed
    s = clean["eye-in-hand"]
    res = he.hand_eye_calibration(s.base_from_flange, s.sensor_from_target, "eye-in-hand")
    pred = invert(res.flange_from_mounted) @ invert(s.base_from_flange[0]) @ res.base_from_fixed
    assert np.allclose(pred, s.sensor_from_target[0], atol=1e-8)


@pytest.mark.parametrize("method", ["tsai", "park", "shah"])
def test_noisy_within_the_residual_statistics(method):
    s = simulate_hand_eye(25, "eye-to-hand", marker_noise_mm=0.2, robot_noise_mm=0.05,
                          robot_noise_deg=0.01, seed=7)
    res = he.hand_eye_calibration(s.base_from_flange, s.sensor_from_target, "eye-to-hand",
                                  method)
    assert res.plausible
    assert np.degrees(rotation_error(res.flange_from_mounted, s.flange_from_mounted)) < 1.0
    assert translation_error(res.flange_from_mounted, s.flange_from_mounted) < 5.0
    # residual near the tracker's own noise: markers 0.2 mm/axis give ≈ 0.2–0.4° per pose
    assert 0.05 < res.rotation_rms_deg < 1.0
    val = he.hand_eye_cross_validation(s.base_from_flange, s.sensor_from_target, "eye-to-hand",
                                       method)
    assert val["validation_translation_rms_mm"] >= 0.8 * res.translation_rms_mm


def test_outliers_make_the_result_implausible():
    s = simulate_hand_eye(15, "eye-to-hand", outlier_fraction=0.3, seed=2)
    res = he.hand_eye_calibration(s.base_from_flange, s.sensor_from_target, "eye-to-hand",
                                  "tsai", max_translation_rms_mm=2.0)
    assert not res.plausible
    assert any("translation residual" in p for p in res.problems)


def test_plausibility_flags_nan_and_non_rotations():
    nan = np.full((4, 4), np.nan)
    assert "NaN" in he.plausibility_problems(nan, np.eye(4), 0.0, 0.0)[0]
    scaled = np.diag([2.0, 1.0, 1.0, 1.0])
    assert "not a rotation" in he.plausibility_problems(np.eye(4), scaled, 0.0, 0.0)[0]
    assert he.plausibility_problems(np.eye(4), np.eye(4), 0.1, 0.1) == []


def test_bad_input_is_refused(clean):
    s = clean["eye-to-hand"]
    b, a = s.base_from_flange, s.sensor_from_target
    with pytest.raises(ValueError, match=r"counts differ \(12 robot poses, 11 tracker poses\)"):
        he.hand_eye_calibration(b, a[:11])
    with pytest.raises(ValueError, match="at least 3 pose pairs, got 2"):
        he.hand_eye_calibration(b[:2], a[:2])
    bad = a.copy()
    bad[5, 0, 0] = np.nan
    with pytest.raises(ValueError, match="tracker poses: pose 5 contains NaN"):
        he.hand_eye_calibration(b, bad)
    with pytest.raises(ValueError, match="unknown hand-eye method 'magic'"):
        he.hand_eye_calibration(b, a, method="magic")
    with pytest.raises(ValueError, match="setup"):
        he.hand_eye_calibration(b, a, setup="eye-on-hand")
    # rotations about a single axis leave AX = XB undetermined
    flat = b.copy()
    flat[:, :3, :3] = b[0, :3, :3]
    with pytest.raises(ValueError, match="robot poses: the orientations spread only 0.00°"):
        he.hand_eye_calibration(flat, a)


# ---------------------------------------------------------------- seed 004

@pytest.mark.parametrize("fit", ["mean", "paper"])
def test_trajectory_noise_free_exact(fit):
    s = simulate_trajectory_hand_eye(seed=3)
    res = he.hand_eye_trajectory(s.segments, fit)
    assert res.setup == "eye-to-hand"
    assert translation_error(res.flange_from_mounted, s.flange_from_marker) < 1e-6
    assert translation_error(res.base_from_fixed, s.base_from_tracker) < 1e-6
    assert rotation_error(res.flange_from_mounted, s.flange_from_marker) < 1e-9


def test_trajectory_with_noise_and_its_residual():
    s = simulate_trajectory_hand_eye(marker_noise_mm=0.25, robot_noise_mm=0.05,
                                     robot_noise_deg=0.01, seed=8)
    res = he.hand_eye_trajectory(s.segments)
    assert res.plausible
    assert np.degrees(rotation_error(res.flange_from_mounted, s.flange_from_marker)) < 0.5
    assert translation_error(res.flange_from_mounted, s.flange_from_marker) < 1.5
    assert res.translation_rms_mm < 1.0


def test_split_trajectory_finds_seed_004_segments():
    s = simulate_trajectory_hand_eye(steps=8, n_rotations=10, seed=1)
    order = ["x", "y", "z", "rotation"]
    b = np.concatenate([s.segments[k][0] for k in order])
    a = np.concatenate([s.segments[k][1] for k in order])
    seg = he.split_trajectory(b, a)
    assert len(seg["rotation"][0]) == 10
    for k in "xyz":
        assert len(seg[k][0]) >= 8
    res = he.hand_eye_trajectory(seg)
    assert translation_error(res.flange_from_mounted, s.flange_from_marker) < 1e-6


def test_trajectory_refusals():
    s = simulate_trajectory_hand_eye(seed=2)
    seg = dict(s.segments)
    del seg["y"]
    with pytest.raises(ValueError, match="no 'y' segment"):
        he.hand_eye_trajectory(seg)
    seg = dict(s.segments)
    b, a = seg["x"]
    tilted = b.copy()
    tilted[:, 1, 3] += 0.3 * (b[:, 0, 3] - b[0, 0, 3])  # moves 17° off the x axis
    seg["x"] = (tilted, a)
    with pytest.raises(ValueError, match="moves 16.7° away from the base x axis"):
        he.hand_eye_trajectory(seg)
    b = np.concatenate([s.segments[k][0] for k in ("x", "z", "rotation")])
    a = np.concatenate([s.segments[k][1] for k in ("x", "z", "rotation")])
    with pytest.raises(ValueError, match="no straight move along the base y axis"):
        he.split_trajectory(b, a)
    with pytest.raises(ValueError, match="needs the recorded moves"):
        he.hand_eye_calibration(b, a, method="trajectory")
