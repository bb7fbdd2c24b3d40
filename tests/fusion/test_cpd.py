"""Rigid CPD in torch: truth recovery, agreement with pycpd, exactness of chunking and
truncation, monotone likelihood, robust starts, input errors."""

import numpy as np
import pytest
import torch

from calib import transforms as tf
from fusion import cpd
from fusion.cpd.engine import _Engine
from fusion.cpd.pycpd_adapter import _run_pycpd
from fusion.cpd.registration import _split


def _cloud(rng, n=300):
    """A curved, anisotropic cloud (a noisy helix on a tube), like a vessel's surface."""
    t = rng.uniform(0, 4 * np.pi, n)
    a = rng.uniform(0, 2 * np.pi, n)
    centre = np.column_stack([30 * np.cos(t), 20 * np.sin(t), 6 * t])
    return centre + 3.0 * np.column_stack([np.cos(a), np.sin(a), 0.3 * np.cos(2 * a)])


@pytest.fixture
def pair(rng):
    fixed = _cloud(rng)
    truth = tf.transform_from_euler([0.15, -0.1, 0.2, 4.0, -3.0, 2.0])
    moving = tf.apply(tf.invert(truth), fixed) + rng.normal(0, 0.3, fixed.shape)
    return fixed, moving, truth


def _max_diff(a, b, points):
    return float(np.max(np.linalg.norm(tf.apply(a, points) - tf.apply(b, points), axis=1)))


def test_recovers_a_known_rigid_motion(pair):
    fixed, moving, truth = pair
    r = cpd.rigid_cpd(fixed, moving, init=np.eye(4), w=0.0)
    rot, trans = tf.pose_error(r.fixed_from_moving, truth)
    assert np.degrees(rot) < 0.1 and trans < 0.1
    assert r.converged and r.method == "torch" and r.device == "cpu" and r.dtype == "float64"
    assert r.scale == 1.0 and tf.is_rigid(r.fixed_from_moving)
    assert r.start == "init" and r.iterations > 3
    # Noise 0.3 mm per axis on the moving copy: sigma² near 0.09 (the bound is below it).
    assert 0.03 < r.sigma2 < 0.2


def test_matches_pycpd_where_they_compute_the_same_thing(pair):
    # pycpd's RigidRegistration always estimates a scale: with scale=True both run the
    # same EM from the same start, and must agree.
    fixed, moving, _ = pair
    moved = moving * 1.04
    init = tf.transform_from_euler([0.1, -0.05, 0.12, 2, -2, 1]) @ tf.make_transform(
        np.eye(3) / 1.04)
    ours = cpd.rigid_cpd(fixed, moved, init=init, scale=True, w=0.1, tolerance=1e-12,
                         max_iterations=1000, min_sigma=0.0)
    ref = cpd.rigid_cpd(fixed, moved, init=init, scale=True, w=0.1, tolerance=1e-12,
                        max_iterations=1000, method="pycpd", min_sigma=0.0)
    assert ref.method == "pycpd"
    assert _max_diff(ours.fixed_from_moving, ref.fixed_from_moving, moved) < 1e-3
    assert ours.scale == pytest.approx(ref.scale, rel=1e-6)
    assert ours.scale == pytest.approx(1 / 1.04, rel=2e-3)
    assert ours.sigma2 == pytest.approx(ref.sigma2, rel=1e-3)


def test_fixed_scale_matches_pycpd_with_the_exact_variance_update(pair):
    # pycpd has no fixed-scale mode: with its scale update disabled and the exact sigma²
    # update it runs the same EM as ours; with its own sigma² formula it does not maximise
    # the likelihood (here it even diverges, the update going negative).
    fixed, moving, truth = pair
    init = tf.transform_from_euler([0.1, -0.05, 0.12, 2, -2, 1])
    ours = cpd.rigid_cpd(fixed, moving, init=init, w=0.1, tolerance=1e-12, min_sigma=0.0)
    ref = cpd.rigid_cpd(fixed, moving, init=init, w=0.1, tolerance=1e-12, min_sigma=0.0,
                        method="pycpd")
    assert _max_diff(ours.fixed_from_moving, ref.fixed_from_moving, moving) < 1e-3
    assert ours.sigma2 == pytest.approx(ref.sigma2, rel=1e-3)
    assert tf.pose_error(ours.fixed_from_moving, truth)[1] < 0.1
    try:
        own, *_ = _run_pycpd(fixed, moving, init, False, 0.1, None, 200, 1e-9, None,
                             exact_variance=False)
    except ValueError as exc:
        assert "diverged" in str(exc)
    else:
        assert cpd.cpd_log_likelihood(fixed, moving, own, ours.sigma2, 0.1) < ours.log_likelihood


def test_log_likelihood_never_decreases(pair):
    fixed, moving, _ = pair
    seen = []
    cpd.rigid_cpd(fixed, moving, init=np.eye(4), w=0.2, tolerance=0.0, max_iterations=60,
                  callback=seen.append)
    objective = np.array([p.objective for p in seen])
    assert len(objective) == 60
    assert np.all(np.diff(objective) <= 1e-9 * np.abs(objective[1:]))  # EM: monotone
    assert seen[-1].sigma2 < seen[0].sigma2
    assert seen[0].stage == "300x300" and seen[0].fixed_from_moving.shape == (4, 4)


