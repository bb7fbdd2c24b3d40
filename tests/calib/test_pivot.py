import numpy as np
import pytest

from calib.pivot import (
    pivot_algebraic,
    pivot_calibration,
    pivot_cross_validation,
    pivot_distances,
    pivot_joint_template,
    pivot_robust,
    pivot_sphere,
    rigid_fit_batch,
)
from calib.sim.tracking import simulate_pivot


@pytest.mark.parametrize("method", ["algebraic", "sphere", "robust"])
def test_noise_free_poses_give_the_tip_exactly(method):
    s = simulate_pivot(30, seed=11)
    res = pivot_calibration(s.poses, method)
    assert np.linalg.norm(res.tip - s.tip) < 1e-6
    assert np.linalg.norm(res.pivot - s.pivot) < 1e-6
    assert res.rms_mm < 1e-6 and len(res.rejected) == 0
    assert np.allclose(res.marker_from_tip[:3, 3], res.tip)
    assert np.allclose(res.marker_from_tip[:3, :3], np.eye(3))


def test_rms_and_mean_distance_are_what_they_say():
    s = simulate_pivot(40, marker_noise_mm=0.3, seed=2)
    res = pivot_algebraic(s.poses)
    d = pivot_distances(s.poses, res.tip, res.pivot)
    assert res.rms_mm == pytest.approx(np.sqrt(np.mean(d**2)))
    assert res.mean_distance_mm == pytest.approx(np.mean(d))
    assert res.mean_distance_mm < res.rms_mm  # the two differ: they are not the same statistic


def test_noisy_tip_within_its_predicted_standard_error():
    # the linear system's covariance s²(AᵀA)⁻¹ predicts the tip error; truth must lie within 4σ
    for seed in range(5):
        s = simulate_pivot(50, marker_noise_mm=0.25, seed=seed)
        res = pivot_algebraic(s.poses)
        n = len(s.poses)
        a = np.zeros((3 * n, 6))
        a[:, :3] = s.poses[:, :3, :3].reshape(-1, 3)
        a[:, 3:] = np.tile(-np.eye(3), (n, 1))
        s2 = np.sum(res.distances**2) / (3 * n - 6)
        sd_tip = np.sqrt(np.trace((s2 * np.linalg.inv(a.T @ a))[:3, :3]))
        assert np.linalg.norm(res.tip - s.tip) < 4 * sd_tip
        assert 0.05 < sd_tip < 2.0


def test_sphere_fit_agrees_with_algebraic_on_noisy_data():
    s = simulate_pivot(60, marker_noise_mm=0.2, seed=4)
    a, b = pivot_algebraic(s.poses), pivot_sphere(s.poses)
    assert np.linalg.norm(a.tip - b.tip) < 1.0
    assert np.linalg.norm(b.tip - s.tip) < 1.5


def test_robust_rejects_exactly_the_outliers():
    s = simulate_pivot(50, outlier_fraction=0.2, outlier_mm=6.0, marker_noise_mm=0.05, seed=9)
    res = pivot_robust(s.poses, seed=1)
    assert set(res.rejected) == set(np.flatnonzero(s.outliers))
    plain = pivot_algebraic(s.poses)
    assert np.linalg.norm(res.tip - s.tip) < 0.5 < np.linalg.norm(plain.tip - s.tip)


def test_robust_refuses_when_most_poses_disagree():
    s = simulate_pivot(20, outlier_fraction=0.7, outlier_mm=20.0, seed=3)
    with pytest.raises(ValueError, match="agree on one pivot point"):
        pivot_robust(s.poses)


def test_no_rotation_spread_is_refused_with_the_degrees():
    s = simulate_pivot(30, max_tilt_deg=2.0, seed=1)
    with pytest.raises(ValueError, match=r"spread only \d\.\d\d°.*at least 5° is needed"):
        pivot_algebraic(s.poses)
    # a smaller limit lets the same poses through
    assert pivot_algebraic(s.poses, min_spread_deg=0.5).rms_mm < 1e-6


@pytest.mark.parametrize("bad", ["few", "nan", "shape"])
def test_malformed_poses(bad):
    s = simulate_pivot(10, seed=0)
    poses = s.poses.copy()
    if bad == "few":
        poses, match = poses[:2], "at least 3 poses"
    elif bad == "nan":
        poses[4, 1, 3], match = np.nan, "pose 4 contains NaN"
    else:
        poses, match = poses[:, :3, :], r"\(N, 4, 4\)"
    with pytest.raises(ValueError, match=match):
        pivot_algebraic(poses)


def test_unknown_method():
    with pytest.raises(ValueError, match="unknown pivot method 'svd'"):
        pivot_calibration(simulate_pivot(10).poses, "svd")


def test_cross_validation_near_the_fit_error():
    s = simulate_pivot(60, marker_noise_mm=0.25, seed=6)
    fit = pivot_algebraic(s.poses)
    val = pivot_cross_validation(s.poses)
    assert fit.rms_mm < val["validation_rms_mm"] < 1.5 * fit.rms_mm


def test_rigid_fit_batch_recovers_poses(rng):
    s = simulate_pivot(8, seed=5)
    r, t = rigid_fit_batch(s.markers, s.marker_points)
    assert np.allclose(r, s.poses[:, :3, :3], atol=1e-12)
    assert np.allclose(t, s.poses[:, :3, 3], atol=1e-9)


# ---------------------------------------------------------------- seed 001

def test_joint_template_noise_free_recovers_tip_and_template():
    s = simulate_pivot(25, seed=8)
    res = pivot_joint_template(s.marker_points, s.markers)
    assert res.converged
    assert np.linalg.norm(res.tip - s.tip) < 1e-6
    assert np.max(np.abs(res.template - s.markers)) < 1e-6
    assert res.design_fre_mm < 1e-6 and res.template_rms_mm < 1e-6


def test_lm_reaches_the_gradient_descent_minimum_in_far_fewer_iterations():
    s = simulate_pivot(30, tip=(0.3, 25.3, 1.3), max_tilt_deg=65.0, marker_noise_mm=0.2,
                       seed=12)
    lm = pivot_joint_template(s.marker_points, s.markers, solver="lm")
    gd = pivot_joint_template(s.marker_points, s.markers, solver="gradient-descent")
    assert lm.converged and gd.converged
    # the same minimum: template, fit error and tip agree
    assert np.max(np.abs(lm.template - gd.template)) < 1e-5
    assert lm.template_rms_mm == pytest.approx(gd.template_rms_mm, rel=1e-9)
    assert np.linalg.norm(lm.tip - gd.tip) < 1e-4
    assert lm.pivot.rms_mm == pytest.approx(gd.pivot.rms_mm, rel=1e-6)
    lm_its = lm.iterations["template"] + lm.iterations["tip"]
    gd_its = gd.iterations["template"] + gd.iterations["tip"]
    assert lm_its <= 30 and gd_its > 50 * lm_its


def test_joint_template_checks_its_input():
    s = simulate_pivot(10, seed=1)
    with pytest.raises(ValueError, match="4 markers per frame but the design has 3"):
        pivot_joint_template(s.marker_points, s.markers[:3])
    pts = s.marker_points.copy()
    pts[2, 1, 0] = np.nan
    with pytest.raises(ValueError, match="frame 2 contains NaN"):
        pivot_joint_template(pts, s.markers)
    with pytest.raises(ValueError, match="solver"):
        pivot_joint_template(s.marker_points, s.markers, solver="newton")
