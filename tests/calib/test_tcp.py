import numpy as np
import pytest

from calib.sim.tracking import simulate_four_posture, simulate_three_point_tcp
from calib.tcp import tcp_four_posture, tcp_from_three_points
from calib.transforms import apply, invert, rotation_error, translation_error


def test_three_points_recover_the_tool_frame_exactly():
    s = simulate_three_point_tcp(seed=1)
    res = tcp_from_three_points(*s.points, tracker_from_marker=s.tracker_from_marker)
    assert res.frame == "marker"
    assert translation_error(res.frame_from_tcp, s.marker_from_tcp) < 1e-6
    assert rotation_error(res.frame_from_tcp, s.marker_from_tcp) < 1e-9
    assert res.tube_length_mm == pytest.approx(60.0)


def test_three_point_frame_follows_eq_25_to_27():
    p1, p2, p3 = np.array([0, 0, 50.0]), np.zeros(3), np.array([20.0, 0, 10.0])
    res = tcp_from_three_points(p1, p2, p3)
    assert res.frame == "tracker"
    assert np.allclose(res.frame_from_tcp, np.eye(4))  # origin P2, z to P1, P3 on +x
    # the three points lie in the frame's x-z plane
    local = apply(invert(res.frame_from_tcp), np.array([p1, p2, p3]))
    assert np.allclose(local[:, 1], 0.0)


def test_three_points_with_noise_within_the_digitising_error():
    errs = []
    for seed in range(20):
        s = simulate_three_point_tcp(point_noise_mm=0.2, seed=seed)
        res = tcp_from_three_points(*s.points, tracker_from_marker=s.tracker_from_marker)
        errs.append(translation_error(res.frame_from_tcp, s.marker_from_tcp))
    # the origin is P2 itself: its error is the digitising error, √3·0.2 mm RMS
    assert np.sqrt(np.mean(np.square(errs))) == pytest.approx(np.sqrt(3) * 0.2, rel=0.35)


@pytest.mark.parametrize("points, match", [
    (([0, 0, 1.0], [0, 0, 0], [10, 0, 0]), "P1, P2: only 1 mm apart"),
    (([0, 0, 50.0], [0, 0, 0], [0.5, 0, 20]), "P3: only 0.5 mm from the P1–P2 axis"),
    (([0, 0, 50.0], [0, 0, 0], [0, 0, 50.0]), "P1, P3: the same point"),
    (([0, 0, np.nan], [0, 0, 0], [10, 0, 0]), "P1: contains NaN"),
])
def test_three_points_degenerate(points, match):
    with pytest.raises(ValueError, match=match):
        tcp_from_three_points(*points)


def test_four_postures_recover_the_tcp_exactly():
    s = simulate_four_posture(4, seed=2)
    res = tcp_four_posture(s.base_from_flange)
    assert np.linalg.norm(res.tcp - s.tcp) < 1e-6
    assert np.linalg.norm(res.point - s.point) < 1e-6
    assert len(res.validation) == 0  # four postures: no redundancy for a held-out error


def test_more_postures_with_repeatability_noise():
    s = simulate_four_posture(8, robot_noise_mm=0.1, robot_noise_deg=0.02, seed=3)
    res = tcp_four_posture(s.base_from_flange)
    assert np.linalg.norm(res.tcp - s.tcp) < 1.0
    assert len(res.validation) == 8
    assert res.rms_mm < np.sqrt(np.mean(res.validation**2))


def test_four_posture_refusals():
    s = simulate_four_posture(4, seed=1)
    with pytest.raises(ValueError, match="at least 4 postures, got 3"):
        tcp_four_posture(s.base_from_flange[:3])
    flat = simulate_four_posture(5, max_tilt_deg=3.0, min_tilt_deg=1.0, seed=1)
    with pytest.raises(ValueError, match=r"postures: the orientations spread only .*5° is needed"):
        tcp_four_posture(flat.base_from_flange)
