"""Rigid CPD for partly overlapping vessel sets: no sliding, a confidence, the estimated w."""

import numpy as np
import pytest
import torch

from calib import transforms as tf
from fusion import cpd
from fusion.cpd.engine import W_RANGE
from fusion.cpd.partial import CENTROID_NOTE, assess, register_partial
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
