"""The partial-overlap pipeline rows of ``usnav bench segmentation`` on one seed and start."""

import torch

from fusion.bench.segmentation import _segment
from fusion.bench.segmentation_partial import SEGMENTERS, partial_pipeline_rows
from fusion.unet import bundled_model


def test_each_segmenter_registers_a_half_field_from_a_far_start():
    torch.set_num_threads(1)
    models = {m: bundled_model(m) for m in ("ct", "us")}
    rows, runs = partial_pipeline_rows((3,), _segment, models, device="cpu", overlaps=(0.5,),
                                       starts=1, points=800)
    assert [r["segmenter"] for r in rows] == list(SEGMENTERS)
    assert len(runs) == len(SEGMENTERS)
    for row, run in zip(rows, runs, strict=True):
        assert run["overlap"] > 0.45 and run["overlap"] < 0.55
        assert row["TRE mm"] == run["tre_mm"] and row["success"] == "1/1", (row, run)
        assert not run["doubtful"], run["reasons"]
        assert run["tre_mm"] < 1.0
