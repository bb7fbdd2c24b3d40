"""Partial-overlap vessel pairs (issue 16): the asked fractions, the truth, the start range."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from calib import transforms as tf
from fusion.phantoms.vessel_pairs import abdomen_tree, coral_tree, make_vessel_pair


@pytest.fixture(scope="module")
def coral():
    return coral_tree(0)


@pytest.mark.parametrize("overlap", [0.3, 0.5, 0.7])
def test_fractions_are_what_was_asked(coral, overlap):
    p = make_vessel_pair(overlap=overlap, missing=0.3, clutter=0.1, seed=2, tree=coral)
    assert abs(p.overlap - overlap) < 0.01
    assert abs(p.missing - 0.3) < 0.02
    assert abs(p.clutter - 0.1) < 0.01
    assert p.moving_is_clutter.sum() == np.sum(p.moving_branch < 0)
    # Clutter is in the field; CT-only structures are outside it and present.
    clutter_ct = tf.apply(p.fixed_from_moving, p.moving[p.moving_is_clutter])
    assert p.in_field(clutter_ct).all()
    assert p.fixed_is_ct_only.sum() > 50 and not p.in_field(p.fixed[p.fixed_is_ct_only]).any()
    assert len(p.landmarks_fixed) == len(p.landmarks_moving) >= 3


def test_truth_maps_us_tree_onto_ct_tree(coral):
    p = make_vessel_pair(overlap=0.5, noise_mm=(0.3, 0.9, 0.3), seed=4, tree=coral)
    tree = ~p.moving_is_clutter
    clean = tf.apply(p.fixed_from_moving, p.moving[tree] - p.moving_noise[tree])
    d, _ = cKDTree(coral.points).query(clean)
    assert d.max() < 1e-9  # without the noise: points of the tree itself
    # The noise is anisotropic in the US frame, largest along the beam (y).
    std = p.moving_noise[tree].std(axis=0)
    assert np.allclose(std, [0.3, 0.9, 0.3], rtol=0.15)
    # Truth maps landmarks exactly; the US points lie near the CT tree points (noise + spacing).
    assert np.allclose(tf.apply(p.fixed_from_moving, p.landmarks_moving), p.landmarks_fixed)
    near, _ = cKDTree(p.fixed[~p.fixed_is_ct_only]).query(
        tf.apply(p.fixed_from_moving, p.moving[tree]))
    assert np.median(near) < 2.0


@pytest.mark.parametrize("deg, mm", [(20.0, 20.0), (5.0, 2.0)])
def test_start_range_is_respected(coral, deg, mm):
    for seed in range(6):
        p = make_vessel_pair(overlap=0.5, max_start_deg=deg, max_start_mm=mm, seed=seed,
                             tree=coral)
        rot = np.degrees(tf.rotation_error(p.start, p.fixed_from_moving))
        c = p.moving.mean(axis=0)
        shift = np.linalg.norm(tf.apply(p.start, c[None]) - tf.apply(p.fixed_from_moving, c[None]))
        assert rot <= deg + 1e-9 and shift <= mm + 1e-9
        assert np.isclose(rot, p.start_rotation_deg) and np.isclose(shift, p.start_translation_mm)


def test_deterministic_and_bad_input(coral):
    a = make_vessel_pair(overlap=0.3, seed=7, tree=coral)
    b = make_vessel_pair(overlap=0.3, seed=7, tree=coral)
    assert np.array_equal(a.moving, b.moving) and np.array_equal(a.start, b.start)
    assert np.array_equal(coral_tree(0).points, coral.points)
    with pytest.raises(ValueError, match="overlap"):
        make_vessel_pair(overlap=1.5, tree=coral)
    with pytest.raises(ValueError, match="generator"):
        make_vessel_pair("liver")
    with pytest.raises(ValueError, match="noise_mm"):
        make_vessel_pair(noise_mm=(1, -1, 1), tree=coral)


def test_abdomen_tree_pair():
    tree = abdomen_tree(3)
    assert tree.name == "abdomen" and len(np.unique(tree.branch)) > 50
    p = make_vessel_pair(overlap=0.3, missing=0.25, clutter=0.05, seed=1, tree=tree)
    assert abs(p.overlap - 0.3) < 0.01 and abs(p.missing - 0.25) < 0.02
    assert abs(p.clutter - 0.05) < 0.01 and p.generator == "abdomen"
