"""The digital abdomen's 2D US / 3D US pairs (seed 003 §V-B) hold their ground truth."""

import numpy as np
import torch

from fusion import slicing
from fusion.phantoms.slice_pairs import make_slice_pairs

torch.set_num_threads(1)


def test_pairs_hold_their_truth():
    pair = make_slice_pairs(5, poses=1, size="small")[0]
    assert pair.us2d.shape == (250, 300) and pair.spacing == (0.5, 0.5)
    assert 0.5 < pair.fan.mean() < 0.95
    level = slicing.volume_level(pair.us3d, "cpu")
    target = pair.us2d[pair.fan].astype(float)
    pts = slicing.image_pyramid(pair.us2d, pair.spacing, pair.fan, (1,))[0].points(
        np.flatnonzero(pair.fan))
    off = pair.params + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 4.0])  # 4 mm out of plane
    costs, _ = slicing.slice_costs(level, np.stack([pair.params, off]), pts, target, "ncc")
    # Independent speckle, same anatomy: correlated at the truth, much less 4 mm away.
    assert costs[0] < 0.6 and costs[1] > costs[0] + 0.15
    assert pair.breath_holds_s[1] - pair.breath_holds_s[0] == 4.0
