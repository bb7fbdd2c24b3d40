"""Rigid CPD for partly overlapping vessel sets: no sliding, a confidence, the estimated w,
the sparse engine (truncated E-step, SQUAREM) against the dense one."""

import numpy as np
import pytest
import torch

from calib import transforms as tf
from fusion import cpd
from fusion.cpd.engine import W_RANGE, _Engine
from fusion.cpd.partial import CENTROID_NOTE, assess, register_partial
from fusion.cpd.registration import _spacing
from fusion.cpd.sparse import SparseEM, sparse_rigid_cpd, stratified
from fusion.phantoms.vessel_pairs import coral_tree, make_vessel_pair


@pytest.fixture(scope="module")
def partial_pair():
    # 30 % of the CT tree in the US field, 30 % of its branches missing, 10 % clutter.
    torch.set_num_threads(1)
    return make_vessel_pair(overlap=0.3, missing=0.3, clutter=0.1, fixed_points=900,
                            moving_points=450, seed=0, tree=coral_tree(0))


def _errors(pair, m):
    rot, _ = tf.pose_error(m, pair.fixed_from_moving)
    tre = np.linalg.norm(tf.apply(m, pair.landmarks_moving) - pair.landmarks_fixed, axis=1)
    return np.degrees(rot), tre.mean()


def test_plain_cpd_slides_from_the_truth_and_partial_does_not(partial_pair):
    p = partial_pair
    # Started exactly at the truth, plain CPD's first sigma² (the mean squared distance over
    # all pairs, dominated by the CT outside the field) pulls the centroids together.
    plain = cpd.rigid_cpd(p.fixed, p.moving, init=p.fixed_from_moving, w=0.1, threads=1)
    rot, tre = _errors(p, plain.fixed_from_moving)
    assert rot > 10 and tre > 10
    ours = register_partial(p.fixed, p.moving, p.start, threads=1, checks=2)
    rot, tre = _errors(p, ours.fixed_from_moving)
    assert rot < 1.5 and tre < 1.0, (rot, tre)
    assert ours.method == "partial" and ours.start == "init" and ours.converged
    conf = ours.confidence
    assert conf["trustworthy"] and not conf["reasons"] and conf["checks"] == 2
    assert conf["check_spread_deg"] < 2.0 and conf["inlier_fraction"] > 0.8
    assert "confidence" in ours.to_dict() and conf["note"] == ""


def test_confidence_flags_a_slid_result(partial_pair):
    p = partial_pair
    # A result 25° and 15 mm off: the check runs from the start find the truth instead.
    wrong = p.fixed_from_moving @ tf.transform_from_euler([0.3, -0.25, 0.2, 10.0, -8.0, 8.0])
    conf = assess(p.fixed, p.moving, wrong, p.start, sigma2=2.0, checks=2, threads=1)
    assert not conf.trustworthy
    assert conf.check_spread_deg > 10 and any("disagree" in r for r in conf.reasons)
    right = assess(p.fixed, p.moving, p.fixed_from_moving, p.start, sigma2=2.0, checks=2,
                   threads=1)
    assert right.trustworthy and right.check_spread_deg < 3.0
    with pytest.raises(ValueError, match="checks"):
        assess(p.fixed, p.moving, wrong, p.start, sigma2=2.0, checks=-1)


def test_without_a_start_it_says_the_centroids_were_aligned(partial_pair):
    p = partial_pair
    r = register_partial(p.fixed, p.moving, starts="centroid", checks=0, threads=1,
                         max_iterations=30)
    assert r.start == "multi-start:centroid" and r.confidence["note"] == CENTROID_NOTE
    with pytest.raises(ValueError, match="start_sigma"):
        register_partial(p.fixed, p.moving, p.start, start_sigma=0.0)


def test_estimated_outlier_weight_is_an_em_step(rng):
    # With estimate_w the weight is an EM parameter (w = 1 - N_P / N): the likelihood still
    # never decreases and the weight moves off its start. (CPD's outlier density is 1/N, not
    # one over a volume, so the estimate is not the clutter fraction: measured worse on the
    # partial protocol, and off by default.)
    t = rng.uniform(0, 4 * np.pi, 300)
    curve = np.column_stack([30 * np.cos(t), 20 * np.sin(t), 6 * t])
    clutter = rng.uniform(curve.min(0), curve.max(0), (75, 3))
    fixed = np.vstack([curve + rng.normal(0, 0.3, curve.shape), clutter])
    truth = tf.transform_from_euler([0.05, -0.04, 0.06, 2.0, -1.0, 1.5])
    moving = tf.apply(tf.invert(truth), curve)
    seen = []
    r = cpd.rigid_cpd(fixed, moving, init=np.eye(4), w=0.01, estimate_w=True, threads=1,
                      callback=lambda p: seen.append(p.objective))
    assert np.all(np.diff(seen) <= 1e-9 * np.abs(seen[1:]))
    assert W_RANGE[0] <= r.w <= W_RANGE[1] and r.w > 0.05
    rot, trans = tf.pose_error(r.fixed_from_moving, truth)
    assert np.degrees(rot) < 0.3 and trans < 0.3


