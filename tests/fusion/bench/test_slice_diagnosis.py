"""``usnav bench slice-registration --diagnose``: where a failed registration's miss comes from."""

import numpy as np
import pytest
import torch

from fusion import mrf, slicing
from fusion.bench.slices import DIAGNOSES, classify_failure, diagnose_failure
from fusion.phantoms.slice_pairs import make_slice_pairs

torch.set_num_threads(1)


@pytest.mark.parametrize("failed, truth, ok, from_truth, kind", [
    (0.20, 0.17, True, 0.16, "search"),       # from the truth it succeeds, the truth scores better
    (0.15, 0.13, False, 0.148, "levels"),     # from the truth it fails, at a worse cost
    (0.12, 0.13, False, 0.148, "similarity"),  # the failed pose scores better than the truth
    (0.15, 0.13, False, 0.125, "similarity"),  # so does the pose reached from the truth
    (0.12, 0.13, True, 0.125, "similarity"),  # whatever the search does from the truth
    (0.612, 0.614, True, 0.609, "search"),    # better than the truth, not than its basin
    (0.608, 0.614, True, 0.609, "similarity"),  # better than the truth's basin too
])
def test_the_three_kinds(failed, truth, ok, from_truth, kind):
    assert kind in DIAGNOSES
    assert classify_failure(failed, truth, ok, from_truth) == kind


@pytest.fixture(scope="module")
def pair():
    return make_slice_pairs(3, poses=1, size="small", device="cpu")[0]


def test_a_pose_far_off_with_a_worse_cost_is_the_searchs(pair):
    """A pose 0.3 rad and 8 mm off scores worse than the truth, and the preset started at
    the truth with the screen off succeeds: the diagnosis blames the search."""
    pyramid = mrf.prepare_volume(pair.us3d, "fast", "cpu")
    off = pair.params + np.array([0.3, -0.2, 0.1, 8.0, -5.0, 3.0])
    rows, cols = np.nonzero(pair.fan)
    points = np.column_stack([cols * pair.spacing[0], rows * pair.spacing[1]])
    full = next(lv for lv in pyramid if lv.factor == 1)
    cost_off = float(slicing.slice_costs(full, off[None], points, pair.us2d[rows, cols],
                                         "ncc")[0][0])
    assert np.isfinite(cost_off)
    d = diagnose_failure(pyramid, pair, "fast", "ncc", cost_off, seed=0)
    assert d["kind"] == "search"
    assert d["cost_truth"] < d["cost_failed"] == pytest.approx(cost_off)
    assert d["from_truth"]["similarity_after"] <= d["cost_truth"] + 1e-3
    assert d["from_truth"]["success"] and d["from_truth"]["rot_after"] < 0.05
    # the failed cost below the truth's makes it the similarity's
    assert diagnose_failure(pyramid, pair, "fast", "ncc", d["cost_truth"] - 1e-3,
                            seed=0)["kind"] == "similarity"
