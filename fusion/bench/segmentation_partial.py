"""The 3D US–CT pipeline with each segmenter on partly overlapping fields (``bench segmentation``).

Issue 18 asks for the whole pipeline's landmark TRE with each segmenter on
the partial-overlap protocol of the CPD benchmark
(:mod:`fusion.bench.cpd_partial`). Here the protocol is run on volumes: for
each held-out digital abdomen seed, its 3D US is cut to a field holding 30,
50 and 70 % of the CT vessel tree (:func:`fusion.phantoms.vessel_fields.cut_field`),
both volumes are segmented by each segmenter (the branches the US misses
and the clutter it adds are the segmenter's own), and
:func:`fusion.vessel_registration.register_vessels` with ``method="partial"``
(the default of ``usnav register vessels``) registers them from starts up to
20° / 20 mm from the truth (:func:`fusion.phantoms.vessel_fields.field_start`).
Scored as the point-set protocol is: rotation error, mean TRE over the
tumour centroids inside the field, success = ≤ 1° and ≤ 1.5 mm, and whether
the confidence flags the runs that end > 3° or > 3 mm off. A third row per
field registers the phantom's own vessel labels (``labels``) from the same
starts: the floor that a perfect segmentation would reach with these points
and this CPD.
"""

from __future__ import annotations

import sys
import time

__all__ = ["OVERLAPS", "SEGMENTERS", "partial_pipeline_rows"]

OVERLAPS = (0.3, 0.5, 0.7)
SEGMENTERS = ("vesselness", "unet", "labels")  # labels: the phantom's truth, the floor
SUCCESS_DEG, SUCCESS_MM = 1.0, 1.5
WRONG_DEG, WRONG_MM = 3.0, 3.0


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _row(seeds, overlap: float, segmenter: str, runs: list[dict]) -> dict:
    import numpy as np

    rot = np.array([r["rotation_deg"] for r in runs])
    tre = np.array([r["tre_mm"] for r in runs])
    ok = (rot <= SUCCESS_DEG) & (tre <= SUCCESS_MM)
    wrong = [r for r in runs if r["wrong"]]
    right = [r for r in runs if not r["wrong"]]
    return {"case": f"pipeline, US field {overlap:.0%} of the CT tree, seeds "
                    f"{','.join(map(str, seeds))}",
            "segmenter": segmenter, "rotation ° mean": float(rot.mean()),
            "rotation ° max": float(rot.max()), "TRE mm": float(tre.mean()),
            "TRE mm max": float(tre.max()), "success": f"{int(ok.sum())}/{len(runs)}",
            "wrong flagged": f"{sum(r['doubtful'] for r in wrong)}/{len(wrong)}",
            "right flagged": f"{sum(r['doubtful'] for r in right)}/{len(right)}",
            "seconds / volume": float(np.mean([r["seconds"] for r in runs])),
            "note": f"success: <= {SUCCESS_DEG:g} degree and <= {SUCCESS_MM:g} mm; "
                    f"field overlap {np.mean([r['overlap'] for r in runs]):.2f}"}


def partial_pipeline_rows(seeds, segment, models: dict, device="auto", overlaps=OVERLAPS,
                          starts: int = 7, points: int = 2500, hold: float = 1.0,
                          seed: int = 0) -> tuple[list[dict], list[dict]]:
    """Rows (overlap × segmenter) and the runs behind them.

    ``segment(image, modality, segmenter, model, device)`` returns ``(mask,
    seconds)`` (the benchmark's segmentation step); ``starts`` starts per
    seed and field, the same for every segmenter and the labels; ``points``
    vessel surface points per volume.
    """
    import numpy as np
    import SimpleITK as sitk

    from calib import transforms as tf
    from fusion.phantoms.abdomen import make_abdomen_case
    from fusion.phantoms.vessel_fields import cut_field, field_start
    from fusion.vessel_registration import landmark_tre, register_vessels

    if not isinstance(starts, int) or starts < 1:
        raise ValueError(f"starts: expected a positive integer, got {starts!r}")
    runs: dict = {}
    for s in seeds:
        case = make_abdomen_case(int(s), float(hold), "small")
        ct_masks = {g: segment(case.ct, "ct", g, models["ct"], device)[0]
                    for g in SEGMENTERS[:2]}
        ct_masks["labels"] = case.ct_vessel_mask()
        for overlap in overlaps:
            field = cut_field(case, overlap)
            _say(f"partial-overlap pipeline, seed {s}, field {overlap:.0%} "
                 f"({'x'.join(map(str, field.us3d.GetSize()))} voxels, "
                 f"{len(field.landmarks_ct)} tumours): {starts} starts, both segmenters")
            us_masks = {g: segment(field.us3d, "us", g, models["us"], device)[0]
                        for g in SEGMENTERS[:2]}
            us_masks["labels"] = sitk.Resample(case.us3d_vessel_mask(), field.us3d,
                                               sitk.Transform(), sitk.sitkNearestNeighbor)
            rng = np.random.default_rng(np.random.SeedSequence([int(seed), 18, int(s),
                                                                int(round(overlap * 100))]))
            for k in range(starts):
                init, _, _ = field_start(field, rng)
                for g in SEGMENTERS:
                    t = time.perf_counter()
                    reg = register_vessels(case.ct, field.us3d, ct_masks[g], us_masks[g],
                                           points=points, method="partial", init=init,
                                           seed=k, device=device)
                    seconds = time.perf_counter() - t
                    rot, _ = tf.pose_error(reg.us3d_from_ct, field.us3d_from_ct)
                    tre = landmark_tre(reg.us3d_from_ct, field.landmarks_ct,
                                       field.landmarks_us3d)
                    r = {"seed": int(s), "overlap": field.overlap, "start": k,
                         "segmenter": g, "rotation_deg": float(np.degrees(rot)),
                         "tre_mm": float(tre.mean()), "seconds": seconds,
                         "doubtful": not reg.cpd.confidence["trustworthy"],
                         "reasons": reg.cpd.confidence["reasons"]}
                    r["wrong"] = r["rotation_deg"] > WRONG_DEG or r["tre_mm"] > WRONG_MM
                    runs.setdefault((overlap, g), []).append(r)
    rows = [_row(seeds, o, g, runs[(o, g)]) for o in overlaps for g in SEGMENTERS]
    return rows, [r for o in overlaps for g in SEGMENTERS for r in runs[(o, g)]]