def test_sparse_e_step_matches_the_dense_one(partial_pair):
    # The pairs beyond 5 σ are dropped (kernel values below 4e-6, next to an outlier constant
    # of order 1): the likelihood and the M-step's answer are the dense engine's.
    p = partial_pair
    m = p.fixed_from_moving
    for sigma2 in (2.0, 9.0):
        em = SparseEM(p.fixed, p.moving, 0.1)
        acc = em.e_step(m[:3, :3], m[:3, 3], sigma2)
        r, t, s2 = em.m_step(acc)
        dense = _Engine(p.fixed, p.moving, 0.1, torch.device("cpu"), torch.float64, 1 << 24,
                        truncate=False)
        ref = dense.e_step(m[:3, :3], m[:3, 3], 1.0, sigma2)
        r_ref, t_ref, _, s2_ref = dense.m_step(ref, 1.0, False)
        assert acc["loglik"] == pytest.approx(dense.log_likelihood(ref, sigma2), rel=1e-7)
        assert np.abs(r - r_ref).max() < 1e-6 and np.abs(t - t_ref).max() < 1e-4
        assert s2 == pytest.approx(s2_ref, rel=1e-3)
    # The stratified subsets are spread evenly: a line of points keeps an even spacing.
    line = np.column_stack([np.arange(1000.0), np.zeros(1000), np.zeros(1000)])
    picked = np.sort(stratified(line, 100)[:, 0])
    assert len(picked) == 100 and np.ptp(np.diff(picked)) <= 2.0


def test_sparse_run_ends_where_the_dense_em_does(partial_pair):
    p = partial_pair
    floor = 0.85 * _spacing(p.fixed)
    dense = cpd.rigid_cpd(p.fixed, p.moving, init=p.start, sigma2=100.0, min_sigma=floor,
                          w=0.1, tolerance=1e-10, max_iterations=1000, threads=1)
    runs = {acc: sparse_rigid_cpd(p.fixed, p.moving, p.start, w=0.1, sigma2=100.0,
                                  min_sigma=floor, tolerance=1e-10, max_iterations=1000,
                                  accelerate=acc, threads=1) for acc in (True, False)}
    for run in runs.values():
        assert run.converged and run.sigma2 == pytest.approx(floor**2)
        rot = np.degrees(tf.rotation_error(run.fixed_from_moving[:3, :3],
                                           dense.fixed_from_moving[:3, :3]))
        assert rot < 0.01 and np.abs(run.fixed_from_moving - dense.fixed_from_moving).max() < 0.01
    # SQUAREM: fewer E-steps to the same answer.
    assert runs[True].iterations < runs[False].iterations
    # With a floor it never reaches, σ settles above it: the run switches to the full cut and
    # SQUAREM once and converges (switching back and forth, it once cycled to the last step).
    low = sparse_rigid_cpd(p.fixed, p.moving, p.start, w=0.1, sigma2=100.0, min_sigma=0.05,
                           tolerance=1e-10, max_iterations=300, threads=1)
    ref = cpd.rigid_cpd(p.fixed, p.moving, init=p.start, sigma2=100.0, min_sigma=0.05, w=0.1,
                        tolerance=1e-10, max_iterations=1000, threads=1)
    assert low.converged and low.iterations < 150 and low.sigma2 > 0.05**2 * 10
    assert np.degrees(tf.rotation_error(low.fixed_from_moving[:3, :3],
                                        ref.fixed_from_moving[:3, :3])) < 0.01


def test_register_partial_engines_agree(partial_pair):
    p = partial_pair
    sparse = register_partial(p.fixed, p.moving, p.start, threads=1, checks=2, device="cpu")
    dense = register_partial(p.fixed, p.moving, p.start, threads=1, checks=2, engine="dense")
    assert sparse.stages[-1]["stage"].startswith("sparse") and dense.stages[-1]["stage"] == \
        "900x450"
    rot = np.degrees(tf.rotation_error(sparse.fixed_from_moving[:3, :3],
                                       dense.fixed_from_moving[:3, :3]))
    assert rot < 0.05
    assert sparse.confidence["trustworthy"] and dense.confidence["trustworthy"]
    assert all(r["stopped_agreeing"] for r in sparse.confidence["check_runs"])
    with pytest.raises(ValueError, match="engine"):
        register_partial(p.fixed, p.moving, p.start, engine="nope")
    with pytest.raises(ValueError, match="memory_budget_mb"):
        register_partial(p.fixed, p.moving, p.start, engine="sparse", memory_budget_mb=64)
