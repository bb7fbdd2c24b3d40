import numpy as np
import pytest

from calib.dual_arm import check_asymmetric, dual_arm_calibration
from calib.sim.tracking import simulate_dual_arm
from calib.transforms import rotation_error, translation_error


def test_noise_free_pairs_give_the_bases_exactly():
    s = simulate_dual_arm(4, seed=1)
    res = dual_arm_calibration(s.points_ib, s.points_pb)
    assert translation_error(res.pb_from_ib, s.pb_from_ib) < 1e-6
    assert rotation_error(res.pb_from_ib, s.pb_from_ib) < 1e-9
    assert res.validation_rms_mm < 1e-6


def test_noisy_pairs_error_matches_fitzpatrick():
    errs, fres = [], []
    for seed in range(30):
        s = simulate_dual_arm(6, noise_mm=0.3, seed=seed)
        res = dual_arm_calibration(s.points_ib, s.points_pb)
        errs.append(translation_error(res.pb_from_ib, s.pb_from_ib))
        fres.append(res.fre_mm)
    # noise on both sides: FLE = √2·√3·0.3 mm; expected FRE = FLE·√(1 − 2/N)
    fle = np.sqrt(6) * 0.3
    assert np.sqrt(np.mean(np.square(fres))) == pytest.approx(fle * np.sqrt(1 - 2 / 6), rel=0.2)
    assert np.mean(errs) < 10.0  # the base origin is ~1 m from the points: lever arm


def test_symmetric_points_are_refused():
    square = np.array([[0, 0, 0], [100, 0, 0], [100, 100, 0], [0, 100, 0.0]])
    with pytest.raises(ValueError, match="points 0 and 1 are placed symmetrically"):
        check_asymmetric(square)
    with pytest.raises(ValueError, match="symmetrically"):
        dual_arm_calibration(square, square + 5.0)


def test_count_mismatch_and_too_few():
    s = simulate_dual_arm(5, seed=2)
    with pytest.raises(ValueError, match="5 in the imaging-arm base but 4 in the puncture"):
        dual_arm_calibration(s.points_ib, s.points_pb[:4])
    with pytest.raises(ValueError, match="need at least 4 pairs, got 3"):
        dual_arm_calibration(s.points_ib[:3], s.points_pb[:3])
    bad = s.points_pb.copy()
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="contains NaN"):
        dual_arm_calibration(s.points_ib, bad)


def test_swapped_pair_shows_in_residuals():
    s = simulate_dual_arm(6, seed=4)
    pb = s.points_pb.copy()
    pb[[1, 2]] = pb[[2, 1]]
    res = dual_arm_calibration(s.points_ib, pb)
    assert res.max_residual_mm > 10.0
