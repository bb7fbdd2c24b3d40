"""The slice-registration suite: SimpleITK's reference, the tables, the real bone case's floor."""

import numpy as np
import pytest
import SimpleITK as sitk
import torch

from fusion.bench import slice_suite
from fusion.bench.slice_suite_cases import _bone_data, _subsequence, bone_noise_floor
from fusion.bench.slice_suite_sitk import sitk_register
from fusion.phantoms.linear_probe import make_linear_probe_pairs
from planning.cli import main

torch.set_num_threads(1)
sitk.ProcessObject_SetGlobalDefaultNumberOfThreads(1)


def test_the_simpleitk_reference_recovers_a_small_offset():
    p = make_linear_probe_pairs(5, "tiny", "float32")[0]
    init = p.params + np.array([0.04, -0.03, 0.03, 1.5, -1.0, 1.0])
    params, seconds = sitk_register(p.us3d, p.us2d, p.spacing, p.mask, init)
    assert np.linalg.norm(params[:3] - p.params[:3]) < 0.03
    assert np.linalg.norm(params[3:] - p.params[3:]) < 1.0
    assert np.linalg.norm(params[3:] - p.params[3:]) < np.linalg.norm(init[3:] - p.params[3:])
    assert seconds > 0


def _record(method, rot, trans, tre, seconds, starts="U(±0.2 rad, ±10 mm)"):
    return {"method": method, "starts": starts, "rot_after": rot, "trans_after": trans,
            "fan_tre_after": tre, "seconds": seconds}


def test_rows_count_success_with_the_fan_tre_and_compare_times():
    recs = [_record("fast-ncc", 0.01, 1.0, 0.5, 1.0), _record("fast-ncc", 0.04, 4.0, 2.5, 3.0),
            _record("fast-ncc", 0.2, 1.0, 0.5, 2.0), _record("sitk", 0.01, 1.0, 0.5, 20.0),
            _record("sitk", 0.01, 1.0, 0.5, 40.0)]
    rows = {r["method"]: r for r in slice_suite.case_rows(recs)}
    # the second fails on its TRE (2.5 > 2 mm), the third on its rotation
    assert rows["fast-ncc"]["success"] == "1/3 (33 %)"
    assert rows["fast-ncc"]["_numbers"]["seconds_median"] == 2.0
    assert rows["fast-ncc"]["SimpleITK time / ours"] == "15.0×"  # median 30 s / 2 s
    assert rows["sitk"]["success"] == "2/2 (100 %)"


def test_unknown_cases_and_methods_are_one_line_errors(capsys):
    assert main(["bench", "slice-registration", "--suite", "--cases", "liver"]) == 1
    assert "--cases: unknown case 'liver'" in capsys.readouterr().err
    assert main(["bench", "slice-registration", "--suite", "--methods", "fast-mi"]) == 1
    assert "--methods: unknown method 'fast-mi'" in capsys.readouterr().err


@pytest.mark.realdata
def test_bone_truth_and_tracking_floor(shared_data):
    seq, _, us2d_from_ref, spacing, mask = _bone_data()
    assert len(seq) == 21 and mask.shape == (616, 820) and 0.08 < spacing[0] < 0.09
    assert mask[300, 400] and not mask[300, 10]  # the rectangle of the ultrasound region
    for m in us2d_from_ref:
        np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-9)
    floor = bone_noise_floor(us2d_from_ref, mask, spacing, range(2, 19))
    # neighbouring frames are 0.2-0.8 mm apart: the jitter is a fraction of a millimetre
    assert 0.005 < floor["fan_tre_median_mm"] < 0.5
    sub = _subsequence(seq, np.array([0, 5, 9]))
    assert len(sub) == 3 and np.array_equal(sub.frames[2], seq.frames[9])