def test_chunked_and_truncated_e_steps_equal_the_dense_one(rng):
    fixed = _cloud(rng, 1500)
    truth = tf.transform_from_euler([0.05, 0.02, -0.04, 1.0, 0.5, -1.0])
    moving = tf.apply(tf.invert(truth), fixed[::-1]) + rng.normal(0, 0.4, fixed.shape)
    kw = dict(init=np.eye(4), w=0.1, tolerance=1e-10, max_iterations=150)
    dense = cpd.rigid_cpd(fixed, moving, truncate=False, memory_budget_mb=512, **kw)
    tiny = cpd.rigid_cpd(fixed, moving, truncate=False, memory_budget_mb=0.1, **kw)
    cut = cpd.rigid_cpd(fixed, moving, truncate=True, **kw)
    assert tiny.iterations == dense.iterations
    assert _max_diff(tiny.fixed_from_moving, dense.fixed_from_moving, moving) < 1e-9
    assert _max_diff(cut.fixed_from_moving, dense.fixed_from_moving, moving) < 1e-6
    assert cut.log_likelihood == pytest.approx(dense.log_likelihood, rel=1e-10)
    # ... and the truncated pass really ran (blocks were skipped once sigma was small).
    eng = _Engine(fixed, moving, 0.1, torch.device("cpu"), torch.float64, 2**26, True)
    r, t, s = _split(dense.fixed_from_moving)
    eng.e_step(r, t - 0.0, s, dense.sigma2)
    assert eng.block_steps == 1


def test_log_likelihood_function_agrees_with_a_direct_sum(pair):
    fixed, moving, truth = pair
    sigma2, w = 0.5, 0.2
    d2 = np.sum((fixed[:, None, :] - tf.apply(truth, moving)[None]) ** 2, axis=2)
    gauss = np.exp(-d2 / (2 * sigma2)).sum(axis=1) / (2 * np.pi * sigma2) ** 1.5
    direct = np.sum(np.log(w / len(fixed) + (1 - w) / len(moving) * gauss))
    assert cpd.cpd_log_likelihood(fixed, moving, truth, sigma2, w) == pytest.approx(direct)


def test_robust_start_finds_a_large_rotation_and_names_it(rng):
    fixed = _cloud(rng, 400)
    truth = tf.transform_from_euler([np.radians(150), np.radians(20), np.radians(-100), 30, 0, 0])
    moving = tf.apply(tf.invert(truth), fixed) + rng.normal(0, 0.3, fixed.shape)
    plain = cpd.rigid_cpd(fixed, moving, starts="centroid", w=0.1)
    assert np.degrees(tf.rotation_error(plain.fixed_from_moving, truth)) > 20  # a local optimum
    robust = cpd.rigid_cpd(fixed, moving, w=0.1, seed=1)
    assert np.degrees(tf.rotation_error(robust.fixed_from_moving, truth)) < 0.2
    assert robust.start != "centroid" and len(robust.starts) >= 40
    best = max(robust.starts, key=lambda s: s["log_likelihood"])
    assert best["name"] == robust.start


def test_initial_starts_are_proper_rotations_aligning_centroids(pair):
    fixed, moving, _ = pair
    starts = cpd.initial_starts(fixed, moving, "robust")
    names = [n for n, _ in starts]
    assert names[0] == "centroid" and "axes+++" in names and len(set(names)) == len(names)
    for _, m in starts:
        assert tf.is_rigid(m)
        assert np.allclose(tf.apply(m, moving.mean(axis=0)), fixed.mean(axis=0))
    assert len(cpd.initial_starts(fixed, moving, "axes")) == 5


def test_device_selection():
    assert cpd.select_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert cpd.select_device("cpu").type == "cpu"
    with pytest.raises(ValueError, match="device"):
        cpd.select_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA"):
            cpd.select_device("cuda")


@pytest.mark.parametrize(("fixed", "moving", "match"), [
    (np.zeros((0, 3)), "ok", "fixed points: need at least 3"),
    ("ok", [[0, 0, 0], [1, 1, 1]], "moving points: need at least 3"),
    ([[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]], "ok", "collinear"),
    ("ok", "nan", "moving points: contains NaN"),
    (np.zeros((5, 2)), "ok", "fixed points: expected an .N, 3. array"),
])
def test_bad_point_sets_are_refused(rng, fixed, moving, match):
    good = _cloud(rng, 50)
    bad_nan = good.copy()
    bad_nan[7, 1] = np.nan
    pick = {"ok": good, "nan": bad_nan}
    with pytest.raises(ValueError, match=match):
        cpd.rigid_cpd(pick.get(fixed, fixed) if isinstance(fixed, str) else fixed,
                      pick.get(moving, moving) if isinstance(moving, str) else moving)


def test_bad_options_are_refused(pair):
    fixed, moving, _ = pair
    for kwargs, match in [({"w": 1.0}, "w: outlier weight"), ({"method": "icp"}, "method"),
                          ({"max_iterations": 0}, "max_iterations"),
                          ({"sigma2": -1.0}, "sigma2"), ({"memory_budget_mb": 0}, "memory"),
                          ({"starts": "random"}, "starts"), ({"starts": []}, "empty"),
                          ({"init": np.diag([1.0, 1.0, -1.0, 1.0])}, "init"),
                          ({"dtype": torch.int32}, "dtype")]:
        with pytest.raises(ValueError, match=match):
            cpd.rigid_cpd(fixed, moving, **kwargs)
