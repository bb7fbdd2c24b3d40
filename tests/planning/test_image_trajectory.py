import numpy as np
import pytest

from calib import transforms as tf
from planning import image_trajectory as it


def test_eq1_builds_the_point_and_unit_direction():
    psi = it.image_trajectory([100.0, 200.0], [3.0, 4.0])
    assert psi.tolist() == [[100.0, 0.6], [200.0, 0.8], [0.0, 0.0], [1.0, 0.0]]


def test_eq2_maps_a_pixel_through_a_scaled_calibration_as_by_hand():
    # Image -> probe: 0.1 mm pixels, rotated 90 degrees about z, shifted; probe -> camera -> base.
    p_from_i = tf.make_transform(tf.rotation_z(np.pi / 2), [5.0, 0.0, 0.0])
    p_from_i[:3, 0] *= 0.1
    p_from_i[:3, 1] *= 0.1
    c_from_p = tf.make_transform(translation=[0.0, 0.0, 100.0])
    b_from_c = tf.make_transform(tf.rotation_x(np.pi), [200.0, 0.0, 0.0])
    psi = it.image_trajectory([100.0, 50.0], [1.0, 0.0])
    out = it.map_trajectory(b_from_c @ c_from_p @ p_from_i, psi)
    # pixel (100, 50) -> (10, 5) mm -> rotated (-5, 10) -> +5 in x (0, 10, 0)
    # -> camera (0, 10, 100) -> base: x-flip of y and z, +200 in x.
    assert out[:3, 0] == pytest.approx([200.0, -10.0, -100.0])
    # Direction u -> rotated to +y (unit after renormalising the 0.1 scale) -> base -y.
    assert out[:3, 1] == pytest.approx([0.0, -1.0, 0.0])
    assert out[3].tolist() == [1.0, 0.0]


def test_eq3_chains_flange_marker_and_camera(rng):
    b_from_f, f_from_m, c_from_m = (tf.make_transform(tf.euler_to_rotation(*rng.uniform(-1, 1, 3)),
                                                      rng.uniform(-200, 200, 3))
                                    for _ in range(3))
    b_from_c = it.base_from_camera(b_from_f, f_from_m, tf.invert(c_from_m))
    marker_origin_in_camera = c_from_m[:3, 3]
    assert tf.apply(b_from_c, marker_origin_in_camera)[0] == pytest.approx(
        (b_from_f @ f_from_m)[:3, 3])


def test_eq4_eq5_a_guide_on_the_planned_line_is_aligned_and_one_off_it_is_not():
    psi = np.array([[10.0, 0.0], [20.0, 0.0], [30.0, 1.0], [1.0, 0.0]])  # target, along +z
    on_line = it.guide_axis([10.0, 20.0, 25.0], [10.0, 20.0, 5.0])
    assert it.trajectory_misalignment(on_line, psi) == pytest.approx((0.0, 0.0))
    shifted = it.guide_axis([12.0, 20.0, 25.0], [12.0, 20.0, 5.0])
    assert it.trajectory_misalignment(shifted, psi) == pytest.approx((0.0, 2.0))
    tilted = it.guide_axis([10.0, 20.0 + np.tan(np.radians(5.0)) * 20.0, 25.0],
                           [10.0, 20.0, 5.0])
    assert it.trajectory_misalignment(tilted, psi)[0] == pytest.approx(5.0)


def test_pose_from_trajectory_puts_the_needle_on_the_line(rng):
    target = rng.uniform(-100, 100, 3) + [400.0, 0.0, 0.0]
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    psi = np.zeros((4, 2))
    psi[:3, 0], psi[:3, 1], psi[3, 0] = target, direction, 1.0
    pose = it.pose_from_trajectory(psi, standoff_mm=40.0)
    assert pose.depth == pytest.approx(40.0)
    assert pose.direction == pytest.approx(direction)
    tip_after = tf.apply(pose.pb_from_nt, [0.0, -pose.depth, 0.0])[0]
    assert tip_after == pytest.approx(target)
    # The needle's own line, as eq. 4 would describe the guide, satisfies eq. 5.
    line = it.guide_axis(pose.entry, pose.entry - direction)  # P1 = entry, P2 behind it
    assert it.trajectory_misalignment(line, psi) == pytest.approx((0.0, 0.0), abs=1e-9)


@pytest.mark.parametrize("call, message", [
    (lambda: it.image_trajectory([1.0, 2.0], [0.0, 0.0]), "direction"),
    (lambda: it.image_trajectory([1.0, np.nan], [1.0, 0.0]), "target pixel"),
    (lambda: it.guide_axis([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]), "same point"),
    (lambda: it.map_trajectory(np.eye(4), np.ones((4, 2))), "last row"),
    (lambda: it.pose_from_trajectory(it.map_trajectory(np.eye(4), it.image_trajectory(
        [1.0, 2.0], [1.0, 0.0])), 0.0), "standoff"),
])
def test_bad_input_is_refused_by_name(call, message):
    with pytest.raises(ValueError, match=message):
        call()
